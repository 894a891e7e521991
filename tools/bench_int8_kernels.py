"""One decoder-sized MatMul under each weight format, interleaved: time and SQNR.

    python -m tools.bench_int8_kernels [--m 512 --k 2048 --n 6144] [--repeats 6] [--outliers]

The 2B geometry's MLP up-projection by default (a 512-token prefill chunk, hidden 2048, MLP
6144), random N(0, 0.02) weights and N(0, 1) activations; --outliers scales 4 input channels by
60 and the first 100 rows by 8 (the activation outliers of LLM.int8 / SmoothQuant, and a
prefill's mixed visual and text token scales). Formats, as the export writes them
(memvln_export.quantize): fp32; dynamic int8 (quantize_dynamic, per-channel 7-bit weights,
per-tensor uint8 activations); MatMulNBits 4 and 8 bits, blocks of 32 and 128, accuracy_level 0
(float compute) and 4 (int8 activations per block); the `token` recipe's per-token int8
(memvln_export.pertoken: per-row uint8 activations, per-channel weights) with 8-bit weights
(`token_w8`, the default; on an x86 CPU without VNNI its session gets the runtime's exact-u8s8
entry, as memvln-edge's sessions do) and 7-bit (`token_w7`), and two 8-bit forms that would
keep x86's u8 x s8 kernel without VNNI exact without that entry: `token_w8_split`, the 8-bit
weights as two halves within -64..64 (ceil and floor of w/2) in two MatMuls whose sums add up,
and `token_w8_pairs`, 8-bit weights with every same-sign pair along K moved onto |a| + |b| <= 128
(vpmaddubsw sums pairs into int16: 255 x 128 cannot saturate it); 4 bits in blocks of 32 at
accuracy_level 3 (bfloat16 compute asked for); and a bfloat16 MatMul (the arithmetic OpenVINO's
CPU plugin picks on a CPU with AVX512_BF16 or AMX). A format onnxruntime's CPU provider cannot
run here is reported as unavailable, with its error. The runs take turns (every format once per
round), so a shared machine's load weighs on all alike; the median of the rounds after the first
is reported, as a ratio to fp32 and to dynamic int8. SQNR is against a float64 product. Ends
with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def _matmul(w: np.ndarray):
    from onnx import TensorProto, helper, numpy_helper

    k, n = w.shape
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["x", "w"], ["y"], name="matmul")],
        "matmul",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["m", k])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["m", n])],
        [numpy_helper.from_array(w, "w")],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def formats(w: np.ndarray, work: Path) -> dict:
    import onnx
    from onnxruntime.quantization import QuantType, quantize_dynamic
    from onnxruntime.quantization import matmul_nbits_quantizer as nbits

    models = {"fp32": _matmul(w)}
    onnx.save(models["fp32"], str(work / "fp32.onnx"))
    quantize_dynamic(
        str(work / "fp32.onnx"),
        str(work / "dynamic.onnx"),
        per_channel=True,
        reduce_range=True,
        weight_type=QuantType.QInt8,
        extra_options={"MatMulConstBOnly": True},
    )
    models["dynamic_int8"] = onnx.load(str(work / "dynamic.onnx"))
    for bits in (4, 8):
        for block in (32, 128):
            for level in (0, 4):
                config = nbits.DefaultWeightOnlyQuantConfig(
                    block_size=block, is_symmetric=True, bits=bits, accuracy_level=level or None
                )
                q = nbits.MatMulNBitsQuantizer(_matmul(w), algo_config=config)
                q.process()
                models[f"nbits{bits}_b{block}_acc{level}"] = q.model.model
    config = nbits.DefaultWeightOnlyQuantConfig(
        block_size=32, is_symmetric=True, bits=4, accuracy_level=3
    )
    q = nbits.MatMulNBitsQuantizer(_matmul(w), algo_config=config)
    q.process()
    models["nbits4_b32_acc3"] = q.model.model
    from memvln_export import pertoken

    for bits in (8, 7):
        base = _matmul(w)
        base.opset_import[0].version = 18  # ReduceMax's axes as an input, as the bundles'
        models[f"token_w{bits}"] = pertoken.rewrite(base, ["matmul"], weight_bits=bits)
    models["token_w8_split"] = _split_halves(models["token_w8"])
    models["token_w8_pairs"] = _pair_bounded(models["token_w8"], w)
    models["bf16"] = _bf16_matmul(w)
    return models


def pair_bounded(w: np.ndarray) -> np.ndarray:
    """w [K, N] in symmetric per-channel 8 bits, with each same-sign pair of rows (2i, 2i+1)
    whose magnitudes sum past 128 moved to the nearest integer pair on the bound."""
    scale = np.abs(w).max(axis=0) / 127
    r = w / np.where(scale > 0, scale, 1)
    q = np.clip(np.rint(r), -127, 127)
    k = q.shape[0] // 2 * 2
    a, b = q[0:k:2], q[1:k:2]
    bad = (np.sign(a) == np.sign(b)) & (np.abs(a) + np.abs(b) > 128)
    excess = (np.abs(r[0:k:2]) + np.abs(r[1:k:2]) - 128) / 2
    na = np.clip(np.rint(np.abs(r[0:k:2]) - excess), 0, 128)
    q[0:k:2] = np.where(bad, np.sign(a) * na, a)
    q[1:k:2] = np.where(bad, np.sign(b) * (128 - na), b)
    return q.astype(np.int8)


def _pair_bounded(token, w: np.ndarray):
    import onnx
    from onnx import numpy_helper

    model = onnx.ModelProto()
    model.CopyFrom(token)
    for init in model.graph.initializer:
        if init.name.endswith("_pertoken_int8"):
            init.CopyFrom(numpy_helper.from_array(pair_bounded(w), init.name))
    return model


def _split_halves(token):
    """The token graph with its int8 weights q as ceil(q/2) and floor(q/2) in two MatMuls."""
    import onnx
    from onnx import helper, numpy_helper

    model = onnx.ModelProto()
    model.CopyFrom(token)
    g = model.graph
    init = next(i for i in g.initializer if i.name.endswith("_pertoken_int8"))
    q = numpy_helper.to_array(init).astype(np.int16)
    hi, lo = np.ceil(q / 2).astype(np.int8), np.floor(q / 2).astype(np.int8)
    init.CopyFrom(numpy_helper.from_array(hi, init.name))
    g.initializer.append(numpy_helper.from_array(lo, init.name + "_lo"))
    mm = next(n for n in g.node if n.op_type == "MatMulIntegerToFloat")
    col = mm.output[0]
    second = helper.make_node(
        "MatMulIntegerToFloat",
        [mm.input[0], init.name + "_lo", *mm.input[2:]],
        [col + "_lo"],
        domain="com.microsoft",
    )
    both = helper.make_node("Add", [col, col + "_lo"], [col + "_sum"])
    for n in g.node:
        n.input[:] = [col + "_sum" if i == col else i for i in n.input]
    at = list(g.node).index(mm) + 1
    g.node.insert(at, both)
    g.node.insert(at, second)
    return model


def _bf16_matmul(w: np.ndarray):
    """x (float32) -> bfloat16 -> MatMul with bfloat16 weights -> float32."""
    from onnx import TensorProto, helper

    k, n = w.shape
    bits = (w.view(np.uint32) >> 16).astype(np.uint16)  # truncated to bfloat16
    weight = helper.make_tensor("w", TensorProto.BFLOAT16, [k, n], bits.tobytes(), raw=True)
    graph = helper.make_graph(
        [
            helper.make_node("Cast", ["x"], ["xb"], to=TensorProto.BFLOAT16),
            helper.make_node("MatMul", ["xb", "w"], ["yb"]),
            helper.make_node("Cast", ["yb"], ["y"], to=TensorProto.FLOAT),
        ],
        "bf16_matmul",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["m", k])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["m", n])],
        [weight],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def main(argv: list[str] | None = None) -> int:
    import logging

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--m", type=int, default=512)
    p.add_argument("--k", type=int, default=2048)
    p.add_argument("--n", type=int, default=6144)
    p.add_argument("--repeats", type=int, default=6)
    p.add_argument("--outliers", action="store_true")
    args = p.parse_args(argv)
    logging.disable(logging.INFO)  # the quantisers log a line per node
    import onnxruntime as ort

    from memvln_edge.hostinfo import host_description
    from memvln_edge.runtime.sessions import EXACT_U8S8, exact_u8s8_needed

    rng = np.random.default_rng(0)
    w = (rng.standard_normal((args.k, args.n)) * 0.02).astype(np.float32)
    x = rng.standard_normal((args.m, args.k)).astype(np.float32)
    if args.outliers:
        x[:, :4] *= 60
        x[:100] *= 8
    ref = x.astype(np.float64) @ w.astype(np.float64)
    with tempfile.TemporaryDirectory() as tmp:
        models = formats(w, Path(tmp))
    sessions, unavailable = {}, {}
    for name, m in models.items():
        opts = ort.SessionOptions()
        # as the runtime's sessions; the split and pair-bounded forms are exact without it
        if name in ("token_w8", "token_w7") and exact_u8s8_needed():
            opts.add_session_config_entry(*EXACT_U8S8)
        try:
            sessions[name] = ort.InferenceSession(
                m.SerializeToString(), opts, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # a kernel this build's CPU provider does not have
            unavailable[name] = str(exc).strip().splitlines()[0][:200]
    times: dict[str, list[float]] = {name: [] for name in sessions}
    for _ in range(args.repeats + 1):
        for name, s in sessions.items():
            t0 = time.perf_counter()
            s.run(None, {"x": x})
            times[name].append(time.perf_counter() - t0)
    median = {name: float(np.median(t[1:])) for name, t in times.items()}
    rows = {}
    for name, s in sessions.items():
        y = s.run(None, {"x": x})[0].astype(np.float64)
        rows[name] = {
            "ms": round(1e3 * median[name], 2),
            "vs_fp32": round(median[name] / median["fp32"], 3),
            "vs_dynamic_int8": round(median[name] / median["dynamic_int8"], 3),
            "sqnr_db": round(float(10 * np.log10((ref**2).sum() / ((ref - y) ** 2).sum())), 1),
        }
    summary = {
        "bench": "int8_kernels",
        "shape": [args.m, args.k, args.n],
        "outliers": args.outliers,
        "rounds": args.repeats,
        "machine": host_description(),
        "exact_u8s8_entry": exact_u8s8_needed(),
        "formats": rows,
        "unavailable": unavailable,
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

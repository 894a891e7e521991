"""memvln-export on a tiny random checkpoint: every precision, parity against transformers,
dynamic decoder lengths, the atomic-write guarantee and the CLI's bad-input handling."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import onnx
import pytest

from memvln_edge import bundle as B
from memvln_edge.errors import MemVLNError, SettingError
from memvln_export import cli, trace, writer


@pytest.fixture(scope="session")
def ckpt(tiny_ckpt) -> Path:
    """conftest's tiny checkpoint (seed 0): one build, and its fp32 export shared below."""
    return tiny_ckpt


@pytest.fixture(scope="session")
def exports(tmp_path_factory, ckpt, request):
    """precision -> bundle dir, exported once per session through the CLI entry point (plain
    fp32 is conftest's fp32_bundle: the same command, without --quiet)."""
    root = tmp_path_factory.mktemp("bundles")
    made: dict[str, Path] = {}

    def get(precision: str, *extra: str) -> Path:
        key = precision + "".join(extra)
        if key == "fp32" and key not in made:
            made[key] = request.getfixturevalue("fp32_bundle")
        if key not in made:
            out = root / key.replace(",", "_").replace("-", "")
            assert (
                cli.main(
                    [
                        "--ckpt",
                        str(ckpt),
                        "--out",
                        str(out),
                        f"--{precision}",
                        "--quiet",
                        "--text-head",
                        *extra,
                    ]  # fmt: skip
                )
                == 0
            )
            made[key] = out
        return made[key]

    return get


def _metric(manifest: B.Manifest, name: str, metric: str) -> float:
    return float(manifest.parity["metrics"][name][metric])


def _op_types(path: Path) -> set[str]:
    return {n.op_type for n in onnx.load(str(path)).graph.node}


def _float_weight_consumers(model: onnx.ModelProto) -> set[str]:
    """Nodes that read a float32 initializer directly (weights left unquantised)."""
    floats = {i.name for i in model.graph.initializer if i.data_type == onnx.TensorProto.FLOAT}
    return {n.name for n in model.graph.node if any(x in floats for x in n.input)}


def test_export_options_check_the_command_line_as_main_does(tiny_ckpt, tmp_path):
    """tools/bench_export.py plans an export through export_options, without exporting."""
    argv = ["--ckpt", str(tiny_ckpt), "--out", str(tmp_path / "b"), "--int4", "--block-size", "64"]
    opts = cli.export_options(argv)
    assert (opts.ckpt, opts.quant.precision, opts.quant.block_size) == (tiny_ckpt, "int4", 64)
    assert not (tmp_path / "b").exists()
    with pytest.raises(MemVLNError, match="--block-size 64 applies to --int4"):
        cli.export_options([*argv[:4], "--fp32", "--block-size", "64"])


def test_every_export_flag_is_a_field_of_the_export_request(capsys):
    """ExportRequest names its fields in errors; memvln-export prints the flags instead."""
    args = cli.build_parser().parse_args(["--ckpt", "c", "--out", "o", "--int8"])
    assert set(vars(args)) - {"accept"} == {f.name for f in dataclasses.fields(cli.ExportRequest)}
    request = cli.ExportRequest.from_args(args)
    assert request.precision == "int8" and request.recipe == "token"
    with pytest.raises(SettingError) as info:
        dataclasses.replace(request, int8_weight_bits=8, int8_recipe="smooth")
    assert str(info.value).startswith("int8_weight_bits applies to --int8 int8_recipe token")
    flagged = str(info.value.flagged(cli.FLAGS))
    assert flagged.startswith("--int8-weight-bits applies to --int8 --int8-recipe token")
    with pytest.raises(SettingError, match="^validation_frames '1,1'"):
        dataclasses.replace(request, validation_frames="1,1")
    assert cli.main(["--ckpt", "c", "--out", "o", "--int8", "--steps", "1"]) == 2
    assert capsys.readouterr().err == (
        "error: --steps 1; expected at least 2 (the suffix check needs a previous step)\n"
    )


# ----------------------------------------------------------------------------- precisions


def test_fp32_parity_is_tight_and_recorded(exports):
    out = exports("fp32")
    m = B.load_manifest(out)
    assert m.precision == "fp32" and m.parity["passed"] is True
    for case in ("prefill", "suffix", "one_token"):
        assert m.parity["cases"][case] >= 1
        assert _metric(m, f"{case}.action_logits", "max_rel") <= 1e-4
    for res in sorted(set(m.spec.pyramid.resolutions)):
        assert _metric(m, f"vision_{res}.image_embeds", "max_rel") <= 1e-4
        assert _metric(m, f"vision_{res}.deepstack_embeds", "max_rel") <= 1e-4
    assert _metric(m, "lm_head.logits", "max_rel") <= 1e-4
    assert m.parity["agreement"]["rate"] == 1.0
    check = {c["name"]: c for c in m.parity["checks"]}["prefill.action_logits"]
    assert check["threshold"] == 1e-4 and check["metric"] == "max_rel" and check["passed"]
    # the per-layer breakdown: the residual stream entering the decoder and after each layer,
    # aligned with transformers' (fp32: only summation order differs, so every row agrees)
    layers = m.parity["layers"]
    assert [d["layer"] for d in layers] == ["inputs", *range(m.dims.num_layers)]
    assert all(d["max_rel"] <= 1e-4 and d["rows"] >= 1 for d in layers), layers


def test_int8_parity_names_the_weakest_layer(exports):
    from memvln_export.validate import ParityReport

    m = B.load_manifest(exports("int8"))
    layers = m.parity["layers"]
    assert len(layers) == m.dims.num_layers + 1
    assert all(10.0 < d["sqnr_db"] < 80.0 for d in layers), layers  # quantised, not exact
    report = ParityReport("int8", 6, 0, "x", layers=layers)
    drops = [a["sqnr_db"] - b["sqnr_db"] for a, b in zip(layers, layers[1:], strict=False)]
    worst = layers[1 + drops.index(max(drops))]["layer"]
    assert report.weakest_layer().startswith(f"layers.{worst} (")


def test_fp32_bundle_matches_reference_policy_on_a_fresh_episode(exports, ckpt):
    """Independent of export/validate.py: rebuild the step from the bundle alone (its assembler,
    embeddings and graphs) and compare with ReferencePolicy.step on other frames."""
    import onnxruntime as ort

    from memvln_edge.memory import EpisodicMemory
    from memvln_edge.preprocess import preprocess_frame
    from memvln_edge.reference import ReferencePolicy
    from memvln_edge.vision_tables import vision_tables

    bundle = B.Bundle.open(exports("fp32"))
    ref = ReferencePolicy(ckpt, dtype="fp32", device="cpu")
    asm = bundle.assembler()
    vision = ort.InferenceSession(str(bundle.graph_path("vision")))
    bundle.check_session_io("vision", vision)
    decoder = ort.InferenceSession(str(bundle.graph_path("decoder")))
    bundle.check_session_io("decoder", decoder)
    table = bundle.embeddings()
    d = bundle.dims
    rng = np.random.default_rng(123)
    instruction = "walk past the blue sofa and stop at the door."
    ref.reset(instruction)
    prompt, memory = asm.begin(instruction), EpisodicMemory(bundle.spec.pyramid)
    for _ in range(5):
        frame = rng.integers(0, 256, size=(72, 90, 3), dtype=np.uint8)
        want = ref.step(frame)
        seq = asm.assemble(prompt, memory.push(frame))
        embeds = table[seq.input_ids].astype(np.float32)
        images, deep = [], []
        for slot in seq.frames:
            patches, _ = preprocess_frame(memory[slot.frame], slot.resolution, bundle.geometry)
            tables = vision_tables(slot.resolution, d.patch_size, d.merge_size, d.vision_positions)
            emb, ds = vision.run(None, {"pixel_values": patches[None], **tables})
            images.append(emb[0])
            deep.append(ds[0])
        embeds[seq.visual_mask] = np.concatenate(images)
        feeds = {
            "inputs_embeds": embeds[None],
            "position_ids": seq.position_ids[:, None],
            "attention_mask": np.ones((1, len(seq)), np.int64),
            "visual_mask": seq.visual_mask[None],
            "deepstack_embeds": np.concatenate(deep, axis=1),
        }
        for i in range(d.num_layers):
            for name in B.past_names(i):
                feeds[name] = np.zeros((1, d.num_kv_heads, 0, d.head_dim), np.float32)
        logits = decoder.run(["action_logits"], feeds)[0][0]
        assert np.abs(logits - want.logits).max() <= 1e-4 * np.abs(want.logits).max()
        assert int(np.argmax(logits)) == want.action_id


def test_fused_attention_keeps_the_decoder_contract_and_parity(exports):
    """--attention fused (the default) emits one com.microsoft.GroupQueryAttention per layer with
    the eager graph's exact I/O, passes the same fp32 gates and records the kind."""
    fused, eager = exports("fp32"), exports("fp32", "--attention", "eager")
    mf, me = B.load_manifest(fused), B.load_manifest(eager)
    assert mf.optimizer["attention"] == "fused" and me.optimizer["attention"] == "eager"
    assert mf.graphs["decoder"].inputs == me.graphs["decoder"].inputs
    assert mf.graphs["decoder"].outputs == me.graphs["decoder"].outputs
    gf, ge = (onnx.load(str(d / B.DECODER_FILE)).graph for d in (fused, eager))
    for a, b in ((gf.input, ge.input), (gf.output, ge.output)):
        assert [(v.name, str(v.type)) for v in a] == [(v.name, str(v.type)) for v in b]
    ops = [n.op_type for n in gf.node]
    # Every layer but the last is one GQA node; the last attends from its last position only
    # (DecoderLayer with last_only), one small Softmax over [B, heads, 1, P+L].
    assert ops.count("GroupQueryAttention") == mf.dims.num_layers - 1 and ops.count("Softmax") == 1
    assert (
        mf.optimizer["last_layer_attention"] == me.optimizer["last_layer_attention"] == "in-place"
    )
    assert "Softmax" in _op_types(eager / B.DECODER_FILE)
    # RMSNorm: one onnxruntime SimplifiedLayerNormalization node per norm when fused (input,
    # post-attention, q and k norms per layer, plus the final norm), the elementwise ops otherwise.
    assert ops.count("SimplifiedLayerNormalization") == 4 * mf.dims.num_layers + 1
    assert "Pow" not in ops and "Pow" in _op_types(eager / B.DECODER_FILE)
    assert mf.parity["passed"] is True and mf.parity["agreement"]["rate"] == 1.0
    for case in ("prefill", "suffix", "one_token"):
        assert _metric(mf, f"{case}.action_logits", "max_rel") <= 1e-4


def test_fused_last_layer_is_groupqueryattention_and_keeps_parity(
    eager_last_bundle, fused_last_bundle
):
    """--last-layer-attention fused: the last layer is a GQA node too (every position's query,
    the last output kept), the eager form's I/O, the fp32 gate, and the manifest says so."""
    out = fused_last_bundle
    m = B.load_manifest(out)
    assert m.optimizer["last_layer_attention"] == "fused"
    ops = [n.op_type for n in onnx.load(str(out / B.DECODER_FILE)).graph.node]
    assert ops.count("GroupQueryAttention") == m.dims.num_layers and "Softmax" not in ops
    me = B.load_manifest(eager_last_bundle).graphs["decoder"]
    assert (m.graphs["decoder"].inputs, m.graphs["decoder"].outputs) == (me.inputs, me.outputs)
    assert m.parity["passed"] is True and m.parity["agreement"]["rate"] == 1.0
    for case in ("prefill", "suffix", "one_token"):
        assert _metric(m, f"{case}.action_logits", "max_rel") <= 1e-4


def test_in_place_last_layer_reads_its_buffer_and_returns_new_kv(exports, eager_last_bundle):
    """--last-layer-attention in-place (the default): the last layer's past is a buffer of its
    own length ("capacity") and its present the new tokens' KV ("seq"), no Concat builds it from
    the past, the other layers' I/O is the eager form's, and the fp32 gate holds for both."""
    in_place_last_bundle = exports("fp32")
    m, me = B.load_manifest(in_place_last_bundle), B.load_manifest(eager_last_bundle)
    assert me.optimizer["last_layer_attention"] == "eager" and me.parity["passed"] is True
    eager = {t.name: t.shape for t in me.graphs["decoder"].inputs + me.graphs["decoder"].outputs}
    last_kv = B.past_names(me.dims.num_layers - 1) + B.present_names(me.dims.num_layers - 1)
    assert [eager[n][2] for n in last_kv] == ["past", "past", "total", "total"]
    assert m.optimizer["last_layer_attention"] == "in-place"
    last = m.dims.num_layers - 1
    ins, outs = m.graphs["decoder"].inputs, m.graphs["decoder"].outputs
    shape = {t.name: t.shape for t in ins + outs}
    for name in B.past_names(last):
        assert shape[name][2] == "capacity"
    for name in B.present_names(last):
        assert shape[name][2] == "seq"
    keep = [t for t in ins + outs if f".{last}." not in t.name]
    assert keep == [t for t in me.graphs["decoder"].inputs + me.graphs["decoder"].outputs
                    if f".{last}." not in t.name]  # fmt: skip
    g = onnx.load(str(in_place_last_bundle / B.DECODER_FILE)).graph
    made_by = {o: n for n in g.node for o in n.output}
    present = B.present_names(last)[0]
    assert present in made_by and made_by[present].op_type != "Concat"
    ops = [n.op_type for n in g.node]
    assert ops.count("GroupQueryAttention") == last and ops.count("Softmax") == 1
    assert m.parity["passed"] is True and m.parity["agreement"]["rate"] == 1.0
    for case in ("prefill", "suffix", "one_token"):
        assert _metric(m, f"{case}.action_logits", "max_rel") <= 1e-4


@pytest.mark.parametrize(
    "extra, expected",
    [
        (["--fp16"], "float16 compute"),
        (["--fp32", "--attention", "eager"], "--attention eager"),
    ],
)
def test_fused_last_layer_needs_fused_float32_attention(ckpt, tmp_path, capsys, extra, expected):
    out = tmp_path / "b"
    argv = ["--ckpt", str(ckpt), "--out", str(out), *extra, "--last-layer-attention", "fused"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--last-layer-attention fused needs" in err and expected in err
    assert not out.exists()


def test_int8_quantises_matmuls_with_sqnr_above_20db(exports):
    out = exports("int8")
    m = B.load_manifest(out)
    assert m.parity["passed"] is True
    assert _metric(m, "prefill.action_logits", "sqnr_db") > 20.0
    assert _metric(m, "one_token.action_logits", "sqnr_db") > 20.0
    assert m.parity["agreement"]["rate"] >= 0.5
    dec = m.graphs["decoder"]
    # The default recipe: one activation scale per token, per-channel weights (pertoken).
    assert dec.quantisation.method == "per_token_int8" and dec.quantisation.per_channel
    assert "/layers.0/q_proj/MatMul" in dec.quantisation.quantised_nodes
    assert "MatMulIntegerToFloat" in _op_types(out / dec.file)
    # 8-bit weights, decoder and vision (run exactly as u8 x u8 on x86 CPUs without VNNI,
    # through session.x64quantprecision); --int8-weight-bits 7 is the faster option there.
    assert dec.quantisation.options["weight_bits"] == 8
    assert m.graphs["vision"].quantisation.options["weight_bits"] == 8

    def int8_weights(graph_file):
        return [
            onnx.numpy_helper.to_array(i)
            for i in onnx.load(str(out / graph_file)).graph.initializer
            if i.data_type == onnx.TensorProto.INT8 and len(i.dims) == 2
        ]

    def widest(weights) -> int:
        return max(int(np.abs(w.astype(np.int32)).max()) for w in weights)

    assert int8_weights(dec.file) and 63 < widest(int8_weights(dec.file)) <= 127
    assert 63 < widest(int8_weights(m.graphs["vision"].file)) <= 127
    # the fp32 head is the decision: never quantised (its node reads its float weight directly)
    heads = {
        n for n in _float_weight_consumers(onnx.load(str(out / dec.file))) if "action_head" in n
    }
    assert heads, "the action head should read an fp32 weight"


def test_bench_runtime_counts_the_int8_bundles_weight_matmuls(exports, ckpt):
    """The speed bound (tools/speedbound.py, tools/bench_runtime.py) counts the weight
    MatMuls an int8 export really has."""
    import collections
    import json

    import onnx

    from tools import speedbound as tool

    out = exports("int8")
    manifest = B.load_manifest(out)
    config = json.loads((ckpt / "config.json").read_text())

    def weight_shapes(file, error_matrices=False):
        """The weight MatMuls' shapes (or those of their mean corrections' error matrices)."""
        model = onnx.load(file)
        inits = {i.name: tuple(i.dims) for i in model.graph.initializer}
        return collections.Counter(
            inits[n.input[1]]
            for n in model.graph.node
            if n.op_type in ("MatMulInteger", "MatMulIntegerToFloat")
            and ("ErrIntegerToFloat" in n.name) == error_matrices
        )

    d = manifest.dims
    groups = tool.decoder_groups(d, config["text_config"]["intermediate_size"])
    layer = collections.Counter((k, n) for k, ns in groups.values() for n in ns)
    # Every layer has all seven weights (the last runs q/o/MLP for the last position only); the
    # action head (a Gemm) stays fp32 (quantize_dynamic used to turn it into an int8 MatMul).
    expected = collections.Counter({shape: count * d.num_layers for shape, count in layer.items()})
    assert weight_shapes(out / "decoder.onnx") == expected
    # The groups share one quantised input each, as decoder_groups says (every layer but the
    # last, whose q/o/MLP read the last position only).
    model = onnx.load(out / "decoder.onnx")
    inits = {i.name: tuple(i.dims) for i in model.graph.initializer}
    want = sorted((k, tuple(sorted(ns))) for k, ns in groups.values())
    for layer_index in range(d.num_layers - 1):
        shared: dict[str, list[tuple[int, int]]] = collections.defaultdict(list)
        for n in model.graph.node:
            if n.op_type in ("MatMulInteger", "MatMulIntegerToFloat") and n.name.startswith(
                f"/layers.{layer_index}/"
            ):
                shared[n.input[0]].append(inits[n.input[1]])
        got = sorted((ws[0][0], tuple(sorted(w[1] for w in ws))) for ws in shared.values())
        assert got == want, (layer_index, got)
    vision = next(g for g in manifest.graphs.values() if g.kind == "vision")
    res = max(manifest.spec.pyramid.resolutions)
    matmuls, _ = tool.vision_frame_work(d, config["vision_config"], res)
    assert weight_shapes(out / vision.file) == collections.Counter((k, n) for _, k, n in matmuls)
    # the default mean correction: one error matrix per vision weight, none in the decoder
    assert vision.quantisation.options["mean_correction"]
    assert weight_shapes(out / vision.file, True) == weight_shapes(out / vision.file)
    assert not weight_shapes(out / "decoder.onnx", True)


def test_static_int8_qdq_is_calibrated_symmetric_and_within_parity(ckpt, tmp_path, capsys):
    """--int8 --qdq: QuantizeLinear/DequantizeLinear around the weight MatMuls with int8 zero
    points of 0 (what TensorRT requires), no dynamic-quantisation ops (no CUDA kernels), the
    calibration recorded in the manifest, parity within the int8 gates on held-out frames, and
    the runtime runs it."""
    from PIL import Image

    from memvln_edge.runtime.onnx_policy import OnnxPolicy

    images = tmp_path / "calib"
    images.mkdir()
    rng = np.random.default_rng(3)
    for i in range(12):  # smooth scenes like the validation episode's (white noise is not)
        coarse = Image.fromarray(rng.integers(0, 256, (4, 5, 3), dtype=np.uint8))
        coarse.resize((88, 72), Image.Resampling.BICUBIC).save(images / f"{i}.png")
    out = tmp_path / "qdq"
    argv = ["--ckpt", str(ckpt), "--out", str(out), "--int8", "--qdq", "--quiet"]
    argv += ["--calibration-steps", "10", "--frames", str(images)]
    assert cli.main(argv) == 0, capsys.readouterr().err
    m = B.load_manifest(out)
    assert m.parity["passed"] is True
    assert m.parity["frames"] == f"12 images from {images}: files 7-12; 12 frames drawn"
    for case in ("prefill", "suffix", "one_token"):
        assert _metric(m, f"{case}.action_logits", "sqnr_db") > 20.0, case
    assert all(np.isfinite(_metric(m, f"vision_{r}.image_embeds", "sqnr_db")) for r in (32, 64, 96))
    for g in m.graphs.values():
        q = g.quantisation
        assert g.precision == "int8" and q.method == "static_int8_qdq", g.name
        assert q.options["calibration_steps"] == 10
        assert q.options["calibration_frames"].startswith(f"12 images from {images}: files 1-6; ")
        assert q.options["calibration_feeds"] >= 1
        model = onnx.load(str(out / g.file))
        # Q/DQ on exactly the weight MatMuls the manifest lists: never on attention's
        # activation x activation products (QK^T, softmax x V), never on the action head.
        producer = {o: n for n in model.graph.node for o in n.output}
        inits = {i.name for i in model.graph.initializer}
        dq_fed = {
            n.name: [producer[x] for x in n.input if x in producer]
            for n in model.graph.node
            if any(x in producer and producer[x].op_type == "DequantizeLinear" for x in n.input)
        }
        matmuls = {n.name for n in model.graph.node if n.op_type == "MatMul"}
        assert {n for n in dq_fed if n in matmuls} == set(q.quantised_nodes), g.name
        for name in q.quantised_nodes:  # B is a dequantised constant weight
            weight_dq = dq_fed[name][-1]
            assert weight_dq.op_type == "DequantizeLinear" and weight_dq.input[0] in inits, name
        if g.kind != "lm_head":  # one MatMul, its weight's
            assert len(matmuls - set(q.quantised_nodes)) >= 1, "attention MatMuls stay float"
        assert not any("action_head" in n for n in dq_fed), g.name
        ops = {n.op_type for n in model.graph.node}
        assert {"QuantizeLinear", "DequantizeLinear"} <= ops, g.name
        assert not ops & {"DynamicQuantizeLinear", "MatMulInteger", "DynamicQuantizeMatMul"}
        inits = {i.name: onnx.numpy_helper.to_array(i) for i in model.graph.initializer}
        for n in model.graph.node:
            if n.op_type in ("QuantizeLinear", "DequantizeLinear") and len(n.input) > 2:
                zp = inits[n.input[2]]
                assert zp.dtype == np.int8 and not zp.any(), (g.name, n.name)
    assert "/layers.0/q_proj/MatMul" in m.graphs["decoder"].quantisation.quantised_nodes
    policy = OnnxPolicy(out)
    policy.reset("go to the red box")
    for _ in range(3):
        step = policy.step(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))
        assert np.all(np.isfinite(step.logits))


def test_int4_with_kept_first_layer(exports):
    out = exports("int4", "--keep-fp", "first", "--block-size", "16")
    m = B.load_manifest(out)
    assert m.parity["passed"] is True
    assert _metric(m, "prefill.action_logits", "sqnr_db") > 10.0
    dec = m.graphs["decoder"]
    q = dec.quantisation
    assert q.method == "matmul_nbits" and q.block_size == 16 and q.algorithm == "rtn-asym"
    assert q.options["int4_form"] == "mixed" and q.options["accuracy_level"] == 4
    assert "/layers.0/q_proj/MatMul" in q.kept_fp
    assert "/layers.1/q_proj/MatMul" in q.quantised_nodes
    model = onnx.load(str(out / dec.file))
    kinds = {n.name: n.op_type for n in model.graph.node}
    assert kinds["/layers.0/q_proj/MatMul"] == "MatMul"
    # The mixed form: the MLP in 4 bits (accuracy_level 4), attention in per-token int8.
    nbits = [n for n in model.graph.node if n.op_type == "MatMulNBits"]
    mlp = ("/gate_proj/", "/up_proj/", "/down_proj/")
    assert nbits and all(any(p in n.name for p in mlp) for n in nbits), [n.name for n in nbits]
    assert all({a.name: a.i for a in n.attribute}["accuracy_level"] == 4 for n in nbits)
    assert kinds["/layers.1/q_proj/MatMulIntegerToFloat"] == "MatMulIntegerToFloat"
    assert dec.precision == "int4" and m.graphs["vision"].precision == "int8"


def test_int4_mixed_keeps_the_first_layers_mlp_in_per_token_int8(exports):
    """The default int4 form: every MLP 4-bit except layers 0 and 1's (per-token int8, as the
    attention projections are); the manifest names the layers. Structure only (no validation:
    the kept-first test above runs the gate on this form)."""
    out = exports("int4", "--no-validate")
    dec = B.load_manifest(out).graphs["decoder"]
    assert dec.quantisation.options["per_token_int8_mlp_layers"] == [0, 1]
    kinds = {n.name: n.op_type for n in onnx.load(str(out / dec.file)).graph.node}
    for layer in (0, 1):
        for proj in ("gate_proj", "up_proj", "down_proj"):
            name = f"/layers.{layer}/{proj}/MatMul"
            assert kinds[name + "IntegerToFloat"] == "MatMulIntegerToFloat" and name not in kinds
    nbits = {n for n, op in kinds.items() if op == "MatMulNBits"}
    assert nbits and all(n.startswith("/layers.") for n in nbits)
    assert not any(n.startswith(("/layers.0/", "/layers.1/")) for n in nbits)


def test_fp16_runs_on_cpu_within_its_tolerance(exports):
    m = B.load_manifest(exports("fp16"))
    assert m.parity["passed"] is True
    assert _metric(m, "prefill.action_logits", "sqnr_db") >= 30.0
    # graph I/O stays float32 (keep_io_types): the runtime reads this from the manifest
    assert {t.dtype for g in m.graphs.values() for t in g.inputs if t.name != "position_ids"} <= {
        "float32",
        "int64",
        "bool",
    }


def test_fp16_validation_runs_the_weight_casts_unfolded(exports):
    """Validation opens float16 graphs with graph optimisation off, in priority order: the CPU
    provider's casts of float16 weights then run beside their ops instead of being folded into
    float32 copies that live as long as the session (the fp16 export's memory bound). Same
    graph, same float32 arithmetic: the decoder's outputs agree with a default session's."""
    from memvln_export import validate as V

    out = exports("fp16")
    m = B.load_manifest(out)
    assert V.computes_in_half(m.graphs["decoder"]) and V.computes_in_half(m.graphs["vision"])
    assert not V.computes_in_half(B.load_manifest(exports("fp32")).graphs["decoder"])
    half, plain = V.session_config(1, half=True), V.session_config(1)
    assert (half.graph_optimization, half.execution_order) == ("disable", "priority")
    assert (plain.graph_optimization, plain.execution_order) == ("all", "default")
    rng = np.random.default_rng(0)
    n, d = 6, m.dims
    feeds = {
        "inputs_embeds": rng.standard_normal((1, n, d.hidden_size), dtype=np.float32),
        "position_ids": np.tile(np.arange(n, dtype=np.int64), (3, 1, 1)),
        "attention_mask": np.ones((1, n), np.int64),
        "visual_mask": np.zeros((1, n), bool),
        "deepstack_embeds": np.zeros((d.num_deepstack, 0, d.hidden_size), np.float32),
    }
    for i in range(d.num_layers):
        for name in B.past_names(i):
            feeds[name] = np.zeros((1, d.num_kv_heads, 0, d.head_dim), np.float32)
    a, b = (
        V.open_session(out / B.DECODER_FILE, 1, h).run(["action_logits"], feeds)[0]
        for h in (True, False)
    )
    assert np.all(np.isfinite(a))
    assert 10 * np.log10(np.sum(b**2) / max(np.sum((a - b) ** 2), 1e-30)) > 50.0


def test_int4_fp16_form_computes_in_half_and_passes_its_gate(exports):
    from memvln_edge.runtime.info import bundle_info

    out = exports("int4", "--int4-form", "fp16", "--attention", "fused")
    m = B.load_manifest(out)
    assert m.parity["passed"] is True
    assert _metric(m, "prefill.action_logits", "sqnr_db") > 10.0
    assert m.graphs["vision"].precision == "fp16"
    dec = m.graphs["decoder"]
    assert dec.precision == "int4" and dec.quantisation.options["compute"] == "float16"
    model = onnx.load(str(out / dec.file))
    half = onnx.TensorProto.FLOAT16
    types = {v.name: v.type.tensor_type.elem_type for v in model.graph.value_info}
    inits = {i.name: i.data_type for i in model.graph.initializer}
    nbits = [n for n in model.graph.node if n.op_type == "MatMulNBits"]
    assert len(nbits) == len(dec.quantisation.quantised_nodes) > 0
    for n in nbits:  # float16 activations in and out, float16 scales
        assert types[n.input[0]] == half and types[n.output[0]] == half, n.name
        assert inits[n.input[2]] == half, n.name
    # the attention projections in 8-bit blocks, the MLP in 4 bits
    bits = {n.name: {a.name: a.i for a in n.attribute}["bits"] for n in nbits}
    attention = {n for n in bits if any(p in n for p in ("q_proj", "k_proj", "v_proj", "o_proj"))}
    assert attention and all(bits[n] == 8 for n in attention)
    assert {bits[n] for n in bits if n not in attention} == {4}
    assert dec.quantisation.options["int8_block_nodes"] == len(attention)
    gqa = [n for n in model.graph.node if n.op_type == "GroupQueryAttention"]
    assert gqa and all(types[n.input[0]] == half for n in gqa)
    # graph I/O stays float32 (keep_io_types), as in the fp16 bundle
    assert {t.dtype for t in dec.inputs if t.name != "position_ids"} <= {"float32", "int64", "bool"}
    # on CUDA its attention stays fused (float16), unlike the float32 int4 forms'
    info = bundle_info(out, "jetson-orin-nano-8gb")
    assert not any("GroupQueryAttention" in w for w in info["placement_warnings"])


# ------------------------------------------------------------------------ dynamic lengths


def test_decoder_serves_prefill_suffix_and_one_token(exports):
    """Same logits from a full prefill, a prefix + suffix, equal chunks and a prefix + one-token
    steps, through the runtime's DecoderRunner."""
    import onnxruntime as ort

    from memvln_edge.runtime.decoder import DecoderRunner

    bundle = B.Bundle.open(exports("fp32"))
    d = bundle.dims
    runner = DecoderRunner(ort.InferenceSession(str(bundle.graph_path("decoder"))))
    rng = np.random.default_rng(0)
    n = 12
    embeds = rng.standard_normal((n, d.hidden_size)).astype(np.float32)
    pos = np.tile(np.arange(n), (3, 1)).astype(np.int64)
    pos[1, 3:7] += np.array([0, 0, 1, 1])  # a 2x2 visual grid: (t, t+row, t+col)
    pos[2, 3:7] += np.array([0, 1, 0, 1])
    visual = np.zeros(n, bool)
    visual[3:7] = True
    deep = rng.standard_normal((d.num_deepstack, 4, d.hidden_size)).astype(np.float32)

    def run(lo, hi, past, calls=1):
        p = 0 if past is None else past[0][0].shape[2]
        v0, v1 = int(visual[:lo].sum()), int(visual[:hi].sum())
        out = runner.prefill(
            embeds[lo:hi], pos[:, lo:hi], visual[lo:hi], deep[:, v0:v1], past, calls
        )
        assert out.presents[0][0].shape == (1, d.num_kv_heads, p + hi - lo, d.head_dim)
        assert out.runs == calls
        return out.action_logits, out.presents

    full, full_kv = run(0, n, None)
    _, prefix_kv = run(0, 5, None)  # the prefix ends inside the visual span
    suffix, _ = run(5, n, prefix_kv)
    np.testing.assert_allclose(suffix, full, rtol=0, atol=1e-5 * np.abs(full).max())
    chunked, _ = run(0, n, None, calls=3)  # each chunk ends inside or after the visual span
    np.testing.assert_allclose(chunked, full, rtol=0, atol=1e-5 * np.abs(full).max())
    kv = [(k[:, :, : n - 3], v[:, :, : n - 3]) for k, v in full_kv]
    for j in range(n - 3, n):  # text tokens: one position on all three M-RoPE axes
        out = runner.one_token(embeds[j : j + 1], int(pos[0, j]), kv)
        step, kv = out.action_logits, out.presents
    np.testing.assert_allclose(step, full, rtol=0, atol=1e-5 * np.abs(full).max())
    # a wrong past (token 4 dropped) must change the answer: the checks above can fail
    bad, _ = run(5, n, [(k[:, :, :4], v[:, :, :4]) for k, v in prefix_kv])
    assert np.abs(bad - full).max() > 1e-3 * np.abs(full).max()


# -------------------------------------------------------------------------- parity failure


def _reuse_graphs(bundle_dir: Path):
    """A build_graphs stand-in that copies an exported bundle's files (skips the slow tracing;
    what runs after it, validation and writing, is the real code)."""
    import shutil

    from memvln_export.trace import TracedGraph

    m = B.load_manifest(bundle_dir)

    def build(ckpt, tmp, quant, stage, attention="eager", extra=(), calibration=None, **_):
        for ref in m.files():
            shutil.copyfile(bundle_dir / ref.file, tmp / ref.file)
        graphs = [
            TracedGraph(g.name, g.file, g.kind, g.inputs, g.outputs, False)
            for g in m.graphs.values()
        ]
        records = {g.name: (g.precision, g.quantisation) for g in m.graphs.values()}
        return graphs, records, {"dims": m.dims}

    return build


def _impossible_fp32_gate(monkeypatch) -> None:
    from memvln_export import validate

    strict = validate.Threshold("max_rel", "<=", 0.0, "impossible: exact equality")
    monkeypatch.setitem(
        validate.THRESHOLDS,
        "fp32",
        {"values": strict, "agreement": validate.THRESHOLDS["fp32"]["agreement"]},
    )


def test_failed_parity_keeps_the_refused_bundle_and_accept_moves_it_in(
    exports, ckpt, tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr(writer, "build_graphs", _reuse_graphs(exports("fp32")))
    _impossible_fp32_gate(monkeypatch)
    out, refused = tmp_path / "b", tmp_path / "b.refused"
    argv = ["--ckpt", str(ckpt), "--out", str(out), "--fp32", "--quiet", "--steps", "2"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: parity check ") and "max_rel" in err[0], err
    assert f"memvln-export --accept {refused}" in err[0], err
    assert not out.exists() and not list(tmp_path.glob(".b.partial-*"))
    # The refused bundle is whole (digests check) but the runtime will not load it unaccepted.
    with pytest.raises(B.BundleError, match="refused by its export's parity gate") as exc:
        B.load_manifest(refused)
    assert "\n" not in str(exc.value) and "memvln-export --accept" in str(exc.value)
    # A damaged refused bundle is not accepted, and is left unchanged (still refused).
    graph = refused / B.DECODER_FILE
    original = graph.read_bytes()
    graph.write_bytes(original[:-1] + bytes([original[-1] ^ 1]))
    assert cli.main(["--accept", str(refused)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not out.exists() and B.is_refused(
        json.loads((refused / B.MANIFEST).read_text())["parity"]
    )
    graph.write_bytes(original)
    assert cli.main(["--accept", str(refused)]) == 0
    m = B.load_manifest(out)  # digests verified
    assert m.parity["passed"] is False and m.parity["forced"] is True
    assert not refused.exists()
    assert cli.main(["--accept", str(refused)]) == 2  # nothing left to accept: one line
    assert "not a bundle refused" in capsys.readouterr().err


def test_a_later_export_removes_a_stale_refused_bundle_and_force_still_writes(
    exports, ckpt, tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr(writer, "build_graphs", _reuse_graphs(exports("fp32")))
    _impossible_fp32_gate(monkeypatch)
    out, refused = tmp_path / "b", tmp_path / "b.refused"
    argv = ["--ckpt", str(ckpt), "--out", str(out), "--fp32", "--quiet", "--steps", "2"]
    assert cli.main(argv) == 2 and refused.is_dir()
    assert cli.main([*argv, "--force"]) == 0
    assert not refused.exists()  # the stale refusal is gone
    m = B.load_manifest(out)
    assert m.parity["passed"] is False and m.parity["forced"] is True
    # A directory at OUT.refused that this exporter did not write is never deleted.
    refused.mkdir()
    (refused / "keep.txt").write_text("mine")
    capsys.readouterr()
    assert cli.main([*argv, "--overwrite"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not a bundle refused by memvln-export" in err[0], err
    assert (refused / "keep.txt").read_text() == "mine"


def test_real_thresholds_pass_on_reused_graphs(exports, ckpt, tmp_path, monkeypatch):
    """Control for the test above: the same path with the real thresholds writes a bundle."""
    monkeypatch.setattr(writer, "build_graphs", _reuse_graphs(exports("fp32")))
    out = tmp_path / "b"
    assert (
        cli.main(["--ckpt", str(ckpt), "--out", str(out), "--fp32", "--quiet", "--steps", "2"]) == 0
    )
    assert B.load_manifest(out).parity["passed"] is True


def test_validation_reads_the_staged_bundle_through_its_manifest(
    exports, ckpt, tmp_path, monkeypatch, capsys
):
    """Validation opens the staged bundle with the runtime's Bundle, so what the runtime
    computes from the manifest is checked too: a dims.vision_positions whose table_side is
    wrong (the vision position tables come from it) fails the vision parity; the control is
    test_real_thresholds_pass_on_reused_graphs. (A wrong rope_theta would not show on the tiny
    checkpoint: its random vision attention is near uniform, rotation barely matters.)"""
    import dataclasses

    build = _reuse_graphs(exports("fp32"))

    def wrong_record(*args, **kw):
        graphs, records, meta = build(*args, **kw)
        d = meta["dims"]
        vp = dataclasses.replace(d.vision_positions, table_side=d.vision_positions.table_side - 1)
        return graphs, records, {"dims": dataclasses.replace(d, vision_positions=vp)}

    monkeypatch.setattr(writer, "build_graphs", wrong_record)
    out = tmp_path / "b"
    argv = ["--ckpt", str(ckpt), "--out", str(out), "--fp32", "--quiet", "--steps", "2"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: parity check "), err
    assert not out.exists() and not list(tmp_path.glob(".b.partial-*"))
    assert cli.main([*argv, "--force"]) == 0  # the report says what failed: the vision graph
    failed = {c["name"] for c in B.load_manifest(out).parity["checks"] if not c["passed"]}
    assert {"vision_96.image_embeds", "vision_32.image_embeds"} <= failed, failed


# ------------------------------------------------------------------------- atomic writing


def _failing_build(exc: BaseException):
    def build(ckpt, tmp, quant, stage, attention="eager", extra=(), calibration=None, **_):
        (tmp / "vision.onnx").write_bytes(b"half a graph")
        raise exc

    return build


@pytest.mark.parametrize(
    "exc, rc, text",
    [
        (OSError(28, "No space left on device"), 2, "No space left"),
        (KeyboardInterrupt(), 130, "interrupted"),
    ],
)
def test_failure_midway_leaves_no_bundle(ckpt, tmp_path, monkeypatch, capsys, exc, rc, text):
    out = tmp_path / "b"
    monkeypatch.setattr(writer, "build_graphs", _failing_build(exc))
    assert cli.main(["--ckpt", str(ckpt), "--out", str(out), "--fp32", "--quiet"]) == rc
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and text in err[0] and err[0].startswith("error: ")
    assert not out.exists() and not list(tmp_path.glob(".b.partial-*"))


def _wait_for_partial(parent: Path, proc: subprocess.Popen, timeout: float = 120.0) -> Path:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = [
            p
            for p in parent.glob(".b.partial-*")
            if (p / "vision.onnx").exists() or (p / ".fp32").exists()
        ]
        if found:
            return found[0]
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        time.sleep(0.2)
    raise AssertionError("export never started writing")


@pytest.mark.slow
def test_killed_export_leaves_no_bundle_and_the_next_run_cleans_up(ckpt, tmp_path):
    out = tmp_path / "b"
    cmd = [
        sys.executable,
        "-m",
        "memvln_export.cli",
        "--ckpt",
        str(ckpt),
        "--out",
        str(out),
        "--fp32",
        "--quiet",
    ]
    # without the suite's trace cache: every part traced, so the export is still at work when
    # its partial bundle is seen and signalled
    env = {k: v for k, v in os.environ.items() if k != trace.TRACE_CACHE_ENV}
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env)
    partial = _wait_for_partial(tmp_path, proc)
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(60) == 143
    assert proc.stderr.read().strip().splitlines()[-1].startswith("error: interrupted")
    assert not out.exists() and not partial.exists()

    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env)
    partial = _wait_for_partial(tmp_path, proc)
    proc.kill()  # SIGKILL: nothing can clean up in-process
    proc.wait(60)
    assert not out.exists() and partial.exists()
    with writer.atomic_dir(out) as tmp:  # what the next export does first
        (tmp / "x").write_text("new")
    assert not partial.exists() and (out / "x").read_text() == "new"


@pytest.mark.parametrize("after", ["a stage", "a wrapped error"])
def test_a_swallowed_sigterm_still_stops_the_export(ckpt, tmp_path, monkeypatch, capsys, after):
    """The interrupt SIGTERM raises can be lost (Python ignores one raised in a weakref
    callback; torch's exporter wraps one raised mid-trace): the export still stops at its next
    stage, or reads the wrapped error as the interrupt, exit 143, nothing written."""
    out = tmp_path / "b"

    def fake(opts, on_stage=None):
        with writer.atomic_dir(opts.out, opts.overwrite) as tmp:
            (tmp / "decoder.onnx").write_bytes(b"half a graph")
            # the handler's interrupt, swallowed as a weakref callback's would be
            with contextlib.suppress(KeyboardInterrupt):
                signal.raise_signal(signal.SIGTERM)
            if after == "a stage":
                on_stage("validating against transformers")
            else:
                raise RuntimeError("Failed to export the model (KeyboardInterrupt)")
            raise AssertionError("the export went on after SIGTERM")

    monkeypatch.setattr(cli, "export_bundle", fake)
    before = signal.getsignal(signal.SIGTERM)
    assert cli.main(["--ckpt", str(ckpt), "--out", str(out), "--fp32", "--quiet"]) == 143
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: interrupted; nothing was written at {out}"]
    assert not out.exists() and not list(tmp_path.glob(".b.partial-*"))
    assert signal.getsignal(signal.SIGTERM) is before


def test_overwrite_replaces_atomically_and_keeps_the_old_bundle_on_failure(tmp_path):
    out = tmp_path / "b"
    out.mkdir()
    (out / "old").write_text("old")
    with pytest.raises(Exception, match="already exists"), writer.atomic_dir(out):
        pass
    with pytest.raises(RuntimeError), writer.atomic_dir(out, overwrite=True) as tmp:
        (tmp / "new").write_text("new")
        raise RuntimeError("midway")
    assert sorted(p.name for p in out.iterdir()) == ["old"]
    with writer.atomic_dir(out, overwrite=True) as tmp:
        (tmp / "new").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == ["new"]
    assert [p.name for p in tmp_path.iterdir()] == ["b"]


def test_stale_partial_of_a_live_process_is_kept(tmp_path):
    out = tmp_path / "b"
    live = tmp_path / ".b.partial-live"
    live.mkdir()
    (live / writer.PID_FILE).write_text(str(os.getppid()))
    dead = tmp_path / ".b.partial-dead"
    dead.mkdir()
    (dead / writer.PID_FILE).write_text("999999999")
    assert writer.clean_stale(out) == [dead]
    assert live.exists()


# ------------------------------------------------------------------------------- CLI input


def _bad(argv: list[str], capsys) -> str:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def test_profile_tier_graphs_are_exported_validated_and_run(exports, ckpt):
    """--profile validates the one vision graph at every resolution of the profile's pyramid
    override too, compared with transformers like the checkpoint's own tiers; the runtime then
    runs that pyramid on it."""
    import numpy as np

    from memvln_edge.profiles import load_profile
    from memvln_edge.runtime.onnx_policy import OnnxPolicy
    from memvln_edge.spec import PyramidConfig

    profile = load_profile("jetson-orin-nano-8gb")
    out = exports("fp32", "--profile", "jetson-orin-nano-8gb")
    manifest = B.load_manifest(out)
    own = set(B.load_manifest(exports("fp32")).memvln["pyramid"]["resolutions"])
    wanted = own | set(profile.pyramid.resolutions)
    assert [g.name for g in manifest.graphs.values() if g.kind == "vision"] == ["vision"]
    assert set(profile.pyramid.resolutions) - own
    for res in wanted:
        assert _metric(manifest, f"vision_{res}.image_embeds", "max_rel") <= 1e-4
    # A CUDA profile and an fp32 bundle: eager attention by default (CUDA's GQA is fp16-only).
    assert manifest.optimizer["attention"] == "eager"
    pyramid = PyramidConfig(counts=profile.pyramid.counts, resolutions=profile.pyramid.resolutions)
    policy = OnnxPolicy(out, pyramid=pyramid)
    policy.reset("go to the red box")
    rng = np.random.default_rng(0)
    for _ in range(3):
        step = policy.step(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))
        assert np.all(np.isfinite(step.logits))
    from memvln_edge.memory import select_frames

    pairs = {(s.frame, s.resolution) for t in (1, 2, 3) for s in select_frames(t, policy.pyramid)}
    assert policy.counters.vision_frames == len(pairs)
    assert {r for _, r in pairs} <= set(profile.pyramid.resolutions)


def test_default_attention_follows_the_profile_providers():
    from memvln_edge.profiles import load_profile

    nano, cpu = load_profile("jetson-orin-nano-8gb"), load_profile("cpu")
    agx = load_profile("jetson-agx-orin")
    # Static int8 where the providers have no dynamic-int8 kernels; dynamic on a CPU.
    assert cli.default_qdq("int8", agx) is True
    assert cli.default_qdq("int8", cpu) is False and cli.default_qdq("int8", None) is False
    assert cli.default_qdq("int4", agx) is False
    assert cli.default_attention("int4", nano) == "eager"
    assert cli.default_attention("int4", nano, "pure") == "eager"
    assert cli.default_attention("int4", nano, "fp16") == "fused"  # float16 GroupQueryAttention
    assert cli.default_attention("fp16", nano) == "fused"
    assert cli.default_attention("int8", cpu) == "fused"
    assert cli.default_attention("int8", None) == "fused"
    # dynamic int8 has no CUDA kernels: the mixed int4 form's int8 nodes would fall back
    assert cli.default_int4_form(nano) == "fp16" and cli.default_int4_form(agx) == "fp16"
    assert cli.default_int4_form(cpu) == "mixed" and cli.default_int4_form(None) == "mixed"


def test_cli_rejects_bad_input_with_one_line(ckpt, tmp_path, capsys):
    out = tmp_path / "out"
    base = ["--ckpt", str(ckpt), "--out", str(out)]
    assert "not a directory" in _bad(
        ["--ckpt", str(tmp_path / "nope"), "--out", str(out), "--fp32"], capsys
    )
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "config.json" in _bad(["--ckpt", str(empty), "--out", str(out), "--fp32"], capsys)
    assert "--block-size 48" in _bad([*base, "--int4", "--block-size", "48"], capsys)
    assert "not allowed with" in _bad([*base, "--int8", "--int4"], capsys)
    assert "required" in _bad(base, capsys)
    assert "--keep-fp" in _bad([*base, "--int8", "--keep-fp", "first,middle"], capsys)
    assert "applies to --int4 and --int8 --int8-recipe blockwise only" in _bad(
        [*base, "--int8", "--block-size", "64"], capsys
    )
    assert "apply to dynamic --int8 only" in _bad(
        [*base, "--int4", "--int8-recipe", "blockwise"], capsys
    )
    assert "--int8-weight-bits 9; expected 7 or 8" in _bad(
        [*base, "--int8", "--int8-weight-bits", "9"], capsys
    )
    assert "--int8-weight-bits applies to --int8 --int8-recipe token only" in _bad(
        [*base, "--int8", "--int8-recipe", "smooth", "--int8-weight-bits", "8"], capsys
    )
    assert "--int4-form/--int4-accuracy apply to --int4 only" in _bad(
        [*base, "--int8", "--int4-form", "pure"], capsys
    )
    assert "--int4-form 'half'; expected one of mixed, pure" in _bad(
        [*base, "--int4", "--int4-form", "half"], capsys
    )
    assert "--int4-accuracy 2; expected one of 0, 4" in _bad(
        [*base, "--int4", "--int4-accuracy", "2"], capsys
    )
    assert "not a bundle refused by its parity gate" in _bad(
        ["--accept", str(tmp_path / "nothing.refused")], capsys
    )
    assert "expected one of smooth, dynamic, blockwise" in _bad(
        [*base, "--int8", "--int8-recipe", "perchannel"], capsys
    )
    assert "multiples of 32" in _bad([*base, "--int8", "--resolutions", "96,100"], capsys)
    assert "sets no pyramid resolutions" in _bad([*base, "--int8", "--profile", "cpu"], capsys)
    assert "nope" in _bad([*base, "--int8", "--profile", "nope"], capsys)
    assert "--qdq applies to int8 exports only" in _bad([*base, "--int4", "--qdq"], capsys)
    assert "--int8 --qdq only" in _bad([*base, "--int8", "--calibration-steps", "4"], capsys)
    one = tmp_path / "one"
    one.mkdir()
    from PIL import Image

    Image.new("RGB", (8, 8)).save(one / "a.png")
    assert "at least 2 with --qdq" in _bad([*base, "--int8", "--qdq", "--frames", str(one)], capsys)
    assert "--calibration-steps 1" in _bad(
        [*base, "--int8", "--qdq", "--calibration-steps", "1"], capsys
    )
    assert "not a directory" in _bad(
        [*base, "--int8", "--qdq", "--frames", str(tmp_path / "none")], capsys
    )
    assert "no .png" in _bad([*base, "--int8", "--frames", str(empty)], capsys)
    assert "inside the checkpoint" in _bad(
        ["--ckpt", str(ckpt), "--out", str(ckpt / "b"), "--fp32"], capsys
    )
    assert "contains the checkpoint" in _bad(
        ["--ckpt", str(ckpt), "--out", str(ckpt.parent), "--fp32", "--overwrite"], capsys
    )
    out.mkdir()
    assert "already exists" in _bad([*base, "--fp32"], capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "one", "out"]
    assert list(out.iterdir()) == []


def test_manifest_is_self_describing(exports, ckpt):
    from memvln_edge.actions import ACTIONS
    from memvln_edge.checkpoint import load_checkpoint

    out = exports("fp32")
    raw = json.loads((out / B.MANIFEST).read_text())
    assert raw["format"] == "memvln-bundle" and raw["format_version"] == 2
    assert set(raw["created_by"]) == {
        "memvln_export",
        "torch",
        "transformers",
        "onnx",
        "onnxruntime",
    }
    c = load_checkpoint(ckpt)
    assert raw["source"]["digest"] == c.digest()
    assert [a["name"] for a in raw["actions"]] == [a.name for a in ACTIONS]
    assert raw["action_token_ids"] == list(c.action_token_ids)
    assert raw["pyramid"] == c.spec.pyramid.as_dict() and raw["prompt"] == c.spec.prompt
    dec = raw["graphs"]["decoder"]
    shapes = {t["name"]: t["shape"] for t in dec["inputs"] + dec["outputs"]}
    assert shapes["past_key_values.0.key"] == [
        "batch",
        c.text_config["num_key_value_heads"],
        "past",
        16,
    ]
    assert shapes["present.0.key"][2] == "total" and shapes["inputs_embeds"][:2] == ["batch", "seq"]


def test_default_bundle_has_no_text_head_and_no_validate_is_recorded(ckpt, tmp_path):
    """Without --text-head the full-vocabulary head is not written: the decision path reads the
    ten action rows inside the decoder, and autoregressive decoding is refused with one error."""
    from memvln_edge.errors import BundleError
    from memvln_edge.runtime.onnx_policy import OnnxPolicy

    out = tmp_path / "b"
    assert (
        cli.main(["--ckpt", str(ckpt), "--out", str(out), "--fp32", "--quiet", "--no-validate"])
        == 0
    )
    m = B.load_manifest(out)
    assert "lm_head" not in m.graphs and not (out / B.LM_HEAD_FILE).exists()
    assert m.parity == {"skipped": True, "passed": None}
    policy = OnnxPolicy(out)
    assert not policy.can_generate
    with pytest.raises(BundleError, match="--text-head"):
        policy.generate_tokens(np.zeros((64, 64, 3), np.uint8), 2)


def test_large_graphs_share_one_vision_data_file(exports, ckpt, tmp_path):
    """Above the inline size the vision graph reads its weights from vision.onnx.data, the
    decoder from decoder.onnx.data; the bundle loads, verifies, and runs the same numbers as
    the inline bundle at every tier resolution."""
    import onnxruntime as ort

    from memvln_edge.checkpoint import load_checkpoint
    from memvln_edge.vision_tables import vision_tables
    from memvln_export.quantize import QuantConfig
    from memvln_export.writer import build_graphs

    ck = load_checkpoint(ckpt)
    small, big = exports("fp32"), tmp_path / "big"  # the inline bundle; the same forced external
    big.mkdir()
    graphs, _, meta = build_graphs(
        ck, big, QuantConfig("fp32"), lambda _m: None, inline_max_bytes=0
    )
    (vision,) = [g for g in graphs if g.kind == "vision"]
    assert not list(small.glob("*.data"))
    assert sorted(p.name for p in big.glob("*.data")) == [
        B.DECODER_FILE + ".data",
        B.VISION_FILE + ".data",
    ]
    assert not (big / B.LM_HEAD_FILE).exists()  # no --text-head
    model = onnx.load(str(big / vision.file), load_external_data=False)
    locations = {
        kv.value for i in model.graph.initializer for kv in i.external_data if kv.key == "location"
    }
    assert locations == {B.VISION_FILE + ".data"}
    # No exporter debug records (FX nodes, stack traces with this machine's paths) in a bundle.
    for g in graphs:
        nodes = onnx.load(str(big / g.file), load_external_data=False).graph.node
        assert nodes and not any(n.metadata_props for n in nodes)
    rng = np.random.default_rng(0)
    d = meta["dims"]
    a_s, b_s = (ort.InferenceSession(str(root / vision.file)) for root in (small, big))
    for res in sorted(set(ck.spec.pyramid.resolutions)):
        tables = vision_tables(res, d.patch_size, d.merge_size, d.vision_positions)
        x = rng.standard_normal((2, len(tables["pos_idx"]), d.patch_dim)).astype(np.float32)
        a = a_s.run(None, {"pixel_values": x, **tables})
        b = b_s.run(None, {"pixel_values": x, **tables})
        for u, v in zip(a, b, strict=True):
            np.testing.assert_array_equal(u, v)


def test_int8_embeddings_are_rows_with_scales_read_as_float32(exports):
    """int8 bundles store the embedding table as int8 rows and one scale per row (a quarter of
    fp32); the runtime's rows() dequantises only the rows asked for, within half a step."""
    out = exports("int8")
    m = B.load_manifest(out)
    assert m.embeddings.dtype == "int8" and m.embeddings.scales is not None
    table = B.Bundle.open(out).embeddings()
    assert table.table.dtype == np.int8 and table.scales.shape == (m.dims.vocab_size,)
    ids = np.array([0, 5, m.dims.vocab_size - 1])
    rows = table.rows(ids)
    assert rows.dtype == np.float32 and rows.shape == (3, m.dims.hidden_size)
    step = table.scales[ids][:, None]
    np.testing.assert_allclose(rows, table.table[ids] * step)
    fp32 = B.Bundle.open(exports("fp32")).embeddings().rows(ids)
    assert np.all(np.abs(rows - fp32) <= 0.5 * step + 1e-7)
    assert (out / B.EMBEDDINGS_FILE).stat().st_size < 0.3 * (
        exports("fp32") / B.EMBEDDINGS_FILE
    ).stat().st_size


def test_smoothing_is_exact_in_floating_point(ckpt):
    """SmoothQuant's folded scales change the weights and norms but not what a layer computes."""
    import torch

    from memvln_edge.checkpoint import load_checkpoint
    from memvln_export import modules as M
    from memvln_export.parts import LazyState, _LayerState
    from memvln_export.smooth import ActivationStats, SmoothedLayer

    ck = load_checkpoint(ckpt)
    text, _ = M.checkpoint_dims(ck)
    prefix = M.TEXT_PREFIX + "layers.1."
    plain = _LayerState(LazyState(ck.tensors), prefix)
    gen = torch.Generator().manual_seed(0)
    stats = ActivationStats()
    widths = {"attn_in": text.hidden_size, "mlp_in": text.hidden_size,
              "o_in": text.num_heads * text.head_dim,
              "down_in": plain[prefix + "mlp.down_proj.weight"].shape[1]}  # fmt: skip
    for site, n in widths.items():
        stats.absmax[(1, site)] = torch.rand(n, generator=gen) * 50 + 0.1
    smoothed = SmoothedLayer(
        plain, prefix, stats, 1, 0.5, text.num_heads, text.num_kv_heads, text.head_dim
    )
    assert not torch.equal(
        smoothed[prefix + "input_layernorm.weight"], plain[prefix + "input_layernorm.weight"]
    )
    a, b = M.DecoderLayer(plain, prefix, text), M.DecoderLayer(smoothed, prefix, text)
    # A prefill, then a step over that prefill's own KV: the smoothed layer keeps V (and so its
    # cache) in the scaled space and o_proj undoes it; keys are unchanged.
    ang = torch.randn(1, 1, 9, text.head_dim, generator=gen)
    h = torch.randn(1, 9, text.hidden_size, generator=gen)
    empty = torch.zeros(1, text.num_kv_heads, 0, text.head_dim)
    outs = []
    for layer in (a, b):
        first = layer(h[:, :6], ang[:, :, :6].cos(), ang[:, :, :6].sin(),
                      M.causal_bias(torch.ones(1, 6, dtype=torch.int64), 6, 0), empty, empty)  # fmt: skip
        second = layer(h[:, 6:], ang[:, :, 6:].cos(), ang[:, :, 6:].sin(),
                       M.causal_bias(torch.ones(1, 9, dtype=torch.int64), 3, 6), first[1], first[2])  # fmt: skip
        outs.append((first, second))
    (fa, sa), (fb, sb) = outs
    for x, y in ((fb[0], fa[0]), (sb[0], sa[0]), (sb[1], sa[1])):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(sb[2], sa[2])  # V is scaled per channel


def test_int8_recipes_on_activation_outliers(tmp_path):
    """On a checkpoint whose RMSNorm weights carry outlier channels (20-100x): the default int8
    recipe (SmoothQuant) beats plain dynamic int8 by a wide margin with the same graph ops, and
    the blockwise recipe (8-bit MatMulNBits, per-block activations) holds issue 14's stress bar:
    25 dB or more on every decoder case and every action equal to transformers'; the default
    (token: per-token activations) passes its own 20 dB gate with every action equal, where
    smooth alone measured 20.9 / 21.0 dB and 5/6 actions."""
    from memvln_export.geometries import add_outliers
    from memvln_export.tiny import make_checkpoint

    ck = make_checkpoint(tmp_path / "out", "tiny", seed=0)
    assert add_outliers(ck, seed=0) == 2 * 3
    bundles = {}
    for recipe in ("smooth", "dynamic", "blockwise", "token"):
        out = bundles[recipe] = tmp_path / recipe
        # the stress bar is judged on the default 6-step validation; the comparison needs 3
        steps = [] if recipe in ("blockwise", "token") else ["--steps", "3"]
        argv = ["--ckpt", str(ck), "--out", str(out), "--int8", "--int8-recipe", recipe,
                "--quiet", "--force", *steps]  # fmt: skip
        assert cli.main(argv) == 0
    smooth, dynamic, blockwise = (
        B.load_manifest(bundles[r]) for r in ("smooth", "dynamic", "blockwise")
    )
    assert smooth.graphs["decoder"].quantisation.options["smoothquant"]["alpha"] == 0.5
    assert "smoothquant" not in dynamic.graphs["decoder"].quantisation.options
    for case in ("prefill", "suffix"):
        assert (
            _metric(smooth, f"{case}.action_logits", "sqnr_db")
            > _metric(dynamic, f"{case}.action_logits", "sqnr_db") + 3.0
        )
    ops = [
        sorted(n.op_type for n in onnx.load(str(bundles[r] / B.DECODER_FILE)).graph.node)
        for r in ("smooth", "dynamic")
    ]
    assert ops[0] == ops[1]  # the same kernels: no speed cost

    q = blockwise.graphs["decoder"].quantisation
    assert (q.method, q.weight_type, q.block_size) == ("matmul_nbits", "int8", 32)
    assert q.options["accuracy_level"] == 4 and q.options["smoothquant"]["alpha"] == 0.5
    nodes = [n for n in onnx.load(str(bundles["blockwise"] / B.DECODER_FILE)).graph.node]
    nbits = [n for n in nodes if n.op_type == "MatMulNBits"]
    assert nbits and not [n for n in nodes if n.op_type == "MatMulInteger"]
    attrs = {a.name: a.i for a in nbits[0].attribute}
    assert attrs["bits"] == 8 and attrs["accuracy_level"] == 4 and attrs["block_size"] == 32
    for case in ("prefill", "suffix", "one_token"):
        assert _metric(blockwise, f"{case}.action_logits", "sqnr_db") >= 25.0, case
    assert blockwise.parity["agreement"]["rate"] == 1.0
    token = B.load_manifest(bundles["token"])
    assert token.parity["passed"] is True and token.parity["agreement"]["rate"] == 1.0
    for case in ("prefill", "suffix", "one_token"):
        assert _metric(token, f"{case}.action_logits", "sqnr_db") >= 20.0, case


def test_an_export_that_cannot_fit_is_refused_before_any_work(ckpt, tmp_path, monkeypatch, capsys):
    from memvln_export import budget

    monkeypatch.setattr(budget, "available_memory", lambda: 200 * 2**20)
    out = tmp_path / "b"
    assert cli.main(["--ckpt", str(ckpt), "--out", str(out), "--int8", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs about" in err[0] and "0.2 GiB is available" in err[0], err
    assert not out.exists() and not list(tmp_path.glob(".b.partial-*"))


def test_memory_plan_counts_the_largest_part_and_the_streamed_reference(ckpt):
    from memvln_edge.checkpoint import load_checkpoint
    from memvln_export import budget

    ck = load_checkpoint(ckpt)
    layer = sum(
        4 * int(np.prod(i.shape))
        for n, i in ck.tensors.items()
        if n.startswith(budget.TEXT_LAYERS + "0.")
    )
    plan = budget.estimate(ck, "int8", validate=False, text_head=False, validation_tokens=100)
    assert plan.validate_bytes == 0 and plan.largest_part_bytes >= layer
    assert plan.export_bytes == budget.BASE_BYTES + int(
        budget.PART_COPIES * plan.largest_part_bytes
    )
    with_head = budget.estimate(ck, "int8", validate=False, text_head=True, validation_tokens=100)
    vocab, hidden = ck.text_config["vocab_size"], ck.text_config["hidden_size"]
    assert with_head.largest_part_bytes == max(plan.largest_part_bytes, 4 * vocab * hidden)
    short, long = (budget.estimate(ck, "int8", True, False, n) for n in (100, 4000))
    assert long.validate_bytes > short.validate_bytes > plan.export_bytes - 1


def test_fp16_stores_large_kept_fp32_tables_in_half(tmp_path):
    """A large table the fp16 converter declares float16 but leaves float32 (the vision position
    table behind a root-scope Gather) is stored as float16: half the bytes, and the graph
    computes what it computed on the float16-rounded table. The float32 weights of a --keep-fp
    layer are not touched."""
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    from memvln_export.quantize import HALF_STORED_MIN_BYTES, QuantConfig, _fp16
    from memvln_export.trace import TracedGraph

    rows = HALF_STORED_MIN_BYTES // (4 * 64) + 1
    rng = np.random.default_rng(0)
    table = rng.standard_normal((rows, 64)).astype(np.float32)
    kept = rng.standard_normal((64, rows)).astype(np.float32)  # a --keep-fp layer's weight
    graph = helper.make_graph(
        [
            helper.make_node("Gather", ["table", "idx"], ["g"], name="/Gather"),
            helper.make_node("Add", ["g", "small"], ["a"], name="/part/Add"),
            helper.make_node("MatMul", ["a", "kept"], ["out"], name="/keep/MatMul"),
        ],
        "t",
        [helper.make_tensor_value_info("idx", TensorProto.INT64, [None])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [None, rows])],
        [
            numpy_helper.from_array(table, "table"),
            numpy_helper.from_array(np.ones(64, np.float32), "small"),  # below the size
            numpy_helper.from_array(kept, "kept"),
        ],
        # the torch exporter gives every constant a value_info, which the converter retypes
        value_info=[
            helper.make_tensor_value_info("table", TensorProto.FLOAT, [rows, 64]),
            helper.make_tensor_value_info("kept", TensorProto.FLOAT, [64, rows]),
        ],
    )
    src = tmp_path / "src.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), str(src))
    part = TracedGraph("t", "t.onnx", "vision", (), (), False)
    q = _fp16(src, tmp_path / "a.onnx", part, QuantConfig("fp16"), ("/keep/",))
    assert q.options["fp16_stored_fp32_tables"] == ["table"]
    model = onnx.load(str(tmp_path / "a.onnx"))
    types = {i.name: i.data_type for i in model.graph.initializer}
    assert types["table"] == TensorProto.FLOAT16 and types["kept"] == TensorProto.FLOAT
    idx = np.array([0, 3, rows - 1])
    (out,) = ort.InferenceSession(str(tmp_path / "a.onnx")).run(None, {"idx": idx})
    want = (table.astype(np.float16).astype(np.float32)[idx] + 1.0) @ kept
    np.testing.assert_allclose(out, want, rtol=2e-3, atol=2e-2)


def test_the_export_pins_glibcs_mmap_threshold():
    """budget.keep_large_allocations_mapped reaches glibc's mallopt (the export's peak depends
    on it: docs/results.md); elsewhere it is a no-op that says so."""
    import platform

    from memvln_export import budget

    pinned = budget.keep_large_allocations_mapped()
    assert pinned is (platform.system() == "Linux" and platform.libc_ver()[0] == "glibc")

"""Runtime benchmark: steady-state steps/s of the reference vs bundles, reuse on and off.

    python tools/bench_runtime.py [--work DIR] [--precisions fp32,int8,int4] [--steps 8]
                                  [--decoder-chunks 0,512]

On the "bench" checkpoint (29.5 M parameters, 4/8/32 frames at 512/256/128 = 2,048 visual
tokens): exports one bundle per precision (cached in --work), then on the SAME frames measures
the transformers reference (fp32, full recompute every step) and each bundle with reuse on and
off (and, with reuse on, each --decoder-chunks prefill chunk size). Every model first sees `--fill` frames untimed so the pyramid is full (the reference has no
state but its frame memory, so its fill only pushes frames), then `--steps` timed steps.
Reports per-stage p50 latency, steps/s, the ratio to the reference, tokens recomputed/reused,
the decoder's achieved GFLOP/s against onnxruntime's fp32 MatMul rate measured here
(1024x2048x2048), and the process's peak RSS. Ends with one JSON line on stdout.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def gemm_gflops(repeats: int = 10) -> float:
    """onnxruntime CPU fp32 MatMul rate on a 1024x2048 @ 2048x2048 product."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    m, k, n = 1024, 2048, 2048
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["c"])],
        "gemm",
        [
            helper.make_tensor_value_info("a", TensorProto.FLOAT, [m, k]),
            helper.make_tensor_value_info("b", TensorProto.FLOAT, [k, n]),
        ],
        [helper.make_tensor_value_info("c", TensorProto.FLOAT, [m, n])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    a = np.random.default_rng(0).standard_normal((m, k), dtype=np.float32)
    b = np.random.default_rng(1).standard_normal((k, n), dtype=np.float32)
    sess.run(None, {"a": a, "b": b})
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sess.run(None, {"a": a, "b": b})
        times.append(time.perf_counter() - t0)
    del onnx
    return 2 * m * k * n / float(np.median(times)) / 1e9


def decoder_flops(dims, new_tokens: int, total_tokens: int, intermediate: int) -> float:
    """Dense FLOPs of one decoder call: projections + MLP per new token, attention over total.

    The last layer (export/modules.py, DecoderLayer.forward_last) computes K/V for every new
    token but its q/o projections, attention and MLP for the last position only.
    """
    h, nh, kvh, hd = dims.hidden_size, dims.num_heads, dims.num_kv_heads, dims.head_dim
    kv = 2 * (2 * h * kvh * hd)
    rest = 2 * (h * nh * hd + nh * hd * h + 3 * h * intermediate)

    def layer(queries: int) -> float:
        return new_tokens * kv + queries * rest + 2 * 2 * queries * total_tokens * nh * hd

    last = layer(1) if dims.num_deepstack < dims.num_layers else layer(new_tokens)
    return (dims.num_layers - 1) * layer(new_tokens) + last


def frames(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    # A slowly panning scene: consecutive frames differ, like a camera on a moving robot.
    return [np.roll(base, 7 * i, axis=1) for i in range(n)]


def measure(policy, stream: list[np.ndarray], fill: int, fill_push_only: bool = False) -> dict:
    policy.reset("go down the hallway and stop at the red box")
    for f in stream[:fill]:
        if fill_push_only:
            policy.memory.push(f)
        else:
            policy.step(f)
    rows = [policy.step(f) for f in stream[fill:]]
    stages: dict[str, list[float]] = {}
    for r in rows:
        for k, v in r.latency_ms.items():
            stages.setdefault(k, []).append(v)
    total = float(np.mean(stages["total"]))
    return {
        "steps_per_s": 1000.0 / total,
        "latency_ms_p50": {k: float(np.median(v)) for k, v in stages.items()},
        "tokens_recomputed": float(np.mean([r.tokens_recomputed for r in rows])),
        "tokens_reused": float(np.mean([r.tokens_reused for r in rows])),
        "actions": [r.action_id for r in rows],
        "_rows": rows,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", default="runs/bench_runtime")
    parser.add_argument("--precisions", default="fp32,int8,int4")
    parser.add_argument("--steps", type=int, default=8)
    parser.add_argument(
        "--fill", type=int, default=44, help="untimed frames first (44 fills 4/8/32)"
    )
    parser.add_argument(
        "--decoder-chunks",
        default="0,512",
        help="comma list of OnnxPolicy decoder_chunk values to run with reuse on (0 = one "
        "decoder call per step); reuse off always runs with the first",
    )
    args = parser.parse_args(argv)
    try:
        chunks = [int(c) for c in args.decoder_chunks.split(",")]
    except ValueError:
        chunks = []
    if not chunks or min(chunks) < 0:
        print(
            f"error: --decoder-chunks {args.decoder_chunks!r}; expected non-negative integers",
            file=sys.stderr,
        )
        return 2
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    ckpt = work / "bench-ckpt"
    if not (ckpt / "memvln.json").is_file():
        from memvln_export.tiny import make_checkpoint

        make_checkpoint(ckpt, "bench", seed=0, overwrite=True)
    precisions = args.precisions.split(",")
    for p in precisions:
        out = work / f"bundle-{p}"
        if not (out / "manifest.json").is_file():
            print(f"exporting {p} ...", file=sys.stderr)
            subprocess.run(
                ["memvln-export", "--ckpt", str(ckpt), "--out", str(out), f"--{p}", "--overwrite"],
                stdout=subprocess.DEVNULL,  # keep stdout for this script's one JSON line
                check=True,
            )

    from memvln_edge.reference import ReferencePolicy
    from memvln_edge.runtime.onnx_policy import OnnxPolicy

    stream = frames(args.fill + args.steps)
    results: dict[str, dict] = {}
    ref = ReferencePolicy(ckpt, dtype="fp32", device="cpu")
    results["reference-fp32"] = measure(ref, stream, args.fill, fill_push_only=True)
    ref_intermediate = ref.ckpt.text_config["intermediate_size"]
    del ref
    gemm = gemm_gflops()
    variants = [(True, c) for c in chunks] + [(False, chunks[0])]
    for p in precisions:
        for reuse, chunk in variants:
            policy = OnnxPolicy(work / f"bundle-{p}", reuse=reuse, decoder_chunk=chunk)
            name = f"onnx-{p}-{'reuse' if reuse else 'noreuse'}" + (
                f"-chunk{chunk}" if chunk else ""
            )
            res = measure(policy, stream, args.fill)
            rows = res["_rows"]
            total_tokens = [r.tokens_recomputed + r.tokens_reused for r in rows]
            flops = [
                decoder_flops(policy.dims, r.tokens_recomputed, t, ref_intermediate)
                for r, t in zip(rows, total_tokens, strict=True)
            ]
            dec_ms = [r.latency_ms["decoder"] for r in rows]
            res["decoder_gflops_achieved"] = float(np.sum(flops) / (np.sum(dec_ms) / 1000.0) / 1e9)
            res["decoder_fraction_of_gemm_rate"] = res["decoder_gflops_achieved"] / gemm
            res["agreement_with_reference"] = float(
                np.mean(np.array(res["actions"]) == np.array(results["reference-fp32"]["actions"]))
            )
            results[name] = res
            del policy
    from memvln_edge.hostinfo import host_description

    ref_sps = results["reference-fp32"]["steps_per_s"]
    summary = {
        "bench": "runtime",
        "machine": host_description(),
        "provider": "CPUExecutionProvider",
        "checkpoint": "bench (29.5M params, pyramid 4/8/32 at 512/256/128)",
        "fill": args.fill,
        "timed_steps": args.steps,
        "gemm_fp32_gflops": gemm,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "models": {},
    }
    for name, res in results.items():
        res.pop("_rows")
        res["speedup_vs_reference"] = res["steps_per_s"] / ref_sps
        summary["models"][name] = res
        print(
            f"{name:24s} {res['steps_per_s']:7.2f} steps/s  x{res['speedup_vs_reference']:5.2f}  "
            f"recomputed {res['tokens_recomputed']:7.1f} reused {res['tokens_reused']:7.1f}  "
            f"p50 {json.dumps({k: round(v, 1) for k, v in res['latency_ms_p50'].items()})}",
            file=sys.stderr,
        )
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

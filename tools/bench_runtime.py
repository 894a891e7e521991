"""Runtime benchmark: steady-state steps/s of the reference vs bundles, reuse on and off.

    python -m tools.bench_runtime [--work DIR] [--precisions fp32,int8,int4] [--steps 8]
                                  [--decoder-chunks 0,512]
    python -m tools.bench_runtime --size 2b ...   (real sizes: tools/bench_realsize.py)

On the "bench" checkpoint (29.5 M parameters, 4/8/32 frames at 512/256/128 = 2,048 visual
tokens): exports one bundle per precision (cached in --work), then on the SAME frames measures
the transformers reference (fp32, full recompute every step) and each bundle with reuse on and
off (and, with reuse on, each --decoder-chunks prefill chunk size). Every model first sees
`--fill` frames untimed so the pyramid is full (the reference has no state but its frame memory,
so its fill only pushes frames), then `--steps` timed steps. Reports per-stage p50 and mean
latency, steps/s, the ratio to the reference, tokens recomputed/reused, the decoder's achieved
GFLOP/s against onnxruntime's fp32 MatMul rate measured here (1024x2048x2048), and the process's
peak RSS.

With int8 among the precisions it also reports a "bound" for the int8 + reuse row (the first
--decoder-chunks value): the least time its steps could take with this onnxruntime's kernels at
the best rates measured here. It counts only the decoder's int8 weight MatMuls (timed as the
bundle's DynamicQuantizeLinear + MatMulInteger groups), its causal attention with the masked half
skipped (at GroupQueryAttention's full-row rate, or the fp32 MatMul rate), and the new frame
through the vision tower; everything else is free (tools/speedbound.py). It is an estimate of the ceiling
for these kernels on this machine, not a proof about other kernels. Ends with one JSON line on
stdout.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np

from tools.common import bundle_once, checkpoint_once, panning_frames, stats, tool
from tools.speedbound import decoder_flops, gemm_gflops, speed_bound


def measure(policy, stream: list[np.ndarray], fill: int, fill_push_only: bool = False) -> dict:
    policy.reset("go down the hallway and stop at the red box")
    for f in stream[:fill]:
        if fill_push_only:
            policy.memory.push(f)
        else:
            policy.step(f)
    rows = [policy.step(f) for f in stream[fill:]]
    return {**stats(rows), "_rows": rows}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if any(a == "--size" or a.startswith("--size=") for a in argv):
        # Real sizes: per-model child processes and a video (tools/bench_realsize.py).
        return subprocess.call(tool("bench_realsize", *argv))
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
    ckpt = checkpoint_once(work / "bench-ckpt", "bench")
    precisions = args.precisions.split(",")
    for p in precisions:
        bundle_once(ckpt, work / f"bundle-{p}", p)

    from memvln_edge.reference import ReferencePolicy
    from memvln_edge.runtime.onnx_policy import OnnxPolicy

    stream = panning_frames(args.fill + args.steps)
    results: dict[str, dict] = {}
    ref = ReferencePolicy(ckpt, dtype="fp32", device="cpu")
    results["reference-fp32"] = measure(ref, stream, args.fill, fill_push_only=True)
    ref_intermediate = ref.ckpt.text_config["intermediate_size"]
    ref_vision = ref.ckpt.vision_config
    pyramid_resolutions = ref.pyramid.resolutions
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
            dims = policy.dims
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
    int8_reuse = "onnx-int8-reuse" + (f"-chunk{chunks[0]}" if chunks[0] else "")
    if int8_reuse in results:
        # The ceiling for the fastest format on a CPU: the int8 + reuse row at kernel rates.
        summary["bound"] = {
            "model": int8_reuse,
            **speed_bound(
                dims,
                ref_intermediate,
                ref_vision,
                pyramid_resolutions[0],
                results["reference-fp32"]["latency_ms_mean"]["total"],
                results[int8_reuse]["_rows"],
                gemm_gflops(best=True),
            ),
        }
        b = summary["bound"]
        print(
            f"bound for {int8_reuse}: floor decoder {b['decoder_floor_ms']:.0f} ms (measured "
            f"{b['decoder_measured_ms']:.0f}) + new frame {b['vision_floor_ms_new_frame']:.0f} ms "
            f"(measured rest {b['non_decoder_measured_ms']:.0f}): at most "
            f"x{b['max_speedup']:.2f}, x{b['max_speedup_attention_at_fp32_gemm_rate']:.2f} with "
            f"attention at the fp32 MatMul rate, x{b['max_speedup_decoder_only']:.2f} with vision "
            "free too",
            file=sys.stderr,
        )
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

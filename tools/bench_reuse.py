"""Approximate KV reuse benchmark: steps/s of the reference, exact reuse and approximate reuse.

    python -m tools.bench_reuse [--work DIR] [--precision int8] [--steps 48] [--fill 44]
                                [--refresh 4,8,16,0] [--decoder-chunk 512]
                                [--size bench|2b|4b|8b [--layers TEXT,VISION]]

On the "bench" checkpoint (29.5 M parameters, 4/8/32 frames at 512/256/128, tools/bench_runtime.py
builds the same one), or with --size on a random checkpoint of a released Qwen3-VL geometry
(tools/make_checkpoint.py --size, cut to --layers): exports one bundle (cached in --work; without validation: this measures
speed), then on the SAME frames measures, in one run, the transformers reference (fp32, full
recompute every step), the bundle with exact reuse, and the bundle with approximate reuse at
each --refresh interval (0 = never). Every bundle first steps through --fill untimed frames (the
pyramid fills and the refresh schedule runs from the episode's first step), then --steps timed
steps; the models take turns on each frame (tools/bench_reuse.py, interleaved), so that the
load of a shared machine weighs on all of them alike. Reports steps/s, the ratio to the reference and to exact reuse, tokens recomputed /
reused / re-rotated, per-stage latency, and, against exact reuse on the same timed frames, top-1
agreement, mean KL(exact || approximate) and the largest logit difference (random weights: a
measure of the drift, not of navigation; docs/reuse.md has the MiniWorld fidelity). Ends with one
JSON line on stdout.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import sys
from pathlib import Path

import numpy as np

from memvln_edge.defaults import DEFAULT_INSTRUCTION
from memvln_edge.evaluation.fidelity import kl_divergence
from memvln_edge.hostinfo import host_description
from memvln_edge.runtime.onnx_policy import OnnxPolicy
from tools.common import bundle_once, checkpoint_once, panning_frames, refresh_list, stats


def interleaved(policies: dict, stream: list[np.ndarray], fill: int) -> dict[str, list]:
    """Every policy on the same frames, one step each per frame in turn (the order rotating),
    so that a machine whose load changes during the run slows every model alike. The
    reference's fill only pushes frames (its one state is its frame memory)."""
    for policy in policies.values():
        policy.reset(DEFAULT_INSTRUCTION)
    for f in stream[:fill]:
        for name, policy in policies.items():
            if name.startswith("reference"):
                policy.memory.push(f)
            else:
                policy.step(f)
    names = list(policies)
    rows: dict[str, list] = {n: [] for n in names}
    for i, f in enumerate(stream[fill:]):
        for name in names[i % len(names) :] + names[: i % len(names)]:
            rows[name].append(policies[name].step(f))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", default="runs/bench_reuse")
    parser.add_argument("--precision", default="int8", choices=("fp32", "fp16", "int8", "int4"))
    parser.add_argument("--steps", type=int, default=48)
    parser.add_argument(
        "--fill", type=int, default=44, help="untimed frames first (44 fills 4/8/32)"
    )
    parser.add_argument(
        "--refresh", default="4,8,16,0", help="comma list of refresh intervals (0 = never)"
    )
    parser.add_argument(
        "--decoder-chunk",
        type=int,
        default=512,
        help="decoder_chunk for every bundle run (512: the cpu profile's)",
    )
    parser.add_argument("--no-reference", action="store_true", help="skip the transformers run")
    parser.add_argument("--size", default="bench", choices=("bench", "2b", "4b", "8b"))
    parser.add_argument("--layers", default="", help="TEXT,VISION layers of a --size cut")
    args = parser.parse_args(argv)
    layers = [x.strip() for x in args.layers.split(",") if x.strip()]
    refreshes = refresh_list(args.refresh)
    if refreshes is None:
        print(f"error: --refresh {args.refresh!r}; expected integers >= 0", file=sys.stderr)
        return 2
    if args.steps < 1 or args.fill < 0 or args.decoder_chunk < 0:
        print("error: expected --steps >= 1, --fill >= 0, --decoder-chunk >= 0", file=sys.stderr)
        return 2
    if (
        len(layers) not in (0, 2)
        or not all(x.isdigit() and int(x) > 0 for x in layers)
        or (layers and args.size == "bench")
    ):
        print(
            f"error: --layers {args.layers!r}; expected two positive integers TEXT,VISION with "
            "--size 2b|4b|8b",
            file=sys.stderr,
        )
        return 2
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    name = "bench" if args.size == "bench" else "x".join([args.size, *layers])
    cut = ["--text-layers", layers[0], "--vision-layers", layers[1]] if layers else []
    ckpt = checkpoint_once(work / f"{name}-ckpt", args.size, *cut)
    out = f"bundle-{args.precision}" if name == "bench" else f"{name}-{args.precision}"
    bundle = bundle_once(ckpt, work / out, args.precision, "--no-validate")

    stream = panning_frames(args.fill + args.steps)
    policies: dict[str, object] = {}
    if not args.no_reference:
        from memvln_edge.reference import ReferencePolicy

        policies["reference-fp32"] = ReferencePolicy(ckpt, dtype="fp32", device="cpu")
    for mode, refresh in [("exact", 1)] + [("approximate", r) for r in refreshes]:
        policy = OnnxPolicy(
            bundle, reuse_mode=mode, refresh=refresh, decoder_chunk=args.decoder_chunk
        )
        policies[policy.name] = policy
    print(f"measuring {', '.join(policies)}, interleaved ...", file=sys.stderr)
    rows = interleaved(policies, stream, args.fill)
    results: dict[str, dict] = {}
    logits: dict[str, np.ndarray] = {}
    for name, policy in policies.items():
        res = stats(rows[name])
        if name != "reference-fp32":
            res["tokens_rerotated"] = float(np.mean([r.tokens_rerotated for r in rows[name]]))
            res["counters"] = dict(vars(policy.counters))  # fill and timed steps together
        logits[name] = np.stack([r.logits for r in rows[name]])
        results[name] = res
    exact_name = next(n for n in results if n.startswith("onnx") and "approx" not in n)
    ex = logits[exact_name]
    base = {
        "reference": results.get("reference-fp32", {}).get("steps_per_s"),
        "exact": results[exact_name]["steps_per_s"],
    }
    for name, res in results.items():
        for key, sps in base.items():
            res[f"speedup_vs_{key}"] = res["steps_per_s"] / sps if sps else None
        if name in logits:
            lg = logits[name]
            res["agreement_with_exact"] = float(np.mean(lg.argmax(1) == ex.argmax(1)))
            res["kl_vs_exact_mean"] = float(
                np.mean([kl_divergence(a, b) for a, b in zip(ex, lg, strict=True)])
            )
            res["logit_max_abs_diff_vs_exact"] = float(np.abs(lg - ex).max())
        print(
            f"{name:32s} {res['steps_per_s']:6.2f} steps/s  "
            f"x{res['speedup_vs_reference'] or float('nan'):5.2f} ref  "
            f"x{res['speedup_vs_exact']:5.2f} exact  recomputed {res['tokens_recomputed']:7.1f} "
            f"reused {res['tokens_reused']:7.1f} rerotated {res.get('tokens_rerotated', 0):7.1f}",
            file=sys.stderr,
        )
    print(
        json.dumps(
            {
                "bench": "reuse",
                "machine": host_description(),
                "provider": "CPUExecutionProvider",
                "checkpoint": {"size": args.size, "text_vision_layers": [int(n) for n in layers]},
                "pyramid": dataclasses.asdict(policies[exact_name].pyramid),
                "precision": args.precision,
                "decoder_chunk": args.decoder_chunk,
                "fill": args.fill,
                "timed_steps": args.steps,
                "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                "models": results,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

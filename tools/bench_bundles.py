"""Bundles of one checkpoint against each other, in one process, on the same frames, interleaved.

    python -m tools.bench_bundles BUNDLE [BUNDLE ...] [--steps 6] [--fill 44] [--chunk 512]

Each bundle gets an OnnxPolicy (prefix reuse on, the cpu profile's 512-token prefill chunks)
and first sees --fill frames untimed, so the pyramid is full. The timed steps then alternate
between the bundles frame by frame (bundle A step t, bundle B step t, ..., then t + 1), so a
machine whose load drifts during the run slows every bundle alike: the ratios stay
comparable where sequential runs on a shared machine would not be. The frames are a slowly
panning random scene (a camera on a moving robot: consecutive frames differ).

Reports per bundle the mean step and decoder time, the ratio of each to the first bundle's,
the quantisation of its decoder, and how often its actions equal the first bundle's. Ends with
one JSON line on stdout.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def panning_frames(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    return [np.roll(base, 7 * i, axis=1) for i in range(n)]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundles", nargs="+", type=Path)
    p.add_argument("--steps", type=int, default=6)
    p.add_argument("--fill", type=int, default=44, help="untimed frames first (44 fills 4/8/32)")
    p.add_argument("--chunk", type=int, default=512, help="prefill chunk (0: one call)")
    args = p.parse_args(argv)
    for b in args.bundles:
        if not (b / "manifest.json").is_file():
            print(f"error: {b}: no manifest.json; expected an exported bundle", file=sys.stderr)
            return 2
    if args.steps < 1 or args.fill < 0:
        print("error: --steps must be >= 1 and --fill >= 0", file=sys.stderr)
        return 2

    from memvln_edge.hostinfo import host_description
    from memvln_edge.runtime.onnx_policy import OnnxPolicy

    stream = panning_frames(args.fill + args.steps)
    policies = {}
    for b in args.bundles:
        t0 = time.perf_counter()
        policy = OnnxPolicy(b, decoder_chunk=args.chunk)
        policy.reset("go down the hallway and stop at the red box")
        load_s = time.perf_counter() - t0
        for f in stream[: args.fill]:
            policy.step(f)
        policies[str(b)] = (policy, load_s, [])
        print(f"{b}: loaded in {load_s:.1f} s, filled", file=sys.stderr, flush=True)
    for f in stream[args.fill :]:
        for _policy, _load, rows in policies.values():
            rows.append(_policy.step(f))

    first = next(iter(policies.values()))[2]
    results = {}
    for name, (policy, load_s, rows) in policies.items():
        q = policy.bundle.manifest.graphs["decoder"].quantisation
        total = float(np.mean([r.latency_ms["total"] for r in rows]))
        decoder = float(np.mean([r.latency_ms["decoder"] for r in rows]))
        results[name] = {
            "precision": policy.bundle.precision,
            "decoder_quantisation": {
                "method": q.method,
                "weight_type": q.weight_type,
                "block_size": q.block_size,
                "accuracy_level": q.options.get("accuracy_level"),
                "smoothquant": "smoothquant" in q.options,
            },
            "load_s": round(load_s, 1),
            "step_ms_mean": total,
            "decoder_ms_mean": decoder,
            "tokens_recomputed": float(np.mean([r.tokens_recomputed for r in rows])),
            "actions": [r.action_id for r in rows],
            "actions_as_first": float(
                np.mean([a.action_id == b.action_id for a, b in zip(rows, first, strict=True)])
            ),
        }
    base = next(iter(results.values()))
    for res in results.values():
        res["step_time_vs_first"] = res["step_ms_mean"] / base["step_ms_mean"]
        res["decoder_time_vs_first"] = res["decoder_ms_mean"] / base["decoder_ms_mean"]
    print(
        json.dumps(
            {
                "bench": "bundles",
                "machine": host_description(),
                "fill": args.fill,
                "timed_steps": args.steps,
                "chunk": args.chunk,
                "interleaved": True,
                "bundles": results,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

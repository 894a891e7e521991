"""Benchmark one optimisation step of tools/train_miniworld.py (not a test).

    python -m tools.bench_train_step [--ckpt memvln_edge/data/miniworld-policy] [--steps 12]
                                     [--configs 1:conv,1:linear,2:conv,2:linear,2:linear:batched]
                                     [--repeats 2]

Builds one episode of random frames with ReferencePolicy.build_inputs (steps + 40 decisions)
and times the trainer's collate + action loss + backward + clip + AdamW on 32-decision batches
(consecutive windows with a full pyramid, constant learning rate; the trainer shuffles across
episodes and left-pads), for each ``THREADS:PATCH_EMBED[:VISION_ATTENTION]`` config (patch
embedding ``conv`` or ``linear``, attention ``loop``, the default, or ``batched``; the JSON keys
always spell all three, e.g. ``2:linear:loop``). Each config runs in its own child process
(torch's thread pool is fixed once it starts), the list is repeated ``--repeats`` times interleaved, and the median step time of each run (first two
steps dropped) is reported. Ends with one JSON line on stdout.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from memvln_edge.checkpoint import load_checkpoint
from memvln_edge.errors import MemVLNError
from memvln_edge.hostinfo import host_description
from tools.common import tool

ROOT = Path(__file__).resolve().parents[1]


def child(ckpt: str, threads: int, embed: str, attention: str, steps: int) -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(threads)

    from memvln_edge.reference import ReferencePolicy
    from tools import train_miniworld as tm

    torch.manual_seed(0)
    policy = ReferencePolicy(ckpt, dtype="fp32", device="cpu")
    tm.apply_speed_options(policy.model, embed, attention)
    store, samples, keys = tm.FrameStore(), [], []
    rng = np.random.default_rng(0)
    policy.reset("go to the red box")
    for _ in range(steps + 40):
        frame = rng.integers(0, 256, (96, 96, 3), dtype=np.uint8)
        keys.append(store.add(frame))
        _, seq = policy.build_inputs(frame)
        samples.append(
            tm.Sample(
                seq.input_ids.astype(np.int32),
                seq.position_ids.astype(np.int32),
                tuple((keys[s.frame], s.resolution) for s in seq.frames),
                int(rng.integers(0, 10)),
            )
        )
    pad = policy.ckpt.tokenizer.token_to_id("<|endoftext|>")
    model = policy.model
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    times = []
    for i in range(steps):
        t0 = time.perf_counter()
        batch = tm.collate(samples[8 + i : 40 + i], store, policy.ckpt.vision, pad)
        tm.optimisation_step(model, opt, batch, policy.action_ids, i)
        times.append(time.perf_counter() - t0)
    return {
        "threads": threads,
        "patch_embed": embed,
        "vision_attention": attention,
        "step_s": float(np.median(times[2:])),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", default=str(ROOT / "memvln_edge" / "data" / "miniworld-policy"))
    parser.add_argument("--steps", type=int, default=12)
    parser.add_argument("--configs", default="1:conv,1:linear,2:conv,2:linear,2:linear:batched")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        threads, embed, attention = args.child.split(":")
        print(json.dumps(child(args.ckpt, int(threads), embed, attention, args.steps)))
        return 0
    configs = []
    for item in args.configs.split(","):
        threads, _, rest = item.partition(":")
        embed, colon, attention = rest.partition(":")
        attention = attention if colon else "loop"
        if (
            not threads.isdigit()
            or int(threads) < 1
            or embed not in ("conv", "linear")
            or attention not in ("loop", "batched")
        ):
            print(
                f"error: --configs item {item!r}; expected THREADS:conv|linear[:loop|batched]",
                file=sys.stderr,
            )
            return 2
        configs.append(f"{int(threads)}:{embed}:{attention}")
    if args.steps < 3 or args.repeats < 1:
        print("error: --steps must be >= 3 and --repeats >= 1", file=sys.stderr)
        return 2
    try:
        load_checkpoint(args.ckpt)
    except MemVLNError as exc:
        print(f"error: --ckpt {args.ckpt}: {exc}", file=sys.stderr)
        return 2
    runs: dict[str, list[float]] = {c: [] for c in configs}
    for _ in range(args.repeats):
        for config in configs:
            proc = subprocess.run(
                tool("bench_train_step", "--ckpt", args.ckpt, "--steps", str(args.steps))
                + ["--child", config],
                capture_output=True,
                text=True,
            )
            if proc.returncode != 0:
                sys.stderr.write(proc.stderr)
                print(f"error: the {config} run failed (above)", file=sys.stderr)
                return 1
            result = json.loads(proc.stdout.strip().splitlines()[-1])
            runs[config].append(result["step_s"])
            print(f"{config:18s} {result['step_s']:.3f} s/step", file=sys.stderr)
    base = min(runs[configs[0]])
    summary = {
        "bench": "train_step",
        "machine": host_description(),
        "batch_size": 32,
        "steps_per_run": args.steps,
        "configs": {
            c: {"step_s_runs": v, "step_s_best": min(v), "speedup_vs_first": base / min(v)}
            for c, v in runs.items()
        },
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

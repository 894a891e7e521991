"""Evaluate a MemVLN checkpoint (or a random policy) on MiniWorld episodes with VLN-CE metrics.

    python -m tools.eval_policy --ckpt DIR --env miniworld:hallway [--env miniworld:rooms]
                                [--seeds 0-49] [--policy trained|random] [--shuffle-instructions]
                                [--max-steps 500] [--seed 0] [--threads 1]

The trained policy is memvln_edge.reference.ReferencePolicy (fp32, CPU): one forward pass per
decision, argmax over the ten action tokens, and each mid-level action is executed as its
low-level steps through memvln_edge.metrics.run_episode. ``--policy random`` draws the mid-level
action uniformly from a generator seeded by --seed. ``--shuffle-instructions`` gives every
episode another episode's instruction (a seeded derangement), to measure how much the policy
relies on the language. Prints one line per family and ends with ONE JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from memvln_edge.actions import NUM_ACTIONS, to_low_level
from memvln_edge.errors import MemVLNError
from memvln_edge.metrics import aggregate, run_episode
from memvln_edge.sim import make_env, make_episodes, parse_env_spec, parse_seeds

POLICIES = ("trained", "random")
REPORTED = ("sr", "spl", "ndtw", "ne", "os", "steps")
RANDOM_RESOLUTION = 96  # frames a random policy never looks at


def derangement(n: int, rng: np.random.Generator) -> np.ndarray:
    """A permutation of range(n) without fixed points (n >= 2)."""
    while True:
        perm = rng.permutation(n)
        if n < 2 or not np.any(perm == np.arange(n)):
            return perm


def shuffle_instructions(episodes: list, seed: int) -> list:
    """Every episode gets another episode's instruction (seeded derangement)."""
    perm = derangement(len(episodes), np.random.default_rng(seed))
    return [
        dataclasses.replace(ep, instruction=episodes[j].instruction)
        for ep, j in zip(episodes, perm, strict=True)
    ]


def make_act_fn(kind: str, policy=None, seed: int = 0):
    """(reset(instruction), act(frame) -> low-level steps) for a trained or a random policy."""
    if kind == "trained":
        return policy.reset, lambda frame: to_low_level(policy.step(frame).action_id)
    rng = np.random.default_rng(seed)
    return (lambda _instruction: None), (
        lambda _frame: to_low_level(int(rng.integers(NUM_ACTIONS)))
    )


def evaluate(
    ckpt: str | Path | None,
    family: str,
    seeds: Sequence[int],
    kind: str = "trained",
    shuffle: bool = False,
    max_steps: int = 500,
    seed: int = 0,
    policy=None,
) -> dict[str, float]:
    """Aggregate VLN-CE metrics of one family over ``seeds``; pass ``policy`` to reuse a model."""
    if kind not in POLICIES:
        raise MemVLNError(f"policy {kind!r} is unknown; expected one of {', '.join(POLICIES)}")
    if kind == "trained" and policy is None:
        if ckpt is None:
            raise MemVLNError("the trained policy needs --ckpt DIR")
        from memvln_edge.reference import ReferencePolicy

        policy = ReferencePolicy(ckpt, dtype="fp32", device="cpu")
    resolution = max(policy.pyramid.resolutions) if policy is not None else RANDOM_RESOLUTION
    episodes = make_episodes(family, seeds)
    if shuffle:
        episodes = shuffle_instructions(episodes, seed)
    reset, act = make_act_fn(kind, policy, seed)
    env, _ = make_env(f"miniworld:{family}", resolution)
    runs = []
    try:
        for ep in episodes:
            reset(ep.instruction)
            runs.append(run_episode(env, ep, act, max_steps).metrics)
    finally:
        env.close()
    return aggregate(runs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", default=None, help="MemVLN checkpoint directory")
    parser.add_argument(
        "--env",
        action="append",
        default=None,
        help="miniworld:FAMILY (repeatable; default miniworld:hallway)",
    )
    parser.add_argument("--seeds", default="0-49", help="held-out seeds, e.g. 0-49")
    parser.add_argument("--policy", choices=POLICIES, default="trained")
    parser.add_argument("--shuffle-instructions", action="store_true")
    parser.add_argument("--max-steps", type=int, default=500, help="low-level steps per episode")
    parser.add_argument("--seed", type=int, default=0, help="random policy / shuffle seed")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    try:
        import torch

        torch.set_num_threads(args.threads)
        seeds = parse_seeds(args.seeds)
        families = [parse_env_spec(e).family for e in (args.env or ["miniworld:hallway"])]
        policy, digest = None, None
        if args.policy == "trained":
            from memvln_edge.reference import ReferencePolicy

            if args.ckpt is None:
                raise MemVLNError("the trained policy needs --ckpt DIR")
            policy = ReferencePolicy(args.ckpt, dtype="fp32", device="cpu")
            digest = policy.ckpt.digest()
        results = {}
        for fam in families:
            agg = evaluate(
                args.ckpt,
                fam,
                seeds,
                args.policy,
                args.shuffle_instructions,
                args.max_steps,
                args.seed,
                policy,
            )
            results[fam] = {k: round(agg[k], 4) for k in REPORTED} | {
                "episodes": int(agg["episodes"])
            }
            print(
                f"{fam:8s} "
                + "  ".join(f"{k.upper()}={results[fam][k]:.3f}" for k in REPORTED)
                + f"  (n={results[fam]['episodes']})",
                flush=True,
            )
    except MemVLNError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(
        json.dumps(
            {
                "ckpt": str(args.ckpt) if args.ckpt else None,
                "digest": digest,
                "policy": args.policy,
                "shuffle_instructions": args.shuffle_instructions,
                "seeds": args.seeds,
                "max_steps": args.max_steps,
                "seed": args.seed,
                "families": results,
                "seconds": round(time.perf_counter() - t0, 1),
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

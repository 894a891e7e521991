"""Write MiniWorld frames along expert trajectories to a folder of PNGs (calibration data).

    python -m tools.sim_frames OUT [--env miniworld:rooms] [--env miniworld:hallway]
                               [--seeds 6000-6003] [--every 1] [--resolution 96]

`memvln-export --int8 --qdq --frames OUT` fits its activation scales to the first half of these
frames and validates on the second half: the distribution the policy sees at inference, where
smooth random scenes are a stand-in. Each episode is driven by the oracle expert
(`expert_mid_level_action`, executed as its low-level steps) until STOP or 40 decisions; every
`--every`-th decision frame is written as `{seed}_{family}_{decision:03d}.png`: seed first, so in
file-name order each half of the folder holds whole episodes of every family. The default seeds 6000+ are outside every range the trainer
(1000-4999, validation 5000+) and the held-out evaluation (0-99) use. OUT must not exist; it is
written whole or not at all. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

from PIL import Image

from memvln_edge.actions import to_low_level
from memvln_edge.errors import MemVLNError
from memvln_edge.sim import (
    expert_mid_level_action,
    make_env,
    make_episodes,
    parse_env_spec,
    parse_seeds,
)

MAX_DECISIONS = 40


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path)
    p.add_argument("--env", action="append", default=None, help="miniworld:FAMILY (repeatable)")
    p.add_argument("--seeds", default="6000-6003")
    p.add_argument("--every", type=int, default=1, help="keep every N-th decision frame")
    p.add_argument("--resolution", type=int, default=96, help="rendered frame side in pixels")
    args = p.parse_args(argv)

    try:
        seeds = parse_seeds(args.seeds)
        if args.every < 1 or args.resolution < 16:
            raise MemVLNError(
                f"--every {args.every} / --resolution {args.resolution}; expected >= 1 / >= 16"
            )
        if args.out.exists():
            raise MemVLNError(f"{args.out}: already exists; expected a new folder")
        specs = args.env or ["miniworld:rooms"]
        for spec in specs:
            parse_env_spec(spec)
    except MemVLNError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2

    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{args.out.name}.", dir=args.out.parent))
    written = 0
    try:
        for spec in specs:
            env, family = make_env(spec, args.resolution)
            try:
                for ep in make_episodes(family, seeds):
                    frame = env.reset(ep)
                    for decision in range(MAX_DECISIONS):
                        if decision % args.every == 0:
                            name = f"{ep.seed}_{family}_{decision:03d}.png"
                            Image.fromarray(frame).save(tmp / name)
                            written += 1
                        action = expert_mid_level_action(env, ep)
                        if action == 0:
                            break
                        for low in to_low_level(action):
                            result = env.step(low)
                        frame = result.frame
            finally:
                env.close()
        tmp.rename(args.out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(json.dumps({"out": str(args.out), "frames": written, "envs": specs, "seeds": seeds}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

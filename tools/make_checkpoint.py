"""Write a random MemVLN checkpoint: python tools/make_checkpoint.py OUT [--size tiny|bench] [--seed N]."""

from __future__ import annotations

import argparse
import sys

from memvln_edge.errors import MemVLNError
from memvln_export.tiny import SIZES, make_checkpoint


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("out", help="directory to create")
    parser.add_argument("--size", choices=sorted(SIZES), default="tiny")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--shard-size", default=None, help="e.g. 200KB to write a sharded checkpoint"
    )
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    try:
        path = make_checkpoint(args.out, args.size, args.seed, args.shard_size, args.overwrite)
    except MemVLNError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

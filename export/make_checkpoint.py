"""Write a random MemVLN checkpoint (also `python -m memvln_export.make_checkpoint`).

    python -m tools.make_checkpoint OUT [--size tiny|bench] [--seed N] [--shard-size 200KB]
    python -m tools.make_checkpoint OUT --size 2b|4b|8b [--text-layers N] [--vision-layers M]
                                        [--init normal|transformers] [--outliers]

tiny / bench: small models for tests and the runtime benchmark (memvln_export.tiny). 2b / 4b / 8b:
the released Qwen3-VL-{2B,4B,8B}-Instruct geometries in bf16, written shard by shard
(memvln_export.geometries; the full 4B is 8.9 GB), optionally cut to fewer layers.

Exit status: 0 written (its path on stdout); 2 bad input; 130/143 interrupted (the temporary
directory removed, nothing written at OUT).
"""

from __future__ import annotations

import argparse
import signal
import sys

from memvln_edge.errors import MemVLNError
from memvln_export.geometries import (
    INITS,
    RELEASED,
    add_outliers,
    make_real_checkpoint,
    parse_bytes,
)
from memvln_export.tiny import SIZES, make_checkpoint


def _terminate(signum, _frame):
    raise KeyboardInterrupt(f"signal {signum}")  # unwinds the writer's temp dir, like Ctrl-C


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        raise MemVLNError(message)


def main(argv: list[str] | None = None) -> int:
    parser = _Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("out", help="directory to create")
    parser.add_argument("--size", choices=sorted(SIZES) + sorted(RELEASED), default="tiny")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--shard-size", default=None, help="e.g. 200KB (tiny/bench) or 2GB (real sizes, default)"
    )
    parser.add_argument("--text-layers", type=int, default=None, help="2b/4b/8b: cut the depth")
    parser.add_argument("--vision-layers", type=int, default=None, help="2b/4b/8b: cut the depth")
    parser.add_argument(
        "--outliers",
        action="store_true",
        help="scale 4 channels of every text RMSNorm weight by 20-100x (activation-outlier stress)",
    )
    parser.add_argument(
        "--init",
        choices=INITS,
        default="normal",
        help="2b/4b/8b: how the weights are drawn: 'normal' (N(0, 0.02), written shard by shard) "
        "or 'transformers' (the library's own initialisation and save_pretrained, as a user's "
        "checkpoint is made; the whole bf16 model in memory)",
    )
    parser.add_argument("--overwrite", action="store_true")
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        args = parser.parse_args(argv)
        if args.size in RELEASED:
            shard = parse_bytes(args.shard_size) if args.shard_size else None
            path = make_real_checkpoint(
                args.out,
                args.size,
                args.text_layers,
                args.vision_layers,
                args.seed,
                **({"shard_bytes": shard} if shard else {}),
                overwrite=args.overwrite,
                init=args.init,
            )
        else:
            if args.text_layers is not None or args.vision_layers is not None:
                raise MemVLNError(
                    f"--text-layers/--vision-layers apply to --size 2b|4b|8b; got --size {args.size}"
                )
            if args.init != "normal":
                raise MemVLNError(
                    f"--init {args.init} applies to --size 2b|4b|8b; got --size {args.size}"
                )
            path = make_checkpoint(args.out, args.size, args.seed, args.shard_size, args.overwrite)
        if args.outliers:
            add_outliers(path, args.seed)
    except MemVLNError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print("error: interrupted; nothing was written", file=sys.stderr)
        return 143 if "signal" in str(exc) else 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The embedded default: what `memvln-edge run` uses when given no model.

The shipped MiniWorld policy (memvln_edge/data/miniworld-policy, trained by
tools/train_miniworld.py) when present, else a random tiny checkpoint, exported once to an int8
bundle in the cache directory ($MEMVLN_EDGE_CACHE, default ~/.cache/memvln-edge). The cached
bundle's name carries the checkpoint's digest, so a new shipped policy is exported anew instead
of running a stale bundle. Building it needs the `export` extra (torch); running it afterwards
does not.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from memvln_edge.errors import MemVLNError

SHIPPED_CHECKPOINT = Path(__file__).parent / "data" / "miniworld-policy"
DEFAULT_PRECISION = "int8"


def cache_dir() -> Path:
    return Path(os.environ.get("MEMVLN_EDGE_CACHE", Path.home() / ".cache" / "memvln-edge"))


def default_checkpoint() -> Path:
    """The shipped trained checkpoint, or a random tiny one built in the cache."""
    if (SHIPPED_CHECKPOINT / "memvln.json").is_file():
        return SHIPPED_CHECKPOINT
    path = cache_dir() / "tiny-checkpoint"
    if not (path / "memvln.json").is_file():
        from memvln_export.tiny import make_checkpoint

        print(f"memvln-edge: building a random tiny checkpoint in {path}", file=sys.stderr)
        make_checkpoint(path, "tiny", seed=0, overwrite=True)
    return path


def default_bundle() -> Path:
    """The default bundle directory, exported on first use.

    int8 (the CPU speed format) for the shipped trained policy; fp32 for the random fallback,
    whose near-tied random logits need not survive int8's parity gate.
    """
    from memvln_edge.checkpoint import load_checkpoint

    shipped = (SHIPPED_CHECKPOINT / "memvln.json").is_file()
    ckpt_name = "miniworld-policy" if shipped else "tiny"
    precision = DEFAULT_PRECISION if shipped else "fp32"
    digest = load_checkpoint(default_checkpoint()).digest()
    path = cache_dir() / f"{ckpt_name}-{digest[:12]}-{precision}"
    if (path / "manifest.json").is_file():
        return path
    try:
        from memvln_export.quantize import QuantConfig
        from memvln_export.writer import ExportOptions, export_bundle
    except ImportError as exc:
        raise MemVLNError(
            f"no default bundle at {path} and the export toolchain is not installed ({exc.name} "
            "missing); expected `pip install memvln-edge[export]` once, or pass --bundle DIR"
        ) from None
    print(
        f"memvln-edge: exporting the default {precision} bundle to {path} (once)", file=sys.stderr
    )
    quant = QuantConfig(precision=precision).validate()
    export_bundle(ExportOptions(ckpt=default_checkpoint(), out=path, quant=quant, overwrite=True))
    return path

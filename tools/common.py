"""What the benchmarks share: running a tool as a child, checkpoints and bundles built once (a
cache in the benchmark's work folder), the frames they step on and the statistics they report."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np


def tool(name: str, *argv: str) -> list[str]:
    """The command line of `python -m tools.NAME ARGV` with this interpreter. The child finds
    tools/ as its parent did: from the working directory (the repository root) or PYTHONPATH."""
    return [sys.executable, "-m", f"tools.{name}", *argv]


def checkpoint_once(out: Path, size: str, *flags: str) -> Path:
    """A benchmark's checkpoint: `size` (with `flags`, e.g. --text-layers 4) written to `out`
    by memvln_export.make_checkpoint as a child, unless `out` already holds one (a cache)."""
    if not (out / "memvln.json").is_file():
        cmd = [sys.executable, "-m", "memvln_export.make_checkpoint", str(out), "--size", size]
        subprocess.run([*cmd, "--overwrite", *flags], check=True, stdout=subprocess.DEVNULL)
    return out


def precision_args(token: str) -> list[str]:
    """memvln-export flags for a benchmark's precision token: "int8" -> ["--int8"],
    "int8:blockwise" -> ["--int8", "--int8-recipe", "blockwise"] (PRECISION[:INT8_RECIPE])."""
    precision, _, recipe = token.partition(":")
    return [f"--{precision}"] + (["--int8-recipe", recipe] if recipe else [])


def bundle_once(ckpt: Path, out: Path, token: str, *extra: str) -> Path:
    """A benchmark's bundle: `ckpt` exported to `out` with precision_args(token) and `extra`
    flags, unless `out` already holds one (a cache). Runs memvln-export as a child, its stdout
    discarded (a benchmark's stdout is its one JSON line)."""
    if not (out / "manifest.json").is_file():
        print(f"exporting {out.name} ({token}) ...", file=sys.stderr, flush=True)
        cmd = [sys.executable, "-m", "memvln_export.cli", "--ckpt", str(ckpt), "--out", str(out)]
        cmd += [*precision_args(token), "--overwrite", *extra]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return out


def panning_frames(n: int, seed: int = 0) -> list[np.ndarray]:
    """A slowly panning random scene: consecutive frames differ, like a moving robot's camera."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    return [np.roll(base, 7 * i, axis=1) for i in range(n)]


def write_video(path: Path, n: int, seed: int = 0) -> None:
    """panning_frames(n, seed) as an MJPG video (what the runtime's video source decodes)."""
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 240))
    for frame in panning_frames(n, seed):
        writer.write(frame[:, :, ::-1])
    writer.release()


def stats(rows: list) -> dict:
    """Steps/s, per-stage latency and token counts of a model's timed steps (StepOutputs)."""
    stages: dict[str, list[float]] = {}
    for r in rows:
        for k, v in r.latency_ms.items():
            stages.setdefault(k, []).append(v)
    total = float(np.mean(stages["total"]))
    return {
        "steps_per_s": 1000.0 / total,
        # p50 over the steps that ran the stage (a tier's vision does not run every step); the
        # mean over all steps, a step without the stage counting 0 ms, so the means add up.
        "latency_ms_p50": {k: float(np.median(v)) for k, v in stages.items()},
        "latency_ms_mean": {k: float(np.sum(v)) / len(rows) for k, v in stages.items()},
        "tokens_recomputed": float(np.mean([r.tokens_recomputed for r in rows])),
        "tokens_reused": float(np.mean([r.tokens_reused for r in rows])),
        "actions": [r.action_id for r in rows],
    }


def refresh_list(text: str) -> list[int] | None:
    """'4,8,16,0' -> [4, 8, 16, 0]; None unless every item is an integer >= 0."""
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError:
        return None
    return values if values and min(values) >= 0 else None

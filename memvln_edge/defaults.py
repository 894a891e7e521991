"""The embedded default: what `memvln-edge run` uses when given no model.

The shipped MiniWorld policy (memvln_edge/data/miniworld-policy, trained by
tools/train_miniworld.py) when present, else a random tiny checkpoint, exported once to an int8
bundle in the cache directory ($MEMVLN_EDGE_CACHE, default ~/.cache/memvln-edge). The cached
bundle's name carries the checkpoint's digest, so a new shipped policy is exported anew instead
of running a stale bundle. Building it needs the `export` extra (torch); running it afterwards
does not.

The runtime never imports the toolchain: the export is `memvln-export` itself, run as a child
process (`python -m memvln_export.cli`; the random checkpoint `python -m
memvln_export.make_checkpoint`), with its guarantees: the bundle appears complete or not at all
(`atomic_dir`); an error, Ctrl-C or SIGTERM removes the temporary directory (the signal is
passed on to the child, which cleans up before it exits); a full disk or an unwritable cache is
one line (MemVLNError), and an interrupt is `ExportInterrupted` (exit 130 for SIGINT, 143 for
SIGTERM, as memvln-export). A missing toolchain is one line naming `pip install
memvln-edge[export]`.
"""

from __future__ import annotations

import importlib.util
import os
import signal
import stat
import subprocess
import sys
import threading
from pathlib import Path

from memvln_edge.bundle import FORMAT_VERSION as BUNDLE_FORMAT_VERSION
from memvln_edge.checkpoint import load_checkpoint
from memvln_edge.errors import MemVLNError

DEFAULT_INSTRUCTION = "go down the hallway and stop at the red box"  # `run` without one
SHIPPED_CHECKPOINT = Path(__file__).parent / "data" / "miniworld-policy"
DEFAULT_PRECISION = "int8"
CACHE_ENV = "MEMVLN_EDGE_CACHE"
# The `export` extra's modules (pyproject.toml): looked up, not imported, before the child starts.
TOOLCHAIN = ("memvln_export", "torch", "transformers", "safetensors", "onnx", "onnxscript")


class ExportInterrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM while the default bundle was written: nothing was left behind.

    ``exit_code`` is 128 + the signal number (130, 143), what `memvln-export` returns.
    """

    def __init__(self, message: str, signum: int) -> None:
        super().__init__(message)
        self.exit_code = 128 + signum


class _Terminated(KeyboardInterrupt):
    def __init__(self, signum: int) -> None:
        super().__init__(f"signal {signum}")
        self.signum = signum


def _terminate(signum: int, _frame: object) -> None:
    raise _Terminated(signum)


def _command(module: str, args: list[str]) -> list[str]:
    """The child's command line: this interpreter runs the toolchain's module."""
    return [sys.executable, "-m", module, *args]


def _run_toolchain(what: str, path: Path, module: str, args: list[str]) -> None:
    """Run ``module`` of the toolchain, writing ``what`` to ``path``; block until it exits.

    Its stderr passes through except its `error: ...` line, which becomes one MemVLNError. While
    it runs, SIGTERM unwinds like Ctrl-C; either is passed on to the child as SIGTERM (it has its
    own session, so a terminal's Ctrl-C reaches this process only) and, once the child has removed
    its temporary directory, raised as ExportInterrupted. The previous SIGTERM handler is back
    afterwards.
    """
    missing = next((m for m in TOOLCHAIN if importlib.util.find_spec(m) is None), None)
    if missing is not None:
        raise MemVLNError(
            f"no {what} at {path} and the export toolchain is not installed ({missing} "
            "missing); expected `pip install memvln-edge[export]` once, or pass --bundle DIR"
        )
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main else None
    proc, error = None, None
    try:
        proc = subprocess.Popen(
            _command(module, args),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        for line in proc.stderr:
            if line.startswith("error: "):
                error = line.removeprefix("error: ").strip()
            else:
                sys.stderr.write(line)
        code = proc.wait()
    except KeyboardInterrupt as exc:
        signum = exc.signum if isinstance(exc, _Terminated) else signal.SIGINT
        if proc is not None:
            _stop(proc, main)
        raise ExportInterrupted(
            f"interrupted while writing {what}; nothing was written at {path}", int(signum)
        ) from None
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if code != 0:
        # memvln-export's own line for an OS error (disk full, permissions) starts "writing"
        hint = f"expected free space and a writable ${CACHE_ENV}, or pass --bundle DIR"
        raise MemVLNError(
            f"writing {what} to {path} failed: {error or f'{module} exited with status {code}'}; "
            + (hint if error is None or error.startswith("writing ") else "or pass --bundle DIR")
        )


def _stop(proc: subprocess.Popen, main: bool) -> None:
    """SIGTERM to the child, then wait (a second Ctrl-C ignored) until it has cleaned up."""
    held = [signal.SIGINT, signal.SIGTERM] if main else []
    previous = [signal.signal(s, signal.SIG_IGN) for s in held]
    try:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        proc.communicate()
    finally:
        for s, handler in zip(held, previous, strict=True):
            signal.signal(s, handler)


def cache_dir() -> Path:
    """$MEMVLN_EDGE_CACHE (unset or empty: ~/.cache/memvln-edge). Raises MemVLNError if it
    names something that is not a directory."""
    value = os.environ.get(CACHE_ENV) or None
    path = Path(value) if value else Path.home() / ".cache" / "memvln-edge"
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        return path  # created by the first export
    except (OSError, ValueError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) else str(exc)
        raise MemVLNError(
            f"${CACHE_ENV} {path}: cannot be used ({reason}); expected a directory"
        ) from None
    if not stat.S_ISDIR(mode):
        raise MemVLNError(
            f"${CACHE_ENV} {path}: is not a directory; expected a directory for the default "
            f"bundle (or unset {CACHE_ENV})"
        )
    return path


def default_checkpoint() -> Path:
    """The shipped trained checkpoint, or a random tiny one built in the cache."""
    if (SHIPPED_CHECKPOINT / "memvln.json").is_file():
        return SHIPPED_CHECKPOINT
    path = cache_dir() / "tiny-checkpoint"
    if not (path / "memvln.json").is_file():
        print(f"memvln-edge: building a random tiny checkpoint in {path}", file=sys.stderr)
        args = [str(path), "--size", "tiny", "--seed", "0", "--overwrite"]
        _run_toolchain("the tiny checkpoint", path, "memvln_export.make_checkpoint", args)
    return path


def default_bundle() -> Path:
    """The default bundle directory, exported on first use.

    int8 (the CPU speed format) for the shipped trained policy; fp32 for the random fallback,
    whose near-tied random logits need not survive int8's parity gate. Raises MemVLNError (one
    line) if it cannot be written, ExportInterrupted on SIGINT/SIGTERM during the export.
    """
    shipped = (SHIPPED_CHECKPOINT / "memvln.json").is_file()
    ckpt_name = "miniworld-policy" if shipped else "tiny"
    precision = DEFAULT_PRECISION if shipped else "fp32"
    ckpt = default_checkpoint()
    # The bundle format in the name: a toolkit that reads a new format exports anew.
    digest = load_checkpoint(ckpt).digest()[:12]
    path = cache_dir() / f"{ckpt_name}-{digest}-{precision}-b{BUNDLE_FORMAT_VERSION}"
    if (path / "manifest.json").is_file():
        return path
    print(
        f"memvln-edge: exporting the default {precision} bundle to {path} (once)", file=sys.stderr
    )
    # memvln-export's defaults for this precision (int8: the SmoothQuant recipe)
    args = ["--ckpt", str(ckpt), "--out", str(path), f"--{precision}", "--overwrite", "--quiet"]
    _run_toolchain("the default bundle", path, "memvln_export.cli", args)
    return path

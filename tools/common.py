"""What the benchmarks share: how one tool runs another as a child process."""

from __future__ import annotations

import sys


def tool(name: str, *argv: str) -> list[str]:
    """The command line of `python -m tools.NAME ARGV` with this interpreter. The child finds
    tools/ as its parent did: from the working directory (the repository root) or PYTHONPATH."""
    return [sys.executable, "-m", f"tools.{name}", *argv]

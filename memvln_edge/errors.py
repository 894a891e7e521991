"""The one error type a user can hit.

Every failure caused by input (a checkpoint, a bundle, a profile, a CLI value, a frame source)
raises ``MemVLNError`` or a subclass. Its message is one line that names the file or argument,
the field and what was expected. The CLIs print it as ``error: <message>`` and exit 2; anything
else that escapes is a bug and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path


class MemVLNError(ValueError):
    """Bad user input: one line naming what was wrong and what was expected."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


class CheckpointError(MemVLNError):
    """A MemVLN checkpoint directory that breaks the contract (docs/checkpoint.md)."""


class BundleError(MemVLNError):
    """An exported bundle that breaks the contract (docs/bundle.md)."""


class ProfileError(MemVLNError):
    """A device profile TOML that breaks the contract (docs/profiles.md)."""


class SourceError(MemVLNError):
    """A frame source that cannot be opened or read."""


def one_line(exc: BaseException, limit: int = 300) -> str:
    """An exception as one line for a report or a status: a MemVLNError's message (one line
    already), else its type and the first non-empty line of its message (the type alone for an
    empty one), cut to ``limit`` characters. Never raises, whatever ``str(exc)`` holds."""
    try:
        text = str(exc)
    except Exception:  # noqa: BLE001 - a broken __str__ is still an exception to report
        text = ""
    if not isinstance(exc, MemVLNError):
        first = next((line.strip() for line in text.splitlines() if line.strip()), "")
        text = f"{type(exc).__name__}: {first}" if first else type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


def where(path: str | Path, field: str | None = None) -> str:
    """Format a location for an error message: ``path`` or ``path: field``."""
    return f"{path}: {field}" if field else str(path)

"""The one error type a user can hit.

Every failure caused by input (a checkpoint, a bundle, a profile, a CLI value, a frame source)
raises ``MemVLNError`` or a subclass. Its message is one line that names the file or argument,
the field and what was expected. The CLIs print it as ``error: <message>`` and exit 2; anything
else that escapes is a bug and keeps its traceback.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any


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


class Field(str):
    """A setting's name inside a SettingError: its path in Python (``max_steps``, ``reuse.mode``);
    ``flag`` is the command-line flag that sets it."""

    def flag(self, flags: Mapping[str, str] | None = None) -> str:
        """``flags[self]`` where the CLI names it so, else ``--`` and the last part, dashed."""
        if flags and self in flags:
            return flags[self]
        return "--" + self.rpartition(".")[2].replace("_", "-")


class SettingError(MemVLNError):
    """A bad setting, named by its field (``episodes 0 is not valid; ...``): ``template`` is
    formatted with ``parts``, the ``Field`` among them as field names; ``flagged(flags)`` is the
    same message naming them as command-line flags (``--episodes 0 ...``), for a CLI to print.
    Every dataclass that checks itself raises these; only a CLI maps fields to flags."""

    def __init__(self, template: str, *parts: Any) -> None:
        self.template, self.parts = template, parts
        super().__init__(template.format(*parts))

    def flagged(self, flags: Mapping[str, str] | None = None) -> MemVLNError:
        names = (p.flag(flags) if isinstance(p, Field) else p for p in self.parts)
        return MemVLNError(self.template.format(*names))


def flagged(exc: MemVLNError, flags: Mapping[str, str] | None = None) -> MemVLNError:
    """``exc`` as a CLI prints it: a SettingError's fields named as flags, any other as is."""
    return exc.flagged(flags) if isinstance(exc, SettingError) else exc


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

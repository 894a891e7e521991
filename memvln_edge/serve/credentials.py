"""Reading credentials: a bearer token file and PEM files (certificates, keys, a CA), each checked
before anything listens or connects. Every failure is one SettingError line naming the setting
(``token``, ``remote.server_ca``; the CLI prints its flag) and the file, never the token itself."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from memvln_edge.errors import Field, SettingError

MAX_TOKEN_BYTES = 4096


def read_token(path: str, name: str = "token") -> str:
    """The token in ``path`` (surrounding whitespace removed): printable ASCII without spaces
    (what gRPC metadata can carry), in a file only its owner may read. Raises SettingError naming
    setting ``name`` (one line, never the token itself)."""
    try:
        mode = os.stat(path).st_mode
        if not stat.S_ISREG(mode):  # a FIFO would block the start
            raise SettingError(
                "{} {}: is not a regular file; expected a file with the token", Field(name), path
            )
        with open(path, "rb") as f:
            data = f.read(MAX_TOKEN_BYTES + 1)
    except OSError as exc:
        raise _unreadable(name, path, exc) from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SettingError(
            "{} {}: is readable by group or others (mode {:04o}); expected a file only its owner "
            "may read (chmod 600; a Docker or Kubernetes secret: mount it with mode 0400)",
            Field(name),
            path,
            stat.S_IMODE(mode),
        )
    text = data.strip()
    bad = [i for i, c in enumerate(text) if not 0x21 <= c <= 0x7E]
    if not text or len(data) > MAX_TOKEN_BYTES or bad:
        why = (
            "is empty or only whitespace"
            if not text
            else f"is over {MAX_TOKEN_BYTES} bytes"
            if len(data) > MAX_TOKEN_BYTES
            else f"has a byte that is not printable ASCII at offset {bad[0]}"
        )
        raise SettingError(
            "{} {}: {}; expected one line of printable ASCII without spaces (what gRPC metadata "
            "can carry)",
            Field(name),
            path,
            why,
        )
    return text.decode("ascii")


def read_pem(path: str, name: str) -> bytes:
    """The bytes of a PEM file (one -----BEGIN ...----- block at least). Raises SettingError
    naming setting ``name``."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise _unreadable(name, path, exc) from None
    if b"-----BEGIN" not in data:
        raise SettingError(
            "{} {}: is not PEM; expected a -----BEGIN ...----- block", Field(name), path
        )
    return data


def _unreadable(name: str, path: str, exc: OSError) -> SettingError:
    return SettingError("{} {}: cannot be read ({})", Field(name), path, exc.__class__.__name__)

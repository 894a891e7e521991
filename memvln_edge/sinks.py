"""Where step records go: JSON lines on stdout or a file, JSON datagrams over UDP, or several.

A record is a dict of JSON-able values (numpy scalars and arrays are accepted). Every sink writes
strict JSON: NaN and infinities become ``null``, since a consumer's JSON parser would reject them.
``make_sink(spec)`` turns a CLI string into a sink.
"""

from __future__ import annotations

import enum
import json
import math
import os
import re
import socket
import sys
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import IO, Any, Protocol, runtime_checkable

import numpy as np

from memvln_edge.errors import MemVLNError

MAX_DATAGRAM = 65507  # largest UDP payload over IPv4


@runtime_checkable
class Sink(Protocol):
    """Anything that takes step records. ``write`` must not block the control loop for long."""

    def write(self, record: dict[str, Any]) -> None: ...

    def close(self) -> None: ...


def jsonable(value: Any) -> Any:
    """``value`` as plain JSON types, with non-finite floats as None."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | np.ndarray):
        return [jsonable(v) for v in value]
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, enum.Enum):
        return value.name
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if value is None or isinstance(value, str):
        return value
    raise TypeError(f"step record value {value!r} of type {type(value).__name__} is not JSON-able")


def to_json(record: Mapping[str, Any]) -> str:
    """One compact, strict JSON object (no NaN/Infinity tokens, no newlines)."""
    return json.dumps(jsonable(record), separators=(",", ":"), allow_nan=False)


class JsonlSink:
    """One JSON object per line, flushed per record. ``target`` is a text stream, a path, or
    None for stdout. A path is opened for writing (truncated) and closed by ``close()``; a stream
    passed in is flushed but left open."""

    def __init__(self, target: IO[str] | str | Path | None = None) -> None:
        self._owned = isinstance(target, str | Path)
        if isinstance(target, str | Path):
            try:
                self._stream: IO[str] = open(target, "w", encoding="utf-8")  # noqa: SIM115
            except OSError as err:
                raise MemVLNError(
                    f"sink {target}: cannot open for writing ({err.strerror}); "
                    "expected a writable file path"
                ) from None
        else:
            self._stream = target if target is not None else sys.stdout
        self.name = str(target) if self._owned else getattr(self._stream, "name", "stream")

    def write(self, record: dict[str, Any]) -> None:
        self._stream.write(to_json(record) + "\n")
        self._stream.flush()  # a crashed run still leaves every finished step on disk

    def close(self) -> None:
        if self._owned:
            self._stream.close()
        elif not self._stream.closed:
            self._stream.flush()


class UdpSink:
    """Each record as one UTF-8 JSON datagram (newline-terminated, so ``nc -ul`` shows lines).

    Delivery is best effort, as UDP is: a send the OS refuses (no route, buffer full) is counted
    in ``dropped`` rather than stopping the robot. A record larger than one datagram raises
    MemVLNError.
    """

    def __init__(self, host: str, port: int) -> None:
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise MemVLNError(f"udp sink {host}:{port}: port is not valid; expected 1..65535")
        try:
            family, kind, proto, _, address = socket.getaddrinfo(
                host, port, type=socket.SOCK_DGRAM
            )[0]
        except socket.gaierror as err:
            raise MemVLNError(
                f"udp sink {host}:{port}: cannot resolve host ({err.strerror}); "
                "expected a host name or IP address"
            ) from None
        self.address = address
        self.name = f"udp:{host}:{port}"
        self._socket = socket.socket(family, kind, proto)
        self.dropped = 0

    def write(self, record: dict[str, Any]) -> None:
        payload = (to_json(record) + "\n").encode("utf-8")
        if len(payload) > MAX_DATAGRAM:
            raise MemVLNError(
                f"{self.name}: record of {len(payload)} bytes does not fit one datagram; "
                f"expected at most {MAX_DATAGRAM} bytes"
            )
        try:
            self._socket.sendto(payload, self.address)
        except OSError:
            self.dropped += 1

    def close(self) -> None:
        self._socket.close()


class MultiSink:
    """Writes every record to each sink in turn; ``close()`` closes all of them, even if one
    fails (the first failure is re-raised after)."""

    def __init__(self, sinks: Iterable[Sink]) -> None:
        self.sinks = tuple(sinks)

    def write(self, record: dict[str, Any]) -> None:
        for sink in self.sinks:
            sink.write(record)

    def close(self) -> None:
        first: BaseException | None = None
        for sink in self.sinks:
            try:
                sink.close()
            except Exception as err:  # noqa: BLE001 - keep closing the others
                first = first or err
        if first is not None:
            raise first


_SPEC_HELP = "expected -, stdout, file:PATH, udp:HOST:PORT or a file path"


def _udp(rest: str, spec: str) -> Sink:
    match = re.fullmatch(r"(\[[^\]]+\]|[^:\[\]]+):(\d+)", rest)
    if not match:
        raise MemVLNError(f"sink {spec!r} is not valid; expected udp:HOST:PORT")
    host, port = match.group(1).strip("[]"), int(match.group(2))
    return UdpSink(host, port)


def _file(rest: str, spec: str) -> Sink:
    if not rest:
        raise MemVLNError(f"sink {spec!r} has no path; expected file:PATH")
    return JsonlSink(rest)


_SCHEMES: dict[str, Callable[[str, str], Sink]] = {"file": _file, "udp": _udp}


def make_sink(spec: str) -> Sink:
    """A sink from a CLI spec: ``-``/``stdout``, ``file:PATH``, ``udp:HOST:PORT`` (IPv6 hosts
    in brackets) or a plain path. Raises MemVLNError for an empty spec, an unknown scheme
    (``tcp:...``) or a bad port."""
    if not isinstance(spec, str) or not spec.strip():
        raise MemVLNError(f"sink {spec!r} is empty; {_SPEC_HELP}")
    if spec in ("-", "stdout"):
        return JsonlSink(None)
    scheme, sep, rest = spec.partition(":")
    if sep and scheme in _SCHEMES:
        return _SCHEMES[scheme](rest, spec)
    # A word followed by ':' reads as a scheme; a one-letter one is a Windows drive.
    if sep and len(scheme) > 1 and re.fullmatch(r"[A-Za-z][A-Za-z0-9+.-]*", scheme):
        raise MemVLNError(f"sink scheme {scheme!r} in {spec!r} is not known; {_SPEC_HELP}")
    return JsonlSink(spec)

"""Which policy runs and how: frozen specs that check themselves, named by their fields.

    PolicySpec ── bundle | reference | remote (RemoteSpec: a `memvln-edge serve`)
               ├─ reuse (ReuseConfig: over the device profile's reuse and refresh)
               └─ strict_provider, dtype, quantisation, text_action

``memvln_edge.factory.make_policy(spec, profile)`` builds the policy. Every rule between these
settings is here, once: a bad value or combination raises SettingError naming fields
(``reuse.refresh -1 is not valid; ...``), which the CLI prints naming its flags (``--refresh``).
Nothing here imports more than the error types: a device profile reads its refresh default and
its refresh check from this module.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from typing import Any

from memvln_edge.errors import Field, SettingError

REUSE_MODES = ("exact", "approximate")
# Exact steps every this many steps under approximate reuse unless told otherwise (docs/reuse.md,
# "Choosing refresh": the measured speed/fidelity trade-off).
DEFAULT_REFRESH = 8
DTYPES = ("auto", "fp32", "bf16", "fp16")
QUANTISATIONS = ("none", "bnb8", "bnb4")
FRAME_FORMATS = ("raw", "png", "jpeg")
TARGET = re.compile(r"(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>\d{1,5})")


def _choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise SettingError(
            "{} {!r} is not valid; expected one of {}", Field(name), value, ", ".join(allowed)
        )


def check_refresh(value: Any, name: str = "reuse.refresh") -> int:
    """``value`` if it is a refresh interval (an integer >= 0); else SettingError naming ``name``.
    The one refresh check: a profile's, a spec's and the runtime's."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise SettingError(
            "{} {!r} is not valid; expected an integer >= 0 (an exact step every N steps under "
            "approximate reuse; 0 = never)",
            Field(name),
            value,
        )
    return value


def parse_target(value: Any, name: str = "remote.server") -> str:
    """``value`` if it is HOST:PORT (a name, IPv4 or [IPv6]; port 1..65535); else SettingError."""
    m = TARGET.fullmatch(value if isinstance(value, str) else "")
    if m is None or not (0 < int(m["port"]) <= 65535):
        raise SettingError(
            "{} {!r} is not valid; expected HOST:PORT, e.g. 127.0.0.1:50051", Field(name), value
        )
    return value


def _contradiction() -> SettingError:
    return SettingError(
        "{} and approximate reuse contradict each other; expected one of them",
        Field("reuse.recompute"),
    )


@dataclass(frozen=True)
class ReuseConfig:
    """KV reuse across steps (docs/reuse.md) over a device profile's. ``mode``: exact (the
    unchanged prefix) or approximate (every frame still held, keys re-rotated); None keeps the
    profile's. ``refresh``: under approximate reuse an exact step every N steps (1 = all exact,
    0 = never); None keeps the profile's. ``recompute``: no reuse at all, every step computed
    whole."""

    mode: str | None = None
    refresh: int | None = None
    recompute: bool = False

    def __post_init__(self) -> None:
        if self.mode is not None:
            _choice("reuse.mode", self.mode, REUSE_MODES)
        if self.refresh is not None:
            check_refresh(self.refresh)
        if self.mode == "approximate" and self.recompute:
            raise _contradiction()

    @property
    def given(self) -> bool:
        """Whether the mode or the refresh was set (bundle options: the reference has none)."""
        return self.mode is not None or self.refresh is not None

    def over(self, profile: Any) -> Any:
        """``profile`` (a DeviceProfile) with this mode and refresh over its own. Raises
        SettingError for a refresh without approximate reuse (the profile's or this mode)."""
        mode = self.mode or profile.reuse
        if self.refresh is not None and mode != "approximate":
            raise SettingError(
                "{} {} is an approximate-reuse option; expected it with {} approximate (or a "
                'profile with reuse = "approximate")',
                Field("reuse.refresh"),
                self.refresh,
                Field("reuse.mode"),
            )
        if mode == "approximate" and self.recompute:
            raise _contradiction()
        refresh = profile.refresh if self.refresh is None else self.refresh
        return replace(profile, reuse=mode, refresh=refresh)


@dataclass(frozen=True)
class RemoteSpec:
    """A `memvln-edge serve` that runs the policy: ``server`` HOST:PORT (None: the policy runs
    here, and the other fields keep their defaults), ``token_file`` its bearer token, ``server_ca``
    a PEM CA certificate to talk TLS, ``frame_format`` how frames travel (raw and png are exact),
    ``deadline_ms`` how long a reply may take (None: the profile's deadline; the control loop's
    own deadline, which LoopConfig checks)."""

    server: str | None = None
    token_file: str | None = None
    server_ca: str | None = None
    frame_format: str = "raw"
    deadline_ms: float | None = None

    def __post_init__(self) -> None:
        _choice("remote.frame_format", self.frame_format, FRAME_FORMATS)
        if self.server is not None:
            parse_target(self.server)
            return
        for name, given in (
            ("token_file", self.token_file),
            ("server_ca", self.server_ca),
            ("frame_format", self.frame_format != "raw"),
        ):
            if given:
                raise SettingError(
                    "{} is a {} option; expected it with {} HOST:PORT",
                    Field(f"remote.{name}"),
                    Field("remote.server"),
                    Field("remote.server"),
                )


@dataclass(frozen=True)
class PolicySpec:
    """The policy to run: an exported ``bundle`` (onnxruntime), a ``reference`` checkpoint
    (transformers), or a ``remote`` server; none of them: the embedded default bundle.
    ``strict_provider`` refuses a profile provider the onnxruntime build lacks; ``reuse`` is the
    bundle's KV reuse; ``dtype``, ``quantisation`` (bitsandbytes) and ``text_action``
    (autoregressive text actions) are the reference's."""

    bundle: str | None = None
    reference: str | None = None
    remote: RemoteSpec = field(default_factory=RemoteSpec)
    strict_provider: bool = False
    reuse: ReuseConfig = field(default_factory=ReuseConfig)
    dtype: str = "auto"
    quantisation: str = "none"
    text_action: bool = False

    def __post_init__(self) -> None:
        _choice("dtype", self.dtype, DTYPES)
        _choice("quantisation", self.quantisation, QUANTISATIONS)
        if self.remote.server is not None:
            self._check_remote()
        elif self.bundle is not None and self.reference is not None:
            raise SettingError(
                "{} and {} exclude each other; expected one of them",
                Field("bundle"),
                Field("reference"),
            )
        elif self.reference is not None:
            if self.reuse.given:
                raise SettingError(
                    "{}/{} are bundle options; expected them with {} DIR (the reference "
                    "recomputes every step)",
                    Field("reuse.mode"),
                    Field("reuse.refresh"),
                    Field("bundle"),
                )
        elif self.text_action:
            raise SettingError(
                "{} is a reference-policy mode; expected it with {} CKPT",
                Field("text_action"),
                Field("reference"),
            )

    def _check_remote(self) -> None:
        for name, given in (
            ("bundle", self.bundle is not None),
            ("reference", self.reference is not None),
            ("text_action", self.text_action),
            ("reuse.recompute", self.reuse.recompute),
        ):
            if given:
                raise SettingError(
                    "{} and {} exclude each other: the server holds the model; expected one of "
                    "them",
                    Field(name),
                    Field("remote.server"),
                )

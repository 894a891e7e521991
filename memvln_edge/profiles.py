"""Device profiles: one TOML file per device saying how to run a bundle there (docs/profiles.md).

A profile is read with ``tomllib`` into frozen dataclasses. The loader is driven by the dataclass
fields and their type hints, so every table rejects unknown keys, every value is type-checked
(``true`` is not an integer, ``1`` is a valid float), and every error is one line naming the file,
the dotted key and what was expected. Range checks live in each dataclass's ``__post_init__``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import stat
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Union

import tomllib

from memvln_edge.errors import MemVLNError, ProfileError, where
from memvln_edge.executor import ExecutorConfig
from memvln_edge.policy_spec import DEFAULT_REFRESH, check_refresh

Precision = Literal["fp32", "fp16", "int8", "int4"]
GraphOptimization = Literal["disable", "basic", "extended", "all"]
PyramidVariant = Literal["ascending", "descending", "u_shaped"]
ReuseMode = Literal["exact", "approximate"]

# onnxruntime's provider names (onnxruntime.get_all_providers(), 1.20+), so a typo fails when
# the profile is read rather than as a silent CPU fallback when the session is built.
KNOWN_PROVIDERS = frozenset(
    {
        "TensorrtExecutionProvider",
        "NvTensorRTRTXExecutionProvider",
        "CUDAExecutionProvider",
        "MIGraphXExecutionProvider",
        "ROCMExecutionProvider",
        "OpenVINOExecutionProvider",
        "DnnlExecutionProvider",
        "VitisAIExecutionProvider",
        "QNNExecutionProvider",
        "NnapiExecutionProvider",
        "VSINPUExecutionProvider",
        "JsExecutionProvider",
        "CoreMLExecutionProvider",
        "DmlExecutionProvider",
        "RknpuExecutionProvider",
        "WebNNExecutionProvider",
        "WebGpuExecutionProvider",
        "XnnpackExecutionProvider",
        "CANNExecutionProvider",
        "AzureExecutionProvider",
        "ACLExecutionProvider",
        "ArmNNExecutionProvider",
        "CPUExecutionProvider",
    }
)

# Patch 16 with a 2x2 merge: a side that is a multiple of 32 gives a whole number of tokens.
RESOLUTION_MULTIPLE = 32
# The largest side a tier may have: Qwen3-VL's vision position table (num_position_embeddings =
# 2304 in every released size) is a 48 x 48 grid of learned entries, one per 16 px patch, so
# 48 x 16 = 768 px is the largest frame whose every patch has a learned position of its own.
# Larger frames get positions interpolated between entries, and their cost grows with the
# side squared: 4096 px is 65536 patches a frame, whose vision attention does not fit any
# edge device. (The paper's largest tier is 512 px.)
POSITION_TABLE_SIDE = 48
PATCH_SIZE = 16
MAX_RESOLUTION = POSITION_TABLE_SIDE * PATCH_SIZE
# Threads per available core at most. onnxruntime starts one OS thread per count in each
# session's pool, and more threads than cores only take turns on them (its spinning workers make
# that slower, not faster); 4 leaves room for SMT and for a profile written for a somewhat larger
# board of the same family, while `intra_op = 100000` fails here instead of hanging.
THREADS_PER_CORE = 4


def available_cores() -> int:
    """CPUs this process may run on (its affinity mask, e.g. a container's cpuset)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count() or 1


@dataclass(frozen=True)
class PyramidOverride:
    """Replaces parts of the checkpoint's episodic-memory pyramid; unset fields keep its value.

    counts: frames per tier (immediate, short-term, long-term); resolutions: square side in
    pixels per tier, each a positive multiple of 32; variant: how resolution follows age.
    """

    counts: tuple[int, int, int] | None = None
    resolutions: tuple[int, int, int] | None = None
    variant: PyramidVariant | None = None

    def __post_init__(self) -> None:
        if self.counts is None and self.resolutions is None and self.variant is None:
            raise MemVLNError("is empty; expected at least one of counts, resolutions, variant")
        if self.counts is not None and (self.counts[0] < 1 or min(self.counts) < 0):
            raise MemVLNError(
                f"counts {list(self.counts)} is not valid; expected at least 1 immediate frame "
                "and non-negative short/long counts"
            )
        if self.resolutions is not None and any(
            r <= 0 or r % RESOLUTION_MULTIPLE for r in self.resolutions
        ):
            raise MemVLNError(
                f"resolutions {list(self.resolutions)} is not valid; expected positive "
                f"multiples of {RESOLUTION_MULTIPLE} (patch 16, 2x2 merge)"
            )
        if self.resolutions is not None and max(self.resolutions) > MAX_RESOLUTION:
            raise MemVLNError(
                f"resolutions {list(self.resolutions)} is not valid; expected sides of at most "
                f"{MAX_RESOLUTION} px (the vision position table's {POSITION_TABLE_SIDE} x "
                f"{POSITION_TABLE_SIDE} patches of {PATCH_SIZE} px)"
            )

    @property
    def visual_tokens(self) -> int | None:
        """Visual tokens per step, (side/32)^2 per frame, when counts and resolutions are set."""
        if self.counts is None or self.resolutions is None:
            return None
        return sum(
            n * (r // RESOLUTION_MULTIPLE) ** 2
            for n, r in zip(self.counts, self.resolutions, strict=True)
        )


@dataclass(frozen=True)
class Threads:
    """onnxruntime thread pools; 0 lets onnxruntime choose (one per physical core)."""

    intra_op: int = 0
    inter_op: int = 0

    def __post_init__(self) -> None:
        cores = available_cores()
        limit = cores * THREADS_PER_CORE
        for key in ("intra_op", "inter_op"):
            value = getattr(self, key)
            if value < 0:
                raise MemVLNError(f"{key} {value} is not valid; expected >= 0 (0 = default)")
            if value > limit:
                raise MemVLNError(
                    f"{key} {value} is not valid; expected at most {limit} ({THREADS_PER_CORE} "
                    f"per core, {cores} cores here): more threads than cores only take turns"
                )


@dataclass(frozen=True)
class CameraSettings:
    """What to request from the camera; unset leaves the driver's default."""

    width: int | None = None
    height: int | None = None
    fps: float | None = None

    def __post_init__(self) -> None:
        for key in ("width", "height", "fps"):
            value = getattr(self, key)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise MemVLNError(f"{key} {value!r} is not valid; expected a positive number")


@dataclass(frozen=True)
class DeviceProfile:
    """How to run a bundle on one kind of device. See docs/profiles.md for every field."""

    providers: tuple[str, ...]
    precision: Precision
    deadline_ms: float
    name: str = ""
    description: str = ""
    pyramid: PyramidOverride | None = None
    threads: Threads = field(default_factory=Threads)
    graph_optimization: GraphOptimization = "all"
    io_binding: bool = False
    decoder_chunk: int = 0
    # KV reuse across steps (docs/reuse.md): "exact" (the unchanged prefix only) or
    # "approximate" (every frame still held, re-rotated); refresh: under approximate reuse an
    # exact step every this many steps (1 = all exact, 0 = never).
    reuse: ReuseMode = "exact"
    refresh: int = DEFAULT_REFRESH
    # MiB the model may hold on this device (weights, KV, activations, arenas); `run` refuses a
    # bundle whose memory plan exceeds it. None: this host's available memory.
    memory_mb: float | None = None
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    camera: CameraSettings = field(default_factory=CameraSettings)

    def __post_init__(self) -> None:
        if not self.providers:
            raise MemVLNError("providers is empty; expected at least one provider name")
        for provider in self.providers:
            if provider not in KNOWN_PROVIDERS:
                raise MemVLNError(
                    f"providers: {provider!r} is not an onnxruntime provider; expected names "
                    "such as CUDAExecutionProvider or CPUExecutionProvider"
                )
        if len(set(self.providers)) != len(self.providers):
            raise MemVLNError(f"providers {list(self.providers)} repeats a provider")
        if self.decoder_chunk < 0:
            raise MemVLNError(
                f"decoder_chunk {self.decoder_chunk} is not valid; expected >= 0 "
                "(tokens per decoder call when prefilling; 0 = one call)"
            )
        check_refresh(self.refresh, "refresh")
        if self.memory_mb is not None and not (
            math.isfinite(self.memory_mb) and self.memory_mb > 0
        ):
            raise MemVLNError(
                f"memory_mb {self.memory_mb!r} is not valid; expected a positive number of MiB"
            )
        if not (math.isfinite(self.deadline_ms) and self.deadline_ms > 0):
            raise MemVLNError(
                f"deadline_ms {self.deadline_ms!r} is not valid; expected a positive number"
            )


# ---------------------------------------------------------------------------------------------
# Loading: TOML tables -> dataclasses, by type hint.


def _describe(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"an array of {_describe(args[0])}"
        return f"an array of {len(args)} {_describe(args[0])}"
    if dataclasses.is_dataclass(hint):
        return "a table"
    return {bool: "true or false", int: "integers", float: "a number", str: "a string"}.get(
        hint, str(hint)
    )


def _convert(value: Any, hint: Any, file: str, key: str) -> Any:
    """``value`` checked against ``hint``; raises ProfileError naming file and key."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (Union, types.UnionType):  # only `X | None`: absent means None
        (inner,) = [a for a in args if a is not type(None)]
        return _convert(value, inner, file, key)
    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            raise _bad(value, hint, file, key)
        return _build(hint, value, file, key)
    if origin is tuple:
        variadic = len(args) == 2 and args[1] is Ellipsis
        if not isinstance(value, list) or (not variadic and len(value) != len(args)):
            raise _bad(value, hint, file, key)
        items = args[:1] * len(value) if variadic else args
        return tuple(
            _convert(v, h, file, f"{key}[{i}]")
            for i, (v, h) in enumerate(zip(value, items, strict=True))
        )
    if origin is Literal:
        if value not in args or not isinstance(value, str):
            raise _bad(value, hint, file, key)
        return value
    if hint is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if hint in (int, str, bool) and type(value) is hint:
        return value
    raise _bad(value, hint, file, key)


def _bad(value: Any, hint: Any, file: str, key: str) -> ProfileError:
    return ProfileError(f"{where(file, key)}: got {value!r}; expected {_describe(hint)}")


def _build(cls: Any, table: dict[str, Any], file: str, prefix: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    dotted = (prefix + ".") if prefix else ""
    for key in table:
        if key not in fields:
            raise ProfileError(
                f"{where(file, dotted + key)}: unknown key; expected one of {', '.join(fields)}"
            )
    values = {}
    for name, f in fields.items():
        if name in table:
            values[name] = _convert(table[name], hints[name], file, dotted + name)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ProfileError(
                f"{where(file, dotted + name)}: missing; expected {_describe(hints[name])}"
            )
    try:
        return cls(**values)
    except MemVLNError as err:
        raise ProfileError(f"{where(file, prefix or None)}: {err}") from None


def parse_profile(text: str, file: str, default_name: str = "") -> DeviceProfile:
    """A DeviceProfile from TOML text; ``file`` names it in errors. Raises ProfileError."""
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ProfileError(f"{file}: invalid TOML ({err}); expected a device profile") from None
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise ProfileError(f"{file}: nested too deeply; expected a device profile") from None
    table.setdefault("name", default_name)
    return _build(DeviceProfile, table, file)


# ---------------------------------------------------------------------------------------------
# Shipped profiles.


def _shipped_dir() -> Any:
    # profiles/ installs as the data package memvln_profiles (pyproject.toml package-dir).
    return resources.files("memvln_profiles")


def list_profiles() -> list[str]:
    """Names of the shipped profiles, sorted (``cpu``, ``h100``, ...)."""
    return sorted(
        entry.name.removesuffix(".toml")
        for entry in _shipped_dir().iterdir()
        if entry.name.endswith(".toml")
    )


# A profile is a page of TOML; anything this large is not one.
MAX_PROFILE_BYTES = 1 << 20


def _read_text(path: Path) -> str:
    """The UTF-8 text of the regular file at ``path``, or ProfileError (one line)."""
    shown = str(path).replace("\0", "\\0")
    expected = "expected a device profile TOML file"
    try:
        st = path.stat()
        regular = stat.S_ISREG(st.st_mode)  # a FIFO or a device would block or never end
        data = path.read_bytes() if regular and st.st_size <= MAX_PROFILE_BYTES else b""
    except (OSError, ValueError) as err:  # ValueError: a NUL byte in the path
        reason = err.strerror if isinstance(err, OSError) else str(err)
        raise ProfileError(f"{shown}: cannot read ({reason}); {expected}") from None
    if not regular:
        raise ProfileError(f"{shown}: is not a regular file; {expected}")
    if st.st_size > MAX_PROFILE_BYTES:
        raise ProfileError(f"{shown}: {st.st_size} bytes; {expected} of at most 1 MiB")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ProfileError(
            f"{shown}: byte {data[err.start]:#04x} at offset {err.start} is not UTF-8 text; "
            f"{expected} (TOML is UTF-8)"
        ) from None


def load_profile(name_or_path: str | Path) -> DeviceProfile:
    """A shipped profile by name (``"cpu"``) or any ``.toml`` file by path.

    Raises ProfileError (one line) for an unknown name, a missing file, bad TOML, an unknown key,
    a wrong type or a bad value.
    """
    text_arg = str(name_or_path)
    if isinstance(name_or_path, Path) or text_arg.endswith(".toml") or "/" in text_arg:
        path = Path(name_or_path)
        return parse_profile(_read_text(path), str(path), path.stem)
    if text_arg not in list_profiles():
        raise ProfileError(
            f"profile {text_arg!r} is not shipped; expected one of {', '.join(list_profiles())} "
            "or a path to a .toml file"
        )
    entry = _shipped_dir() / f"{text_arg}.toml"
    return parse_profile(entry.read_text(encoding="utf-8"), f"{text_arg}.toml", text_arg)

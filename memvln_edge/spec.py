"""memvln.json: what a MemVLN checkpoint adds to a Hugging Face Qwen3-VL directory.

Fields and defaults are documented in docs/checkpoint.md. Parsing is strict: unknown keys, wrong
types and out-of-range values raise CheckpointError naming the file, the field and what was
expected, so a typo never silently falls back to a default.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from memvln_edge.errors import CheckpointError, MemVLNError

VARIANTS = ("ascending", "descending", "u_shaped")
LONG_TERM_SAMPLING = ("stride", "window")
FORMAT_VERSION = 1

DEFAULT_ACTION_TOKENS = (
    "<|act_stop|>",
    "<|act_fwd_25|>",
    "<|act_fwd_50|>",
    "<|act_fwd_75|>",
    "<|act_left_15|>",
    "<|act_left_30|>",
    "<|act_left_45|>",
    "<|act_right_15|>",
    "<|act_right_30|>",
    "<|act_right_45|>",
)
# The instruction comes first and the question last so that, between two steps, everything up to
# the first frame that changed is an unchanged prefix the runtime can reuse (docs/architecture.md).
DEFAULT_PROMPT = (
    "<|im_start|>system\nYou are a navigation robot. Choose the next action.<|im_end|>\n"
    "<|im_start|>user\nInstruction: {instruction}\nObservations, oldest first: {frames}\n"
    "What is the next action?<|im_end|>\n<|im_start|>assistant\n"
)


@dataclass(frozen=True)
class PyramidConfig:
    """Frames per tier and their square side in pixels (immediate, short-term, long-term)."""

    counts: tuple[int, int, int] = (4, 8, 32)
    resolutions: tuple[int, int, int] = (512, 256, 128)
    variant: str = "ascending"
    long_term_sampling: str = "stride"

    def validate(self, where: str = "pyramid", multiple: int = 32) -> PyramidConfig:
        """Return self, or raise MemVLNError naming the bad field."""
        if len(self.counts) != 3 or any(not _is_int(c) or c < 0 for c in self.counts):
            raise MemVLNError(
                f"{where}.counts = {list(self.counts)!r}; expected three non-negative integers"
            )
        if sum(self.counts) == 0 or self.counts[0] < 1:
            raise MemVLNError(
                f"{where}.counts = {list(self.counts)!r}; expected at least one immediate frame"
            )
        if len(self.resolutions) != 3 or any(
            not _is_int(r) or r < multiple or r % multiple for r in self.resolutions
        ):
            raise MemVLNError(
                f"{where}.resolutions = {list(self.resolutions)!r}; expected three positive "
                f"multiples of {multiple} (patch size x merge size)"
            )
        if self.variant not in VARIANTS:
            raise MemVLNError(
                f"{where}.variant = {self.variant!r}; expected one of {', '.join(VARIANTS)}"
            )
        if self.long_term_sampling not in LONG_TERM_SAMPLING:
            raise MemVLNError(
                f"{where}.long_term_sampling = {self.long_term_sampling!r}; expected one of "
                f"{', '.join(LONG_TERM_SAMPLING)}"
            )
        return self

    def as_dict(self) -> dict[str, Any]:
        return {
            "counts": list(self.counts),
            "resolutions": list(self.resolutions),
            "variant": self.variant,
            "long_term_sampling": self.long_term_sampling,
        }

    @staticmethod
    def from_dict(data: Any, where: str = "pyramid", multiple: int = 32) -> PyramidConfig:
        if not isinstance(data, dict):
            raise MemVLNError(f"{where} = {data!r}; expected an object")
        _reject_unknown(data, {"counts", "resolutions", "variant", "long_term_sampling"}, where)
        base = PyramidConfig()
        cfg = PyramidConfig(
            counts=_int_triple(data.get("counts", base.counts), f"{where}.counts"),
            resolutions=_int_triple(
                data.get("resolutions", base.resolutions), f"{where}.resolutions"
            ),
            variant=data.get("variant", base.variant),
            long_term_sampling=data.get("long_term_sampling", base.long_term_sampling),
        )
        return cfg.validate(where, multiple)


@dataclass(frozen=True)
class MemVLNSpec:
    """The parsed memvln.json."""

    action_tokens: tuple[str, ...] = DEFAULT_ACTION_TOKENS
    pyramid: PyramidConfig = field(default_factory=PyramidConfig)
    prompt: str = DEFAULT_PROMPT
    text_action_max_tokens: int = 12
    format_version: int = FORMAT_VERSION

    def as_dict(self) -> dict[str, Any]:
        return {
            "format_version": self.format_version,
            "action_tokens": list(self.action_tokens),
            "pyramid": self.pyramid.as_dict(),
            "prompt": self.prompt,
            "text_action_max_tokens": self.text_action_max_tokens,
        }

    def with_pyramid(self, pyramid: PyramidConfig) -> MemVLNSpec:
        return replace(self, pyramid=pyramid)


SPEC_KEYS = {"format_version", "action_tokens", "pyramid", "prompt", "text_action_max_tokens"}


def parse_spec(data: Any, path: Path | str, multiple: int = 32) -> MemVLNSpec:
    """Validate a loaded memvln.json object; raises CheckpointError naming path and field."""
    try:
        return _parse_spec(data, multiple)
    except CheckpointError:
        raise
    except MemVLNError as exc:
        raise CheckpointError(f"{path}: {exc}") from None


def _parse_spec(data: Any, multiple: int) -> MemVLNSpec:
    if not isinstance(data, dict):
        raise MemVLNError("top level is not an object; expected a JSON object")
    _reject_unknown(data, SPEC_KEYS, "memvln.json")
    version = data.get("format_version", FORMAT_VERSION)
    if version != FORMAT_VERSION:
        raise MemVLNError(f"format_version = {version!r}; expected {FORMAT_VERSION}")
    tokens = data.get("action_tokens", list(DEFAULT_ACTION_TOKENS))
    if (
        not isinstance(tokens, list)
        or len(tokens) != 10
        or not all(isinstance(t, str) and t for t in tokens)
    ):
        raise MemVLNError(
            f"action_tokens = {tokens!r}; expected a list of 10 non-empty strings in table order 0..9"
        )
    dupes = sorted({t for t in tokens if tokens.count(t) > 1})
    if dupes:
        raise MemVLNError(f"action_tokens has duplicates {dupes}; expected 10 distinct tokens")
    prompt = data.get("prompt", DEFAULT_PROMPT)
    if (
        not isinstance(prompt, str)
        or prompt.count("{instruction}") != 1
        or prompt.count("{frames}") != 1
    ):
        raise MemVLNError(
            f"prompt = {str(prompt)[:60]!r}; expected a string containing {{instruction}} once "
            "and {frames} once, with {instruction} before {frames}"
        )
    if prompt.index("{instruction}") > prompt.index("{frames}"):
        raise MemVLNError(
            "prompt has {frames} before {instruction}; expected the instruction first"
        )
    max_tokens = data.get("text_action_max_tokens", 12)
    if not _is_int(max_tokens) or not 1 <= max_tokens <= 64:
        raise MemVLNError(f"text_action_max_tokens = {max_tokens!r}; expected an integer 1..64")
    pyramid = PyramidConfig.from_dict(data.get("pyramid", {}), "pyramid", multiple)
    return MemVLNSpec(tuple(tokens), pyramid, prompt, max_tokens, version)


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _int_triple(value: Any, where: str) -> tuple[int, int, int]:
    if (
        not isinstance(value, (list, tuple))
        or len(value) != 3
        or not all(_is_int(v) for v in value)
    ):
        raise MemVLNError(f"{where} = {value!r}; expected a list of three integers")
    return (value[0], value[1], value[2])


def _reject_unknown(data: dict, allowed: set[str], where: str) -> None:
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise MemVLNError(f"{where} has unknown key(s) {unknown}; expected only {sorted(allowed)}")

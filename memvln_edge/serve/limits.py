"""What one request may ask of a policy server, checked before any work (docs/deployment.md,
"Limits and security").

    StartEpisode ──> check_pyramid        sides (multiples of 32, <= --max-resolution <= 768),
                                          frames (<= --max-frames)          INVALID_ARGUMENT
                 ──> check_instruction_length  bytes, then tokens
                                          (<= --max-instruction-tokens)     INVALID_ARGUMENT
                 ──> MemoryBudget.reserve the session's memory plan (KV at the pyramid's longest
                                          sequence, vision activations at its largest side)
                                          against what the server has left  RESOURCE_EXHAUSTED

Nothing here imports grpc: `run` uses the instruction bound too. Raises MemVLNError (one line
naming the field and the limit); OverBudget for memory.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

from memvln_edge.errors import Field, MemVLNError, SettingError
from memvln_edge.profiles import MAX_RESOLUTION

# A released instruction (R2R, RxR) is at most a few hundred tokens; 512 leaves room for a long
# one and keeps the prompt a small part of a step's sequence (the memory plan counts 128).
DEFAULT_MAX_INSTRUCTION_TOKENS = 512
# UTF-8 bytes allowed per token before tokenising: English runs ~4 a token, CJK ~3 a character;
# 16 refuses nothing a person writes, and bounds what the tokenizer is ever handed.
BYTES_PER_TOKEN = 16
# Shown in an echo of client or user text (a log line, a status message).
ECHO_CHARS = 60


class OverBudget(MemVLNError):
    """A session whose memory plan does not fit what the server has left."""


def echo(text: str, limit: int = ECHO_CHARS) -> str:
    """``text`` as a short repr for one log line: cut to ``limit`` characters, the rest counted."""
    if len(text) <= limit:
        return repr(text)
    return f"{text[:limit]!r}... ({len(text):,} characters)"


def check_instruction_length(
    assembler: Any, instruction: str, max_tokens: int, flag: str = "--max-instruction-tokens"
) -> int:
    """The instruction's token count; raises MemVLNError if its bytes (before tokenising, so a
    huge one costs nothing) or its tokens exceed ``max_tokens``. ``assembler`` is the policy's
    SequenceAssembler (None: only the byte bound, for a policy that tokenises elsewhere)."""
    size = len(instruction.encode("utf-8", "surrogateescape"))
    if size > max_tokens * BYTES_PER_TOKEN:
        raise MemVLNError(
            f"instruction is {size:,} bytes; expected at most {max_tokens * BYTES_PER_TOKEN:,} "
            f"({flag} {max_tokens} x {BYTES_PER_TOKEN} bytes)"
        )
    if assembler is None:
        return 0
    tokens = len(assembler.encode_plain(instruction.strip()))
    if tokens > max_tokens:
        raise MemVLNError(
            f"instruction is {tokens:,} tokens; expected at most {max_tokens} ({flag})"
        )
    return tokens


def check_limit(value: int, name: str, low: int = 1, high: int | None = None) -> int:
    """``value`` if it is an integer in [low, high]; else SettingError naming field ``name``."""
    if (
        isinstance(value, bool)
        or not isinstance(value, int)
        or value < low
        or (high is not None and value > high)
    ):
        bound = f"{low}..{high}" if high is not None else f">= {low}"
        raise SettingError(
            "{} {!r} is not valid; expected an integer {}", Field(name), value, bound
        )
    return value


def check_pyramid(pyramid: Any, max_resolution: int, max_frames: int, multiple: int) -> Any:
    """``pyramid`` (a PyramidConfig) validated as a profile's is, plus the server's limits.
    Raises MemVLNError naming the field and the limit."""
    pyramid.validate("pyramid", multiple=multiple)
    if max(pyramid.resolutions) > max_resolution:
        raise MemVLNError(
            f"pyramid.resolutions = {list(pyramid.resolutions)}; expected sides of at most "
            f"{max_resolution} px (the server's --max-resolution; {MAX_RESOLUTION} px at most)"
        )
    if sum(pyramid.counts) > max_frames:
        raise MemVLNError(
            f"pyramid.counts = {list(pyramid.counts)} is {sum(pyramid.counts):,} frames; "
            f"expected at most {max_frames} (the server's --max-frames)"
        )
    return pyramid


class MemoryBudget:
    """The server's memory for sessions: ``total_mb`` less the plan of the loaded bundle on its
    own pyramid without KV (weights, base, one activation peak). A session costs its KV plus any
    activation peak above the server's own. Thread-safe.

    ``plan_of(pyramid)`` is memplan.plan's dict for that pyramid on the loaded bundle."""

    def __init__(
        self, total_mb: float, plan_of: Callable[[Any], dict[str, Any]], server_pyramid: Any
    ) -> None:
        self.total_mb, self._plan_of = total_mb, plan_of
        fixed = plan_of(server_pyramid)
        self._peak_mb = fixed["activations_mb"] + fixed["arena_mb"]
        self.free_mb = total_mb - (fixed["weights_mb"] + fixed["base_mb"] + self._peak_mb)
        self.held_mb = 0.0
        self._lock = threading.Lock()

    def cost_mb(self, pyramid: Any) -> float:
        plan = self._plan_of(pyramid)
        peak = plan["activations_mb"] + plan["arena_mb"]
        return plan["kv_cache_mb"] + max(0.0, peak - self._peak_mb)

    def reserve(self, pyramid: Any, sessions: int) -> Callable[[], None]:
        """Holds the session's MiB; returns the function that frees them (once). Raises
        OverBudget naming the plan and what is left."""
        cost = self.cost_mb(pyramid)
        with self._lock:
            if self.held_mb + cost > self.free_mb:
                raise OverBudget(
                    f"pyramid {list(pyramid.counts)} x {list(pyramid.resolutions)} px plans "
                    f"{cost:,.1f} MiB a session and {max(self.free_mb - self.held_mb, 0):,.1f} "
                    f"MiB of the server's {self.total_mb:,.0f} are left ({sessions} sessions "
                    "hold the rest); expected a smaller pyramid, or EndEpisode of a session"
                )
            self.held_mb += cost
        done = threading.Event()

        def release() -> None:
            if not done.is_set():
                done.set()
                with self._lock:
                    self.held_mb -= cost

        return release

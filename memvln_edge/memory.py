"""Episodic memory with pyramidal resolution (paper, section 3.2).

The history of frames 0..t-1 is split into three tiers by age: immediate, short-term and
long-term, each with a frame count and a square resolution. Which frames a variant keeps:

    ascending (default)   [ long: sampled from frame 0 ........ | short: window | imm: newest ]
    descending            [ imm: first frames | short: window | long: sampled, newest always kept ]
    u_shaped              [ imm_a | short_a | long: sampled ...... | short_b | imm_b: newest ]

(u_shaped splits each of the immediate and short counts, floor at the start and ceil at the end.)

Long-term sampling once the history outgrows the long tier:

* ``stride`` (default): uniform with a power-of-two stride over the sampled region, always
  keeping its first frame (frame 0 for ascending): frames start, start+s, start+2s, ... with the
  smallest s = 1, 2, 4, ... that fits the count. s never shrinks as the episode grows, so a frame
  that is dropped is never needed again: memory is bounded by the tier counts, and the long tier
  is append-only between two doublings of s, which keeps the decoder's reusable prefix long.
* ``window``: the most recent frames of the region (a sliding window; also bounded, but the
  whole long tier shifts every step).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from memvln_edge.spec import PyramidConfig

IMMEDIATE, SHORT, LONG = 0, 1, 2
TIER_NAMES = ("immediate", "short", "long")


@dataclass(frozen=True)
class Selected:
    """One frame of the step's memory: its index in the episode, its tier and its side in pixels."""

    frame: int
    tier: int
    resolution: int


def tokens_per_frame(resolution: int, patch_size: int = 16, merge_size: int = 2) -> int:
    """Visual tokens of one square frame after 2x2 merge: (side / (patch * merge))^2."""
    factor = patch_size * merge_size
    if resolution % factor:
        raise ValueError(f"resolution {resolution} is not a multiple of {factor}")
    return (resolution // factor) ** 2


def visual_token_budget(pyramid: PyramidConfig, patch_size: int = 16, merge_size: int = 2) -> int:
    """Visual tokens of a full memory (all tiers filled)."""
    return sum(
        n * tokens_per_frame(r, patch_size, merge_size)
        for n, r in zip(pyramid.counts, pyramid.resolutions, strict=True)
    )


def select_frames(history_len: int, pyramid: PyramidConfig) -> list[Selected]:
    """The frames kept at a step with `history_len` frames so far, oldest first."""
    if history_len <= 0:
        return []
    return _VARIANTS[pyramid.variant](history_len, pyramid)


def _sample(start: int, end: int, n: int, keep_last: bool, mode: str) -> list[int]:
    """Pick at most n frames of [start, end) by the long-term sampling rule (module docstring)."""
    length = end - start
    if n <= 0 or length <= 0:
        return []
    if length <= n:
        return list(range(start, end))
    if mode == "window":
        return list(range(end - n, end))
    if keep_last and n == 1:
        return [end - 1]

    def count(s: int) -> int:
        return -(-length // s) + (1 if keep_last and (length - 1) % s else 0)

    stride = 1
    while count(stride) > n:
        stride *= 2
    picks = list(range(start, end, stride))
    if keep_last and picks[-1] != end - 1:
        picks.append(end - 1)
    return picks


def _tagged(indices: list[int], tier: int, pyramid: PyramidConfig) -> list[Selected]:
    return [Selected(i, tier, pyramid.resolutions[tier]) for i in indices]


def _ascending(t: int, p: PyramidConfig) -> list[Selected]:
    n_imm, n_short, n_long = p.counts
    imm_start = max(0, t - n_imm)
    short_start = max(0, imm_start - n_short)
    return (
        _tagged(_sample(0, short_start, n_long, False, p.long_term_sampling), LONG, p)
        + _tagged(list(range(short_start, imm_start)), SHORT, p)
        + _tagged(list(range(imm_start, t)), IMMEDIATE, p)
    )


def _descending(t: int, p: PyramidConfig) -> list[Selected]:
    n_imm, n_short, n_long = p.counts
    imm_end = min(t, n_imm)
    short_end = min(t, imm_end + n_short)
    return (
        _tagged(list(range(0, imm_end)), IMMEDIATE, p)
        + _tagged(list(range(imm_end, short_end)), SHORT, p)
        + _tagged(_sample(short_end, t, n_long, True, p.long_term_sampling), LONG, p)
    )


def _u_shaped(t: int, p: PyramidConfig) -> list[Selected]:
    n_imm, n_short, n_long = p.counts
    imm_a, short_a = n_imm // 2, n_short // 2
    imm_b, short_b = n_imm - imm_a, n_short - short_a
    # The newest frames are placed first so the current frame is always immediate.
    imm_b_start = max(0, t - imm_b)
    short_b_start = max(0, imm_b_start - short_b)
    imm_a_end = min(short_b_start, imm_a)
    short_a_end = min(short_b_start, imm_a_end + short_a)
    return (
        _tagged(list(range(0, imm_a_end)), IMMEDIATE, p)
        + _tagged(list(range(imm_a_end, short_a_end)), SHORT, p)
        + _tagged(_sample(short_a_end, short_b_start, n_long, False, p.long_term_sampling), LONG, p)
        + _tagged(list(range(short_b_start, imm_b_start)), SHORT, p)
        + _tagged(list(range(imm_b_start, t)), IMMEDIATE, p)
    )


_VARIANTS: dict[str, Callable[[int, PyramidConfig], list[Selected]]] = {
    "ascending": _ascending,
    "descending": _descending,
    "u_shaped": _u_shaped,
}


class EpisodicMemory:
    """Holds one payload per frame the pyramid can still use, and nothing else.

    `push(payload)` appends the newest frame and returns the step's selection; frames that the
    selection no longer contains are dropped at once (the sampling rules guarantee they are never
    selected again, see the module docstring), so memory is bounded by sum(pyramid.counts).
    """

    def __init__(self, pyramid: PyramidConfig) -> None:
        self.pyramid = pyramid
        self._items: dict[int, Any] = {}
        self.history_len = 0
        self.selection: list[Selected] = []

    def reset(self) -> None:
        self._items.clear()
        self.history_len = 0
        self.selection = []

    def push(self, payload: Any) -> list[Selected]:
        self._items[self.history_len] = payload
        self.history_len += 1
        self.selection = select_frames(self.history_len, self.pyramid)
        keep = {s.frame for s in self.selection}
        missing = keep - self._items.keys()
        if missing:  # a sampling rule that needs a dropped frame is a bug, not bad input
            raise RuntimeError(f"pyramid selection needs dropped frames {sorted(missing)}")
        for index in list(self._items):
            if index not in keep:
                del self._items[index]
        return self.selection

    def __getitem__(self, frame: int) -> Any:
        return self._items[frame]

    def __len__(self) -> int:
        return len(self._items)

    @property
    def kept(self) -> list[int]:
        return sorted(self._items)

"""Which tokens of a step come from the previous step's KV, and which the decoder recomputes.

A plan is the step's sequence cut into segments, in sequence order, each either

    cached   tokens [start, end) take the previous KV's [src, src + n), keys re-rotated by the
             position change when the span moved (memvln_edge/runtime/rerotate.py)
    compute  tokens [start, end) run through the decoder, attending to every token before them

Exact reuse (docs/architecture.md, "Runtime reuse"): one cached segment, the longest unchanged
prefix whose KV is known exact, then one compute segment to the end. Approximate reuse
(docs/reuse.md): besides that prefix, every frame span that the previous step also held at the
same resolution is cached wherever it moved to; new frames, frames that changed tier and the
tail are computed. The last span is always computed (its last token's logits are the decision).

Causality: OnnxPolicy runs each compute segment as its own decoder call whose past is exactly the
tokens before it (cached or computed earlier in the step), so the graph's causal mask (new tokens
after all past ones) is the true causal mask of the sequence; no token sees one after it.

``exact_after`` is how many leading tokens of the new KV are what a full recompute would give:
the exact prefix, extended by compute segments until the first cached segment that moved or
whose source was not exact. An exact (refresh) step reuses no more than that.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from memvln_edge.assembler import TokenSequence


@dataclass(frozen=True)
class Segment:
    start: int
    end: int
    compute: bool
    src: int = 0  # cached: first token in the previous KV
    moved: bool = False  # cached: position ids changed (keys are re-rotated)

    def __len__(self) -> int:
        return self.end - self.start


@dataclass(frozen=True)
class ReusePlan:
    segments: tuple[Segment, ...]
    exact_after: int  # leading tokens of the resulting KV that are exact

    @property
    def recomputed(self) -> int:
        return sum(len(s) for s in self.segments if s.compute)

    @property
    def reused(self) -> int:
        return sum(len(s) for s in self.segments if not s.compute)

    @property
    def rerotated(self) -> int:
        return sum(len(s) for s in self.segments if not s.compute and s.moved)


def plan_step(
    seq: TokenSequence,
    prev: TokenSequence | None,
    prev_exact: int,
    approximate: bool,
) -> ReusePlan:
    """The plan of one step. ``prev`` is the sequence the cached KV belongs to (None: no cache),
    ``prev_exact`` how many of its leading tokens are exact."""
    n = len(seq)
    prefix = 0 if prev is None else min(seq.common_prefix(prev), prev_exact, n - 1)
    segments: list[Segment] = []
    if prefix:
        segments.append(Segment(0, prefix, compute=False, src=0))
    if not approximate or prev is None:
        segments.append(Segment(prefix, n, compute=True))
        return ReusePlan(tuple(segments), n)
    held = {s.key: s for s in prev.spans if s.kind == "frame"}
    last = len(seq.spans) - 1
    for i, span in enumerate(seq.spans):
        if span.end <= prefix:
            continue
        old = held.get(span.key) if span.kind == "frame" and i != last else None
        start = max(span.start, prefix)
        if old is None or start != span.start:
            _add(segments, Segment(start, span.end, compute=True))
            continue
        delta = (
            seq.position_ids[:, span.start : span.end] - prev.position_ids[:, old.start : old.end]
        )
        _add(segments, Segment(span.start, span.end, False, old.start, bool(np.any(delta))))
    exact = prefix
    for seg in segments:
        if seg.end <= prefix:
            continue
        if not seg.compute:
            break
        exact = seg.end
    return ReusePlan(tuple(segments), exact)


def _add(segments: list[Segment], seg: Segment) -> None:
    """Append, merging with the previous segment when the two are one contiguous run (two
    compute spans, or cached spans adjacent in both KVs that moved alike)."""
    if segments:
        p = segments[-1]
        joins = p.end == seg.start and p.compute == seg.compute
        if joins and (seg.compute or (p.src + len(p) == seg.src and p.moved == seg.moved)):
            segments[-1] = Segment(p.start, seg.end, p.compute, p.src, p.moved)
            return
    segments.append(seg)

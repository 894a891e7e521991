"""The ONNX policy: the same interface as the reference, with every reuse the pyramid allows.

Per step (docs/architecture.md, "Runtime reuse"):

    frame ──> memory.push ──> selection ──> assembler ──> vision: only (frame, resolution) pairs
                                                          never encoded before, batched per tier
                                     ──> decoder: only the tokens after the longest prefix
                                          unchanged since the previous step; past KV truncated
                                          to that prefix (memvln_edge/runtime/decoder.py) ──> argmax of the ten action logits

Text spans (the prompt head with the instruction, and the tail) are tokenised and embedded once
per episode. Each kept frame carries its own cache of vision outputs per resolution, dropped with
the frame when the pyramid no longer needs it, so memory is bounded for any episode length.

``reuse_mode="approximate"`` (docs/reuse.md) also takes from the previous step's KV every frame
that is still held at the same resolution wherever it moved, its keys re-rotated to the new
M-RoPE positions (memvln_edge/runtime/rerotate.py), and recomputes only the new frame, the frames
that changed tier and the tail, each recomputed run as a decoder call that attends to exactly the
tokens before it (memvln_edge/runtime/reuse_plan.py); ``refresh=N`` makes every N-th step exact.
Imports numpy and onnxruntime only: never torch or transformers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from memvln_edge.assembler import EpisodePrompt, TokenSequence
from memvln_edge.errors import BundleError, one_line
from memvln_edge.memory import TIER_NAMES, EpisodicMemory, tokens_per_frame
from memvln_edge.policy import PolicyFault, StepOutput, argmax_action
from memvln_edge.policy_spec import DEFAULT_REFRESH, REUSE_MODES, check_refresh
from memvln_edge.preprocess import preprocess_frame
from memvln_edge.runtime.decoder import (
    KV,
    DecoderOutput,
    DecoderRunner,
    KVArena,
    kv_in_place_by_default,
    last_layer_fused,
)
from memvln_edge.runtime.reuse_plan import ReusePlan, plan_step
from memvln_edge.runtime.sessions import SessionConfig, make_session
from memvln_edge.spec import PyramidConfig
from memvln_edge.vision_tables import vision_tables


@dataclass(eq=False)
class FrameEntry:
    """One kept frame: the raw image and its vision outputs per resolution (computed once)."""

    image: np.ndarray
    embeds: dict[int, np.ndarray] = field(default_factory=dict)  # res -> [n, H]
    deepstack: dict[int, np.ndarray] = field(default_factory=dict)  # res -> [n_ds, n, H]


@dataclass
class Counters:
    """What the runtime really did; tests assert on these, the profiler reports them."""

    vision_frames: int = 0  # frames encoded (summed over resolutions)
    vision_calls: int = 0  # vision session runs
    decoder_tokens: int = 0
    decoder_calls: int = 0  # decisions that ran the decoder
    decoder_runs: int = 0  # decoder session runs (more than calls when prefill is chunked)
    reused_tokens: int = 0  # taken from the previous step's KV (re-rotated ones included)
    rerotated_tokens: int = 0  # reused at a new position: keys re-rotated on the host
    exact_steps: int = 0  # decisions whose plan was exact (every one under reuse_mode exact)
    approximate_steps: int = 0


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0


class OnnxPolicy:
    """Policy over an exported bundle (memvln_edge.bundle). Not thread-safe: one loop drives it."""

    def __init__(
        self,
        bundle: Any,
        session: SessionConfig | None = None,
        reuse: bool = True,
        pyramid: PyramidConfig | None = None,
        io_binding: bool | None = None,
        decoder_chunk: int = 0,
        reuse_mode: str = "exact",
        refresh: int | None = None,
        vision: bool = True,
        kv_in_place: bool | None = None,
    ) -> None:
        """``vision=False`` opens no vision session: every frame must then be stepped as a
        FrameEntry that already holds its vision outputs at each resolution the episode shows it
        at (export validation, which runs the vision graph alone in an earlier phase so that
        one large session is resident at a time). ``kv_in_place``: keep the episode's KV in one
        buffer per layer that the decoder reads and writes in place (runtime/decoder.py,
        KVArena); default: when the decoder's attention is GroupQueryAttention ("fused") and
        its outputs stay on the host (no IO binding)."""
        from memvln_edge.bundle import Bundle

        if reuse_mode not in REUSE_MODES:
            raise ValueError(f"reuse_mode {reuse_mode!r}; expected one of {', '.join(REUSE_MODES)}")
        if refresh is None:
            refresh = DEFAULT_REFRESH if reuse_mode == "approximate" else 1
        check_refresh(refresh, "refresh")
        if reuse_mode == "approximate" and not reuse:
            raise ValueError("reuse_mode 'approximate' needs reuse=True (it reuses more, not less)")
        self.reuse_mode = reuse_mode
        # Under approximate reuse, steps 0, N, 2N, ... of an episode are exact (N = 1: all).
        self.refresh = refresh

        if (
            not isinstance(decoder_chunk, int)
            or isinstance(decoder_chunk, bool)
            or decoder_chunk < 0
        ):
            raise ValueError(f"decoder_chunk {decoder_chunk}; expected >= 0 (0 = one call)")
        # Prefill in calls of at most this many tokens (0: one call). Exact: each call attends
        # to the KV of the ones before. It pays on the CPU provider, whose GroupQueryAttention
        # computes every query's full score row over past + new keys and masks the causal upper
        # triangle afterwards, so one call of L new tokens after P does L * (P + L) dot products
        # where causal attention needs L * P + L^2 / 2; k calls do L * P + L^2 (k + 1) / (2k).
        self.decoder_chunk = decoder_chunk

        self.bundle = Bundle.open(bundle) if isinstance(bundle, (str, Path)) else bundle
        b = self.bundle
        self.session_config = session or SessionConfig()
        self.reuse = reuse
        self.pyramid = (pyramid or b.spec.pyramid).validate(multiple=b.geometry.factor)
        self.assembler = b.assembler(b.spec.with_pyramid(self.pyramid))
        self.memory = EpisodicMemory(self.pyramid)
        # One vision session for every tier: its per-resolution tables are inputs, computed
        # once per resolution here (memvln_edge.vision_tables).
        self.vision = None
        self.vision_tables: dict[int, dict[str, np.ndarray]] = {}
        if vision:
            self.vision = make_session(b.graph_path("vision"), self.session_config)
            b.check_session_io("vision", self.vision)
            self.vision_tables = self._tables(self.pyramid)
        decoder = make_session(b.graph_path("decoder"), self.session_config)
        b.check_session_io("decoder", decoder)
        self.runner = DecoderRunner(decoder, io_binding, decoder_chunk)
        if kv_in_place is None:
            kv_in_place = kv_in_place_by_default(b.manifest.optimizer, self.runner.io_binding)
        self.kv_in_place = bool(kv_in_place)
        if self.kv_in_place:
            self.runner.share_kv(last_layer_fused(b.manifest.optimizer))
        self._arena: KVArena | None = None  # allocated at the first decision, one per fork
        self._lm_head = None
        self.embed_table = b.embeddings()
        self.rerotator = None
        if reuse_mode == "approximate":
            from memvln_edge.runtime.rerotate import Rerotator

            self.rerotator = Rerotator.for_bundle(b)
        self.float_type = self.runner.float_type
        self.name = (
            f"onnx-{b.precision}"
            + ("" if reuse else "-noreuse")
            + (
                f"-approx-{'r' + str(refresh) if refresh else 'never'}"
                if reuse_mode == "approximate"
                else ""
            )
            + (f"-chunk{decoder_chunk}" if decoder_chunk else "")
        )
        self.counters = Counters()
        self._prompt: EpisodePrompt | None = None
        self._text_embeds: dict[str, np.ndarray] = {}
        self._clear_decisions()

    @property
    def dims(self):
        return self.bundle.dims

    @property
    def decoder(self):
        """The decoder's onnxruntime session (its runner: ``self.runner``)."""
        return self.runner.session

    @property
    def io_binding(self) -> bool:
        return self.runner.io_binding

    @property
    def sequence(self) -> TokenSequence | None:
        """The last decision's token sequence (None before one, after a fault or a generate)."""
        return self._prev

    def fork(self, pyramid: PyramidConfig | None = None) -> OnnxPolicy:
        """A policy with its own episode state (memory, vision cache, KV, counters, the refresh
        schedule) over the same loaded bundle and onnxruntime sessions: one per robot in a
        server, no second load. It keeps this policy's reuse mode and refresh interval, and its
        pyramid unless given another (the vision graph serves any resolution: only the
        assembler and the per-resolution tables are new). onnxruntime allows concurrent Run
        calls on one session; each fork is still driven by one thread at a time."""
        other = object.__new__(OnnxPolicy)
        other.__dict__.update(self.__dict__)
        if pyramid is not None:
            b = self.bundle
            other.pyramid = pyramid.validate(multiple=b.geometry.factor)
            other.assembler = b.assembler(b.spec.with_pyramid(other.pyramid))
            if self.vision is not None:
                other.vision_tables = self._tables(other.pyramid)
        other.memory = EpisodicMemory(other.pyramid)
        other._arena = None  # its own KV buffers
        other.counters = Counters()
        other._prompt, other._text_embeds = None, {}
        other._clear_decisions()
        return other

    def _clear_decisions(self) -> None:
        """No previous decision: nothing to reuse, the refresh schedule from its start."""
        self._prev: TokenSequence | None = None
        self._kv: KV | None = None  # present KV of the previous step
        self._exact = 0  # leading tokens of _kv that a full recompute would give
        self._steps = 0  # decisions since reset (the refresh schedule)
        self.last_hidden: np.ndarray | None = None  # [1, H] of the last decoder call's last token

    def _tables(self, pyramid: PyramidConfig) -> dict[int, dict[str, np.ndarray]]:
        """The vision graph's position tables for every resolution of ``pyramid``."""
        d = self.bundle.dims
        return {
            res: vision_tables(res, d.patch_size, d.merge_size, d.vision_positions)
            for res in sorted(set(pyramid.resolutions))
        }

    # -- episode -----------------------------------------------------------------------------
    def reset(self, instruction: str) -> None:
        self.memory.reset()
        self._prompt = self.assembler.begin(instruction)
        sp = self.bundle.special
        # Embedded once per episode: the prompt head (with the instruction) and tail, and the
        # two vision delimiters.
        self._text_embeds = {
            "head": self._embed(self._prompt.head_ids),
            "tail": self._embed(self._prompt.tail_ids),
            "vision_start": self._embed((sp.vision_start,)),
            "vision_end": self._embed((sp.vision_end,)),
        }
        self._clear_decisions()

    def _embed(self, ids: tuple[int, ...]) -> np.ndarray:
        return np.asarray(self.embed_table[np.asarray(ids, dtype=np.int64)], dtype=self.float_type)

    # -- one decision ------------------------------------------------------------------------
    def step(self, frame: np.ndarray | FrameEntry) -> StepOutput:
        """One decision on an RGB frame (or a FrameEntry carrying its vision outputs)."""
        if self._prompt is None:
            raise RuntimeError("reset(instruction) must be called before step(frame)")
        t_total = time.perf_counter()
        timings: dict[str, float] = {}
        selection = self.memory.push(frame if isinstance(frame, FrameEntry) else FrameEntry(frame))
        t0 = time.perf_counter()
        seq = self.assembler.assemble(self._prompt, selection)
        timings["assemble"] = _ms(t0)
        self._encode_missing(seq, timings)
        plan = self._plan(seq)
        t0 = time.perf_counter()
        logits = self._decode(seq, plan, timings)
        timings["decoder"] = _ms(t0) - timings.get("rerotate", 0.0)
        if not np.all(np.isfinite(logits)):
            self._prev, self._kv = None, None
            raise PolicyFault("non-finite action logits (NaN or inf) from the decoder")
        self._prev = seq
        self._exact = plan.exact_after
        self._steps += 1
        timings["total"] = _ms(t_total)
        return StepOutput(
            action_id=argmax_action(logits),
            logits=logits.astype(np.float32),
            latency_ms=timings,
            tokens_recomputed=plan.recomputed,
            tokens_reused=plan.reused,
            tokens_rerotated=plan.rerotated,
        )

    def _encode_missing(self, seq: TokenSequence, timings: dict[str, float]) -> None:
        """Run each tier's vision graph once on the frames that lack that resolution."""
        timings["preprocess"] = 0.0
        todo: dict[int, list[FrameEntry]] = {}
        for slot in seq.frames:
            entry: FrameEntry = self.memory[slot.frame]
            if not self.reuse:
                entry.embeds.clear()
                entry.deepstack.clear()
            # A frame appears once per selection, so it is queued at most once.
            if slot.resolution not in entry.embeds:
                todo.setdefault(slot.resolution, []).append(entry)
        tier_of = {r: TIER_NAMES[i] for i, r in reversed(list(enumerate(self.pyramid.resolutions)))}
        for res, entries in todo.items():
            t0 = time.perf_counter()
            patches = np.stack(
                [preprocess_frame(e.image, res, self.bundle.geometry)[0] for e in entries]
            )
            timings["preprocess"] += _ms(t0)
            t0 = time.perf_counter()
            try:
                embeds, deepstack = self.vision.run(
                    ["image_embeds", "deepstack_embeds"],
                    {"pixel_values": patches.astype(self.float_type), **self.vision_tables[res]},
                )
            except Exception as exc:
                raise PolicyFault(f"vision graph for {res}px failed: {one_line(exc)}") from exc
            self._check_vision(res, len(entries), embeds, deepstack)
            key = f"vision_{tier_of[res]}"
            timings[key] = timings.get(key, 0.0) + _ms(t0)
            for i, e in enumerate(entries):
                e.embeds[res] = embeds[i]
                e.deepstack[res] = deepstack[i]
            self.counters.vision_calls += 1
            self.counters.vision_frames += len(entries)

    def _check_vision(self, res: int, frames: int, embeds: Any, deepstack: Any) -> None:
        """The vision graph's outputs hold ``frames`` frames of the manifest's tokens per frame
        at ``res`` (and its hidden size); anything else is a fault, never sliced to fit: a graph
        swapped for one with the same names and another output length would misplace every
        frame."""
        d = self.bundle.dims
        tokens = tokens_per_frame(res, d.patch_size, d.merge_size)
        want = (frames, tokens, d.hidden_size)
        got_e = tuple(getattr(embeds, "shape", ()))
        got_d = tuple(getattr(deepstack, "shape", ()))
        if got_e != want or len(got_d) != 4 or (got_d[0], *got_d[2:]) != want:
            raise PolicyFault(
                f"vision graph for {res}px returned image_embeds {list(got_e)} and "
                f"deepstack_embeds {list(got_d)}; expected [{frames}, {tokens}, {d.hidden_size}] "
                f"and [{frames}, n, {tokens}, {d.hidden_size}] (the manifest's {tokens} tokens "
                f"a {res}px frame)"
            )

    def _plan(self, seq: TokenSequence) -> ReusePlan:
        """What this step takes from the previous KV (reuse_plan.plan_step). Under approximate
        reuse, steps 0, refresh, 2 * refresh, ... are exact (refresh 0: none is forced)."""
        cached = self._prev if self.reuse and self._kv is not None else None
        approximate = (
            self.reuse_mode == "approximate"
            and cached is not None
            and not (self.refresh and self._steps % self.refresh == 0)
        )
        # Exact reuse keeps an all-exact KV; approximate steps track how much of it is exact,
        # so that a refresh step recomputes everything after the first approximate token.
        exact = self._exact if self.reuse_mode == "approximate" else len(cached or ())
        plan = plan_step(seq, cached, exact, approximate)
        if approximate:
            self.counters.approximate_steps += 1
        else:
            self.counters.exact_steps += 1
        return plan

    def decoder_inputs(
        self, seq: TokenSequence, start: int, end: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """inputs_embeds [n, H], visual_mask [n], deepstack [n_ds, V, H] of the tokens
        [start, end) from the episode's text embeddings and the frames' vision outputs (spans
        are atomic for reuse, but a prefix capped at L-1 may cut into the last span)."""
        pieces, ds = [], []
        frames = iter(seq.frames)
        for span in seq.spans:
            slot = next(frames) if span.kind == "frame" else None
            if span.end <= start or span.start >= end:
                continue
            lo, hi = max(start, span.start) - span.start, min(end, span.end) - span.start
            if slot is None:
                block = self._text_embeds[span.key.name]
            else:
                entry: FrameEntry = self.memory[slot.frame]
                block = np.concatenate(
                    [
                        self._text_embeds["vision_start"],
                        entry.embeds[slot.resolution].astype(self.float_type),
                        self._text_embeds["vision_end"],
                    ]
                )
                # The frame's visual tokens sit at block rows 1 .. n (after <vision_start>).
                v_lo = min(max(lo - 1, 0), slot.end - slot.start)
                v_hi = min(max(hi - 1, 0), slot.end - slot.start)
                ds.append(entry.deepstack[slot.resolution][:, v_lo:v_hi])
            pieces.append(block[lo:hi])
        deepstack = (
            np.concatenate(ds, axis=1).astype(self.float_type) if ds else self.runner.no_deepstack()
        )
        return np.concatenate(pieces), seq.visual_mask[start:end], deepstack

    def prefill(self) -> DecoderOutput:
        """The last decision's whole sequence from an empty KV, as a step without reuse runs it
        (in decoder_chunk calls); touches no episode state (export validation's prefill case)."""
        seq = self._prev
        if seq is None:
            raise RuntimeError("prefill() needs a decision: call step(frame) first")
        return self.runner.prefill(*self._inputs(seq, 0, len(seq)))

    def _inputs(self, seq: TokenSequence, start: int, end: int) -> tuple:
        embeds, visual, deepstack = self.decoder_inputs(seq, start, end)
        return embeds, seq.position_ids[:, start:end], visual, deepstack

    def _decode(self, seq: TokenSequence, plan: ReusePlan, timings: dict[str, float]) -> np.ndarray:
        """Run the plan's compute segments in sequence order, each attending to the KV of every
        token before it: cached segments are appended (re-rotated if moved) to the KV the
        previous call returned."""
        if self.kv_in_place:
            return self._decode_in_place(seq, plan, timings)
        past: KV | None = None
        pending = []
        try:
            for seg in plan.segments:
                if not seg.compute:
                    pending.append(seg)
                    continue
                past = self._extend(past, pending, seq, timings)
                pending = []
                out = self.runner.prefill(*self._inputs(seq, seg.start, seg.end), past)
                past = out.presents
                self.counters.decoder_runs += out.runs
        except Exception as exc:
            self._prev, self._kv = None, None
            raise PolicyFault(f"decoder failed: {one_line(exc)}") from exc
        return self._decoded(past, plan, out)

    def _arena_for(self, tokens: int) -> KVArena:
        """This policy's KV arena with room for ``tokens`` (first use: the full pyramid's
        sequence at this prompt, so that an episode's growing sequence is not copied)."""
        if self._arena is None:
            d, prompt, p = self.bundle.dims, self._prompt, self.pyramid
            text = len(prompt.head_ids) + len(prompt.tail_ids) + 16 if prompt else 128
            full = text + sum(
                c * (tokens_per_frame(r, d.patch_size, d.merge_size) + 2)
                for c, r in zip(p.counts, p.resolutions, strict=True)
            )
            self._arena = KVArena(self.runner, max(tokens, full))
        self._arena.ensure(tokens)
        return self._arena

    def _decode_in_place(
        self, seq: TokenSequence, plan: ReusePlan, timings: dict[str, float]
    ) -> np.ndarray:
        """``_decode`` on the arena: a cached segment already where the plan wants it (the
        exact prefix) costs nothing; one that moved is copied (re-rotated) to its new place;
        compute segments write their KV in place. Sources are read before anything is written
        over them when every cached segment moves left or stays (src >= start, which the
        segments' order then guarantees); otherwise the previous KV is copied first."""
        arena = None
        try:  # allocating the arena or a copy of the KV can fail too: a policy fault
            arena = self._arena_for(len(seq))
            source, in_place = self._kv, arena.holds(self._kv)
            cached = [s for s in plan.segments if not s.compute]
            if in_place and not all(s.src >= s.start for s in cached):
                source, in_place = [(k.copy(), v.copy()) for k, v in source], False
            arena.length = 0
            for seg in plan.segments:
                if seg.compute:
                    out = self.runner.prefill_in(arena, *self._inputs(seq, seg.start, seg.end))
                    self.counters.decoder_runs += out.runs
                    continue
                if not (in_place and seg.src == seg.start and not seg.moved):
                    self._place(arena, source, seg, seq, timings)
                arena.length = seg.end
        except Exception as exc:
            self._prev, self._kv = None, None
            if arena is not None:
                arena.length = 0
            raise PolicyFault(f"decoder failed: {one_line(exc)}") from exc
        return self._decoded(arena.views(), plan, out)

    def _decoded(self, kv: KV, plan: ReusePlan, out: DecoderOutput) -> np.ndarray:
        """A decision's KV, last hidden state and counters kept; its ten action logits."""
        self._kv = kv
        self.last_hidden = out.last_hidden
        self.counters.decoder_calls += 1
        self.counters.decoder_tokens += plan.recomputed
        self.counters.reused_tokens += plan.reused
        self.counters.rerotated_tokens += plan.rerotated
        return out.action_logits[0]

    def _place(
        self, arena: KVArena, source: KV, seg: Any, seq: TokenSequence, timings: dict[str, float]
    ) -> None:
        """Copy one cached segment's KV from ``source`` to its place, keys re-rotated if it
        moved."""
        t0 = time.perf_counter()
        turn = None
        if seg.moved:
            delta = (
                seq.position_ids[:, seg.start : seg.end]
                - self._prev.position_ids[:, seg.src : seg.src + len(seg)]
            )
            turn = self.rerotator.tables(delta)
        for i, (k, v) in enumerate(source):
            key = k[:, :, seg.src : seg.src + len(seg)]
            if turn is not None:
                key = self.rerotator.apply(key, *turn)
            arena.put(i, seg.start, key, v[:, :, seg.src : seg.src + len(seg)])
        if seg.moved or seg.src != seg.start:
            timings["rerotate"] = timings.get("rerotate", 0.0) + _ms(t0)

    def _extend(
        self,
        past: KV | None,
        cached: list,
        seq: TokenSequence,
        timings: dict[str, float],
    ) -> KV:
        """``past`` (None: no tokens yet) followed by the cached segments' KV from the previous
        step, keys of moved segments re-rotated to their new positions."""
        if not cached:
            return self.runner.empty_kv() if past is None else past
        if past is None and len(cached) == 1 and not cached[0].moved:
            s = cached[0]  # the exact path: views of the previous KV, no copy
            return [(k[:, :, s.src : s.src + len(s)], v[:, :, s.src : s.src + len(s)])
                    for k, v in self._kv]  # fmt: skip
        t0 = time.perf_counter()
        turns = {}
        for s in cached:
            if s.moved:
                delta = (
                    seq.position_ids[:, s.start : s.end]
                    - self._prev.position_ids[:, s.src : s.src + len(s)]
                )
                turns[s.start] = self.rerotator.tables(delta)
        out = []
        for i, (k_old, v_old) in enumerate(self._kv):
            keys = [] if past is None else [past[i][0]]
            values = [] if past is None else [past[i][1]]
            for s in cached:
                k = k_old[:, :, s.src : s.src + len(s)]
                if s.moved:
                    k = self.rerotator.apply(k, *turns[s.start])
                keys.append(k)
                values.append(v_old[:, :, s.src : s.src + len(s)])
            out.append((np.concatenate(keys, axis=2), np.concatenate(values, axis=2)))
        timings["rerotate"] = timings.get("rerotate", 0.0) + _ms(t0)
        return out

    # -- autoregressive text-action baseline (profiler) ---------------------------------------
    @property
    def can_generate(self) -> bool:
        """Whether the bundle has the optional full-vocabulary head (memvln-export --text-head)."""
        return "lm_head" in self.bundle.manifest.graphs

    def generate_tokens(self, frame: np.ndarray, n_tokens: int) -> float:
        """Latency (ms) of one step that decodes n_tokens greedily with the lm_head graph.
        Raises BundleError when the bundle was exported without it."""
        if not self.can_generate:
            raise BundleError(
                f"{self.bundle.root}: has no lm_head graph; expected a bundle exported with "
                "memvln-export --text-head for autoregressive decoding"
            )
        if self._lm_head is None:
            self._lm_head = make_session(self.bundle.graph_path("lm_head"), self.session_config)
            self.bundle.check_session_io("lm_head", self._lm_head)
        t0 = time.perf_counter()
        self.step(frame)
        seq, hidden = self._prev, self.last_hidden
        position = seq.next_position
        for _ in range(n_tokens - 1):
            (logits,) = self._lm_head.run(["logits"], {"last_hidden_state": hidden})
            token = int(np.argmax(logits[0]))
            if self.kv_in_place:
                arena = self._arena_for(len(seq) + n_tokens)
                out = self.runner.one_token_in(arena, self._embed((token,)), position)
            else:
                out = self.runner.one_token(self._embed((token,)), position, self._kv)
            hidden, self._kv = out.last_hidden, out.presents
            position += 1
        self._prev = None  # the KV now holds generated tokens: never reuse it as a prefix
        return _ms(t0)

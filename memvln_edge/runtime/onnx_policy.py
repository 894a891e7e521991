"""The ONNX policy: the same interface as the reference, with every reuse the pyramid allows.

Per step (docs/architecture.md, "Performance model"):

    frame ──> memory.push ──> selection ──> assembler ──> vision: only (frame, resolution) pairs
                                                          never encoded before, batched per tier
                                     ──> decoder: only the tokens after the longest prefix
                                          unchanged since the previous step; past KV truncated
                                          to that prefix ──> argmax of the ten action logits

Text spans (the prompt head with the instruction, and the tail) are tokenised and embedded once
per episode. Each kept frame carries its own cache of vision outputs per resolution, dropped with
the frame when the pyramid no longer needs it, so memory is bounded for any episode length.
Imports numpy and onnxruntime only: never torch or transformers.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from memvln_edge.assembler import EpisodePrompt, Sequence
from memvln_edge.errors import BundleError
from memvln_edge.memory import TIER_NAMES, EpisodicMemory
from memvln_edge.policy import PolicyFault, StepOutput, argmax_action
from memvln_edge.preprocess import preprocess_frame
from memvln_edge.runtime.sessions import SessionConfig, make_session
from memvln_edge.spec import PyramidConfig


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
    ) -> None:
        from memvln_edge.bundle import Bundle, vision_graph_name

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
        vision_graphs = b.vision_graphs()
        missing = sorted(set(self.pyramid.resolutions) - set(vision_graphs))
        if missing:
            from memvln_edge.errors import BundleError

            raise BundleError(
                f"{b.root}: no vision graph for resolution(s) {missing}; expected one of "
                f"{sorted(vision_graphs)} (re-export with memvln-export --profile NAME or "
                "--resolutions to add them)"
            )
        self.assembler = b.assembler(b.spec.with_pyramid(self.pyramid))
        self.memory = EpisodicMemory(self.pyramid)
        self.vision = {}
        for res in sorted(set(self.pyramid.resolutions)):
            self.vision[res] = make_session(vision_graphs[res], self.session_config)
            b.check_session_io(vision_graph_name(res), self.vision[res])
        self.decoder = make_session(b.graph_path("decoder"), self.session_config)
        b.check_session_io("decoder", self.decoder)
        self._lm_head = None
        self.embed_table = b.embeddings()
        self.dims = b.dims
        self.io_dtype = {i.name: i.type for i in self.decoder.get_inputs()}
        self.float_type = np.float16 if "float16" in self.io_dtype["inputs_embeds"] else np.float32
        providers = self.decoder.get_providers()
        self.providers = providers
        self.io_binding = (
            (providers[0] != "CPUExecutionProvider") if io_binding is None else io_binding
        )
        self.name = (
            f"onnx-{b.precision}"
            + ("" if reuse else "-noreuse")
            + (f"-chunk{decoder_chunk}" if decoder_chunk else "")
        )
        self.counters = Counters()
        self._prompt: EpisodePrompt | None = None
        self._text_embeds: dict[str, np.ndarray] = {}
        self._prev: Sequence | None = None
        self._kv: list[Any] | None = None  # present KV of the previous step, per layer (key, value)
        self._last_hidden: np.ndarray | None = None

    def fork(self) -> OnnxPolicy:
        """A policy with its own episode state (memory, vision cache, KV, counters) over the same
        loaded bundle and onnxruntime sessions: one per robot in a server, no second load.
        onnxruntime allows concurrent Run calls on one session; each fork is still driven by one
        thread at a time."""
        other = object.__new__(OnnxPolicy)
        other.__dict__.update(self.__dict__)
        other.memory = EpisodicMemory(self.pyramid)
        other.counters = Counters()
        other._prompt = None
        other._text_embeds = {}
        other._prev = None
        other._kv = None
        other._last_hidden = None
        return other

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
        self._prev = None
        self._kv = None

    def _embed(self, ids: tuple[int, ...]) -> np.ndarray:
        return np.asarray(self.embed_table[np.asarray(ids, dtype=np.int64)], dtype=self.float_type)

    # -- one decision ------------------------------------------------------------------------
    def step(self, frame: np.ndarray) -> StepOutput:
        if self._prompt is None:
            raise RuntimeError("reset(instruction) must be called before step(frame)")
        t_total = time.perf_counter()
        timings: dict[str, float] = {}
        selection = self.memory.push(FrameEntry(frame))
        t0 = time.perf_counter()
        seq = self.assembler.assemble(self._prompt, selection)
        timings["assemble"] = _ms(t0)
        self._encode_missing(seq, timings)
        prefix = self._reusable_prefix(seq)
        t0 = time.perf_counter()
        logits = self._decode(seq, prefix)
        timings["decoder"] = _ms(t0)
        if not np.all(np.isfinite(logits)):
            self._prev, self._kv = None, None
            raise PolicyFault("non-finite action logits (NaN or inf) from the decoder")
        self._prev = seq
        timings["total"] = _ms(t_total)
        return StepOutput(
            action_id=argmax_action(logits),
            logits=logits.astype(np.float32),
            latency_ms=timings,
            tokens_recomputed=len(seq) - prefix,
            tokens_reused=prefix,
        )

    def _encode_missing(self, seq: Sequence, timings: dict[str, float]) -> None:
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
                embeds, deepstack = self.vision[res].run(
                    ["image_embeds", "deepstack_embeds"],
                    {"pixel_values": patches.astype(self.float_type)},
                )
            except Exception as exc:
                raise PolicyFault(
                    f"vision graph for {res}px failed: {str(exc).splitlines()[0]}"
                ) from exc
            key = f"vision_{tier_of[res]}"
            timings[key] = timings.get(key, 0.0) + _ms(t0)
            for i, e in enumerate(entries):
                e.embeds[res] = embeds[i]
                e.deepstack[res] = deepstack[i]
            self.counters.vision_calls += 1
            self.counters.vision_frames += len(entries)

    def _reusable_prefix(self, seq: Sequence) -> int:
        if not self.reuse or self._kv is None:
            return 0
        # At least the last token must run: its logits are the decision.
        return min(seq.common_prefix(self._prev), len(seq) - 1)

    def _suffix_inputs(
        self, seq: Sequence, prefix: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """inputs_embeds [1, L-P, H], visual_mask [1, L-P], deepstack [n_ds, V, H] after prefix."""
        pieces, ds = [], []
        frames = iter(seq.frames)
        for span in seq.spans:
            if span.end <= prefix:
                if span.key[0] == "frame":
                    next(frames)
                continue
            if span.key[0] == "text":
                block = self._text_embeds[span.key[1]]
            else:
                slot = next(frames)
                entry: FrameEntry = self.memory[slot.frame]
                block = np.concatenate(
                    [
                        self._text_embeds["vision_start"],
                        entry.embeds[slot.resolution].astype(self.float_type),
                        self._text_embeds["vision_end"],
                    ]
                )
                ds.append(entry.deepstack[slot.resolution])
            # Spans are atomic for reuse, but a prefix capped at L-1 may cut into the last span.
            pieces.append(block[max(0, prefix - span.start) :])
        embeds = np.concatenate(pieces)[None]
        n_ds, hidden = self.dims.num_deepstack, self.dims.hidden_size
        deepstack = (
            np.concatenate(ds, axis=1).astype(self.float_type)
            if ds
            else np.zeros((n_ds, 0, hidden), self.float_type)
        )
        visual = seq.visual_mask[prefix:][None]
        # A cut into a frame span keeps only that frame's visual tokens after the cut.
        if deepstack.shape[1] != int(visual.sum()):
            deepstack = deepstack[:, deepstack.shape[1] - int(visual.sum()) :]
        return embeds, visual, deepstack

    def _decode(self, seq: Sequence, prefix: int) -> np.ndarray:
        embeds, visual, deepstack = self._suffix_inputs(seq, prefix)
        n = embeds.shape[1]
        calls = 1 if self.decoder_chunk <= 0 else -(-n // self.decoder_chunk)
        # Equal chunks (no short last call); the last one ends at the decision token.
        bounds = [round(i * n / calls) for i in range(calls + 1)]
        past = self._past(prefix)
        v0 = 0
        try:
            for a, b in zip(bounds[:-1], bounds[1:], strict=True):
                vis = visual[:, a:b]
                v1 = v0 + int(vis.sum())
                feeds: dict[str, Any] = {
                    "inputs_embeds": embeds[:, a:b],
                    "position_ids": np.ascontiguousarray(
                        seq.position_ids[:, None, prefix + a : prefix + b]
                    ),
                    "attention_mask": np.ones((1, prefix + b), dtype=np.int64),
                    "visual_mask": np.ascontiguousarray(vis),
                    "deepstack_embeds": np.ascontiguousarray(deepstack[:, v0:v1]),
                }
                feeds.update(past)
                logits, presents = self._run_decoder(feeds)
                past = {
                    f"past_key_values.{i}.{kind}": presents[i][j]
                    for i in range(self.dims.num_layers)
                    for j, kind in enumerate(("key", "value"))
                }
                v0 = v1
                self.counters.decoder_runs += 1
        except Exception as exc:
            self._prev, self._kv = None, None
            raise PolicyFault(f"decoder failed: {str(exc).splitlines()[0]}") from exc
        self._kv = presents
        self.counters.decoder_calls += 1
        self.counters.decoder_tokens += len(seq) - prefix
        return logits[0]

    def _past(self, prefix: int) -> dict[str, Any]:
        d = self.dims
        feeds = {}
        for i in range(d.num_layers):
            for j, kind in enumerate(("key", "value")):
                if prefix == 0 or self._kv is None:
                    feeds[f"past_key_values.{i}.{kind}"] = np.zeros(
                        (1, d.num_kv_heads, 0, d.head_dim), self.float_type
                    )
                else:
                    feeds[f"past_key_values.{i}.{kind}"] = self._kv[i][j][:, :, :prefix]
        return feeds

    def _run_decoder(self, feeds: dict[str, Any]) -> tuple[np.ndarray, list[tuple[Any, Any]]]:
        n = self.dims.num_layers
        names = ["action_logits", "last_hidden_state"]
        names += [f"present.{i}.{k}" for i in range(n) for k in ("key", "value")]
        out = self._run_bound(names, feeds) if self.io_binding else self.decoder.run(names, feeds)
        self._last_hidden = out[1]
        presents = [(out[2 + 2 * i], out[3 + 2 * i]) for i in range(n)]
        return out[0], presents

    def _run_bound(self, names: list[str], feeds: dict[str, Any]) -> list[Any]:
        """IO binding: onnxruntime allocates the outputs on the provider's device.

        The present KV comes back to the host because the next step truncates it to the reused
        prefix and onnxruntime's Python API has no device-side slice of an OrtValue; on a Jetson
        (unified memory) that copy is cheap, on a discrete GPU it is one KV transfer per step
        (docs/architecture.md, "Known limits").
        """
        import onnxruntime as ort

        device = (
            "cuda"
            if self.providers[0] in ("CUDAExecutionProvider", "TensorrtExecutionProvider")
            else "cpu"
        )
        binding = self.decoder.io_binding()
        for name, value in feeds.items():
            if isinstance(value, ort.OrtValue):
                binding.bind_ortvalue_input(name, value)
            else:
                binding.bind_ortvalue_input(
                    name, ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(value), device, 0)
                )
        binding.bind_output("action_logits", "cpu")
        binding.bind_output("last_hidden_state", "cpu")
        for name in names[2:]:
            binding.bind_output(name, device)
        self.decoder.run_with_iobinding(binding)
        outs = binding.get_outputs()
        return [outs[0].numpy()] + [o.numpy() for o in outs[1:]]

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
        t0 = time.perf_counter()
        self.step(frame)
        seq = self._prev
        hidden = self._last_hidden
        position, length = seq.next_position, len(seq)
        for _ in range(n_tokens - 1):
            (logits,) = self._lm_head.run(["logits"], {"last_hidden_state": hidden})
            token = int(np.argmax(logits[0]))
            feeds = {
                "inputs_embeds": self._embed((token,))[None],
                "position_ids": np.full((3, 1, 1), position, dtype=np.int64),
                "attention_mask": np.ones((1, length + 1), dtype=np.int64),
                "visual_mask": np.zeros((1, 1), dtype=bool),
                "deepstack_embeds": np.zeros(
                    (self.dims.num_deepstack, 0, self.dims.hidden_size), self.float_type
                ),
            }
            for i, (k, v) in enumerate(self._kv):
                feeds[f"past_key_values.{i}.key"], feeds[f"past_key_values.{i}.value"] = k, v
            names = ["last_hidden_state"] + [
                f"present.{i}.{k}" for i in range(self.dims.num_layers) for k in ("key", "value")
            ]
            out = self.decoder.run(names, feeds)
            hidden = out[0]
            self._kv = [(out[1 + 2 * i], out[2 + 2 * i]) for i in range(self.dims.num_layers)]
            position, length = position + 1, length + 1
        self._prev = None  # the KV now holds generated tokens: never reuse it as a prefix
        return _ms(t0)

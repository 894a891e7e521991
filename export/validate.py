"""Export-time validation: onnxruntime CPU sessions against the transformers reference.

Like optimum's `_run_validation`: open a session per graph, check output names and dynamic axes,
then values. The values come from a short episode (random frames, a random instruction) run
through the shared SequenceAssembler and preprocessing, so every pyramid tier is exercised:

    reference  transformers' Qwen3VLForConditionalGeneration (fp32, CPU) = ground truth
    vision     vision.onnx on all frames of each tier, fed that resolution's tables
               (memvln_edge.vision_tables), vs get_image_features
    suffix     the runtime policy itself (OnnxPolicy, exact reuse, no vision sessions: fed the
               ONNX vision outputs) stepped on the same frames, which must give the reference's
               token sequences: decoder.onnx on the tokens after the prefix unchanged since the
               previous step, with the previous step's present KV truncated to that prefix
    prefill    decoder.onnx on the whole sequence (P = 0), through the same policy's runner
    one_token  decoder.onnx on one appended token (L = 1) after the full sequence, vs a full
               transformers recompute of the sequence plus that token; lm_head.onnx on its
               last_hidden_state vs the reference logits

Metrics over all steps of a check: max_abs = max |x - ref|; max_rel = max_abs / max |ref|
(relative to the largest reference magnitude, so near-zero entries do not blow it up); SQNR dB =
10 log10(sum ref^2 / sum (ref - x)^2). Thresholds per precision are in THRESHOLDS with why.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from memvln_edge import bundle as B
from memvln_edge.checkpoint import Checkpoint
from memvln_edge.policy import PolicyFault
from memvln_edge.preprocess import preprocess_frame
from memvln_edge.runtime.onnx_policy import FrameEntry, OnnxPolicy
from memvln_edge.runtime.sessions import SessionConfig, make_session
from memvln_edge.vision_tables import vision_tables
from memvln_export.trace import TracedGraph

INSTRUCTION_WORDS = (
    "walk",
    "past",
    "the",
    "red",
    "chair",
    "turn",
    "left",
    "stop",
    "at",
    "door",
    "blue",
    "table",
    "go",
    "down",
    "hallway",
    "into",
    "kitchen",
    "wait",
)


@dataclass(frozen=True)
class Threshold:
    metric: str  # max_rel | sqnr_db | rate
    op: str  # <= | >= | report
    value: float
    why: str

    def passes(self, measured: float) -> bool:
        if self.op == "report":  # measured and recorded, not a gate
            return True
        if math.isnan(measured):
            return False
        return measured <= self.value if self.op == "<=" else measured >= self.value


_FP32 = Threshold(
    "max_rel", "<=", 1e-4, "same math in fp32; only summation order differs (measured ~1e-6)"
)
LM_HEAD_WHY = (
    "reported only: lm_head.onnx serves the autoregressive text-action baseline, never the "
    "fast action, whose 10-row head stays fp32"
)

THRESHOLDS: dict[str, dict[str, Threshold]] = {
    "fp32": {
        "values": _FP32,
        "agreement": Threshold("rate", ">=", 1.0, "fp32 must pick the reference's action"),
    },
    "fp16": {
        "values": Threshold(
            "sqnr_db", ">=", 30.0, "fp16 weights/activations with fp32 norms: ~11 bits"
        ),
        "agreement": Threshold("rate", ">=", 0.75, "near-tied random-model logits may flip"),
    },
    "int8": {
        "values": Threshold("sqnr_db", ">=", 20.0, "torchao's int8 bar (compute_error > 20 dB)"),
        "agreement": Threshold("rate", ">=", 0.5, "near-tied random-model logits may flip"),
        "lm_head": Threshold("sqnr_db", "report", 20.0, LM_HEAD_WHY),
    },
    "int4": {
        "values": Threshold("sqnr_db", ">=", 10.0, "4-bit weights: reported, loose bar"),
        "lm_head": Threshold("sqnr_db", "report", 10.0, LM_HEAD_WHY),
        "agreement": Threshold(
            "rate",
            "report",
            0.0,
            "reported only: on a random checkpoint the ten logits are "
            "near-tied and steps are correlated, so 4-bit flips are not a parity signal",
        ),
    },
}


class ErrorStat:
    """Accumulates max_abs, max |ref| and the SQNR sums over several arrays."""

    def __init__(self) -> None:
        self.max_abs = 0.0
        self.max_ref = 0.0
        self.sig = 0.0
        self.noise = 0.0
        self.count = 0

    def add(self, ref: np.ndarray, x: np.ndarray) -> None:
        ref64, x64 = np.asarray(ref, np.float64), np.asarray(x, np.float64)
        if ref64.shape != x64.shape:
            raise ValueError(f"shape {x64.shape} != reference {ref64.shape}")
        if ref64.size == 0:
            return
        err = np.abs(ref64 - x64)
        self.max_abs = max(self.max_abs, float(np.nan_to_num(err, nan=np.inf).max()))
        self.max_ref = max(self.max_ref, float(np.abs(ref64).max()))
        self.sig += float((ref64**2).sum())
        self.noise += float(np.nan_to_num((ref64 - x64) ** 2, nan=np.inf).sum())
        self.count += 1

    def as_dict(self) -> dict[str, float]:
        rel = (
            self.max_abs / self.max_ref
            if self.max_ref > 0
            else (0.0 if self.max_abs == 0 else math.inf)
        )
        if self.noise == 0:
            sqnr = math.inf
        elif math.isinf(self.noise):
            sqnr = -math.inf
        else:
            sqnr = 10 * math.log10(self.sig / self.noise) if self.sig > 0 else -math.inf
        return {"max_abs": self.max_abs, "max_rel": rel, "sqnr_db": sqnr, "arrays": self.count}


@dataclass
class ParityReport:
    precision: str
    steps: int
    seed: int
    instruction: str
    frames: str = "synthetic"  # what the episode's frames were
    pyramid: dict[str, Any] = field(default_factory=dict)  # the episode's tiers (counts, sides)
    metrics: dict[str, dict[str, float]] = field(default_factory=dict)
    checks: list[dict[str, Any]] = field(default_factory=list)
    agreement: dict[str, Any] = field(default_factory=dict)
    cases: dict[str, int] = field(default_factory=dict)
    # per decoder layer, the residual stream after it on the first step's prefill (a diagnosis,
    # not a gate): [{"layer": "inputs" | i, "sqnr_db", "max_rel", "rows"}]
    layers: list[dict[str, Any]] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return all(c["passed"] for c in self.checks)

    def first_failure(self) -> str | None:
        for c in self.checks:
            if not c["passed"]:
                return (
                    f"parity check {c['name']} failed: {c['metric']} = {_fmt(c['value'])}, expected "
                    f"{c['op']} {_fmt(c['threshold'])} for {self.precision}"
                )
        return None

    def add_check(self, name: str, threshold: Threshold, value: float, detail: str = "") -> None:
        self.checks.append(
            {
                "name": name,
                "metric": threshold.metric,
                "op": threshold.op,
                "threshold": threshold.value,
                "value": _json_float(value),
                "passed": threshold.passes(value),
                "why": detail or threshold.why,
            }
        )

    def as_dict(self) -> dict[str, Any]:
        return {
            "reference": "transformers Qwen3VLForConditionalGeneration, fp32, CPU, same "
            "SequenceAssembler; decoder layers, vision blocks and mergers streamed from the "
            "checkpoint one at a time, embedding rows read as asked, the head in chunks "
            "(memvln_export.streamref: transformers' own forward, one module's weights resident)",
            "pyramid": self.pyramid,
            "provider": "CPUExecutionProvider",
            "precision": self.precision,
            "steps": self.steps,
            "seed": self.seed,
            "instruction": self.instruction,
            "frames": self.frames,
            "definitions": {
                "max_abs": "max over elements and steps of |onnx - reference|",
                "max_rel": "max_abs / max |reference| over the same elements and steps",
                "sqnr_db": "10*log10(sum reference^2 / sum (reference - onnx)^2) over all steps",
                "rate": "fraction of steps whose argmax action equals the reference's",
            },
            "cases": dict(self.cases),
            "metrics": {
                k: {m: _json_float(v) for m, v in d.items()} for k, d in self.metrics.items()
            },
            "agreement": self.agreement,
            "checks": self.checks,
            "layers": [
                {k: _json_float(v) if isinstance(v, float) else v for k, v in d.items()}
                for d in self.layers
            ],  # fmt: skip
            "passed": self.passed,
        }

    def weakest_layer(self) -> str | None:
        """The layer whose output lost the most SQNR against its input, as one phrase."""
        rows = [d for d in self.layers if math.isfinite(d["sqnr_db"])]
        drops = [(a["sqnr_db"] - b["sqnr_db"], a, b) for a, b in zip(rows, rows[1:], strict=False)]
        if not drops:
            return None
        drop, a, b = max(drops, key=lambda t: t[0])
        return (
            f"layers.{b['layer']} ({a['sqnr_db']:.1f} -> {b['sqnr_db']:.1f} dB on the residual "
            f"stream, the largest drop of {len(drops)} layers)"
        )


def _json_float(v: float) -> float | str:
    return v if math.isfinite(v) else ("inf" if v > 0 else "-inf" if v < 0 else "nan")


def _fmt(v: Any) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


# ---------------------------------------------------------------------------- structure


def release_heap() -> None:
    """Collect, then hand the C heap's free pages back to the OS (glibc's malloc_trim): a
    phase's freed tensors otherwise stay in the process's RSS through the next phase."""
    import contextlib
    import ctypes
    import gc

    gc.collect()
    # not glibc: the pages stay mapped, nothing else changes
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def computes_in_half(entry: B.GraphEntry) -> bool:
    """Whether a graph computes in float16 (--fp16, or the fp16 form of --int4)."""
    q = entry.quantisation
    return q.method == "fp16" or q.options.get("compute") == "float16"


def session_config(threads: int = 2, half: bool = False) -> SessionConfig:
    """CPU session options as the runtime's, without onnxruntime's CPU arena (validation runs
    many shapes, and memory is its bound). `half`: a float16 graph, which this CPU provider has
    few kernels for. onnxruntime then casts each float16 weight to float32 before its op, and
    with graph optimisation on, constant folding stores those casts: a float32 copy of every
    weight beside the float16 one, resident for the session's life (798 MiB for the 2B cut's
    403 MB decoder, tools/bench_fp16_sessions.py; the full 2B's decoder phase peaked at 6,774 MiB). With optimisation off and priority order the casts
    run when their op does and are freed after it. The graph file, its ops and their float32
    arithmetic on this CPU are the same either way; only the CPU-specific fusions are not
    applied, and a GPU provider (fp16 kernels, its own fusions) runs neither form
    (docs/export.md, "Validating fp16 graphs")."""
    return SessionConfig(
        intra_op_threads=threads,
        inter_op_threads=1,
        cpu_mem_arena=False,
        graph_optimization="disable" if half else "all",
        execution_order="priority" if half else "default",
    )


def open_session(path: Path, threads: int = 2, half: bool = False):
    """A CPU session opened as the runtime opens one (a graph that fails to load: MemVLNError),
    with session_config's options."""
    return make_session(path, session_config(threads, half))


# ---------------------------------------------------------------------------- values


def smooth_scene(rng: np.random.Generator) -> np.ndarray:
    """A random camera-sized frame: a low-frequency colour field plus mild pixel noise."""
    from PIL import Image

    h, w = (int(x) for x in rng.integers(48, 160, size=2))
    coarse = rng.integers(0, 256, size=(4, 5, 3), dtype=np.uint8)
    field = np.asarray(
        Image.fromarray(coarse).resize((w, h), Image.Resampling.BICUBIC), dtype=np.float32
    )
    noisy = field + rng.normal(0.0, 6.0, size=field.shape)
    return np.clip(noisy, 0, 255).astype(np.uint8)


class Episode:
    """The validation (and calibration) episode: seeded frames through the reference policy,
    whose memory and assembler the runtime policy shares."""

    def __init__(
        self,
        ckpt: Checkpoint,
        model,
        seed: int,
        frames: list[np.ndarray] | None = None,
        pyramid=None,
    ) -> None:
        import torch

        from memvln_edge.reference import ReferencePolicy

        self.torch = torch
        self.ckpt = ckpt
        self.model = model
        self.policy = ReferencePolicy(
            ckpt, dtype="fp32", device="cpu", model=model, pyramid=pyramid
        )
        self.rng = np.random.default_rng(seed)
        self.action_ids = list(ckpt.action_token_ids)
        self.frames = list(frames or [])
        self._order: list[int] = []
        self.frames_drawn = 0

    def frame(self) -> np.ndarray:
        """The next of the given frames (each pass over them in a seeded random order, so a
        short episode still samples the whole folder), or a smooth random scene: a
        low-frequency colour field plus mild pixel noise.

        Not white noise: white noise drives a trained vision tower far outside its input
        distribution and understates quantised parity (shipped MiniWorld policy, int8 vision_96:
        15.2 dB on white noise vs 49.5 dB on MiniWorld frames; docs/export.md).
        """
        if self.frames:
            if not self._order:
                self._order = [int(i) for i in self.rng.permutation(len(self.frames))]
            self.frames_drawn += 1
            return self.frames[self._order.pop()]
        return smooth_scene(self.rng)

    def reference(
        self, inputs: dict, vision, input_ids, position_ids
    ) -> tuple[np.ndarray, np.ndarray]:
        """(final-norm hidden of the last position [H], full logits [vocab]) from transformers."""
        with self.torch.inference_mode():
            out = self.model.model(
                input_ids=input_ids,
                position_ids=position_ids,
                image_grid_thw=inputs["image_grid_thw"],
                mm_encoder_outputs={"image": vision},
                use_cache=False,  # one forward: a cache of every layer's KV would be dead weight
            )
            last = out.last_hidden_state[0, -1]
            logits = self.model.lm_head(last)
        return last.numpy(), logits.numpy()

    @staticmethod
    def tier_batches(seq, inputs) -> dict[int, tuple[list[int], np.ndarray]]:
        """{resolution: (indexes of that tier's frames in sequence order, the step's patches of
        those frames stacked [frames, N, D])}."""
        pv = inputs["pixel_values"].numpy()
        spans = _slices(seq)
        return {
            res: (idx, np.stack([pv[spans[i][0] : spans[i][0] + spans[i][1]] for i in idx]))
            for res, idx in _tier_index(seq).items()
        }


@dataclass
class _RefStep:
    """One step of the episode on the reference side, kept for the onnxruntime phase."""

    frame: np.ndarray  # the step's new camera frame
    seq: Any
    pixel_values: np.ndarray  # the step's patches, all frames (sequence order)
    vision: dict[int, tuple[np.ndarray, np.ndarray]]  # res -> reference (embeds, deepstack)
    last: np.ndarray  # final-norm hidden of the last position
    actions: np.ndarray  # the ten action logits
    token: int  # the reference's action token, appended for the one-token case
    one_last: np.ndarray
    one_logits: np.ndarray  # full vocabulary, after that token
    # step 0 only: the residual stream entering each decoder layer and the final norm, at
    # LAYER_ROWS of the positions ([inputs, after layer 0, ..., after the last layer])
    layer_rows: list[np.ndarray] | None = None


LAYER_ROW_STRIDE = 8  # every 8th position and the last: 1/8 of the prefill's activations


def layer_rows(n: int) -> np.ndarray:
    return np.unique(np.r_[np.arange(0, n, LAYER_ROW_STRIDE), n - 1])


def _capture_layers(model, rows: np.ndarray):
    """Forward pre-hooks on every decoder layer and the final norm recording their input rows
    (transformers' residual stream, DeepStack added); returns (captured list, remove())."""
    import torch

    text = model.model.language_model
    captured: list[np.ndarray] = []
    index = torch.from_numpy(rows)

    def hook(_module, args, kwargs):
        h = args[0] if args else kwargs["hidden_states"]
        captured.append(h[0, index].detach().float().numpy().copy())

    handles = [m.register_forward_pre_hook(hook, with_kwargs=True) for m in text.layers]
    handles.append(text.norm.register_forward_pre_hook(hook, with_kwargs=True))

    def remove() -> None:
        for h in handles:
            h.remove()

    return captured, remove


def _tier_index(seq) -> dict[int, list[int]]:
    """{resolution: indexes of that tier's frames in sequence order}."""
    tiers: dict[int, list[int]] = {}
    for i, s in enumerate(seq.frames):
        tiers.setdefault(s.resolution, []).append(i)
    return dict(sorted(tiers.items()))


def _reference_phase(ep: Episode, steps: int, resolutions: list[int], instruction: str):
    """The whole episode through transformers, before any onnxruntime session exists: the
    validation peak is the larger of the two phases, not their sum (memvln_export.budget)."""
    torch, model = ep.torch, ep.model
    ep.policy.reset(instruction)
    out: list[_RefStep] = []
    for _ in range(steps):
        frame = ep.frame()
        inputs, seq = ep.policy.build_inputs(frame)
        with torch.inference_mode():
            vision = model.model.get_image_features(
                inputs["pixel_values"], inputs["image_grid_thw"], return_dict=True
            )
        per_tier = {}
        for res, idx in _tier_index(seq).items():
            ref_emb = np.stack([vision.pooler_output[i].numpy() for i in idx])
            ref_ds = np.stack(
                [np.stack([f[i].numpy() for f in vision.deepstack_features], 0) for i in idx]
            )
            per_tier[res] = (ref_emb, ref_ds)
        ids = inputs["input_ids"]
        captured = remove = None
        if not out:  # step 0: the per-layer breakdown's reference rows
            captured, remove = _capture_layers(model, layer_rows(ids.shape[1]))
        try:
            ref_last, ref_logits = ep.reference(inputs, vision, ids, inputs["position_ids"])
        finally:
            if remove is not None:
                remove()
        actions = ref_logits[ep.action_ids]
        tok = ep.action_ids[int(np.argmax(actions))]
        pos = np.full((3, 1), seq.next_position, np.int64)
        ids1 = torch.cat([ids, torch.tensor([[tok]])], dim=1)
        pos1 = torch.cat([inputs["position_ids"], torch.from_numpy(pos)[:, None]], dim=2)
        one_last, one_logits = ep.reference(inputs, vision, ids1, pos1)
        out.append(
            _RefStep(
                frame,
                seq,
                inputs["pixel_values"].numpy().copy(),
                per_tier,
                ref_last.copy(),
                actions.copy(),
                tok,
                one_last.copy(),
                one_logits.copy(),
                captured,
            )
        )
    # Two more frames at every resolution, so a tier the short episode never reached (e.g.
    # long-term frames after 12 steps) and a profile-only resolution are still compared.
    extra: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for res in resolutions:
        pairs = [preprocess_frame(ep.frame(), res, ep.ckpt.vision) for _ in range(2)]
        with torch.inference_mode():
            ref = model.model.get_image_features(
                torch.from_numpy(np.concatenate([p for p, _ in pairs])),
                torch.tensor([grid for _, grid in pairs]),
                return_dict=True,
            )
        ref_ds = np.stack(
            [np.stack([f[i].numpy() for f in ref.deepstack_features]) for i in range(2)]
        )
        extra[res] = (
            np.stack([p for p, _ in pairs]),
            np.stack([t.numpy() for t in ref.pooler_output]),
            ref_ds,
        )
    return out, extra


# Patches per vision call in validation (one 512 px frame at patch 16): a batch of four 512 px
# frames held about 860 MiB of activations at once on the 2B geometry's vision tower, one
# frame a quarter of that; every frame's outputs are its own, so the split changes nothing.
VISION_PATCHES_PER_CALL = 1024


def _run_vision(session, batch: np.ndarray, tables: dict) -> tuple[np.ndarray, np.ndarray]:
    """The vision graph on `batch` [frames, patches, D], a few frames per call."""
    per_call = max(1, VISION_PATCHES_PER_CALL // batch.shape[1])
    outs = [
        session.run(None, {"pixel_values": batch[i : i + per_call], **tables})
        for i in range(0, batch.shape[0], per_call)
    ]
    return np.concatenate([o[0] for o in outs]), np.concatenate([o[1] for o in outs])


def _slices(seq) -> list[tuple[int, int]]:
    """(offset, patches) of each frame inside the step's pixel_values, sequence order."""
    spans, off = [], 0
    for slot in seq.frames:
        n = slot.grid_thw[1] * slot.grid_thw[2]
        spans.append((off, n))
        off += n
    return spans


def _contract_check(report: ParityReport, name: str, problem: str | None, why: str) -> None:
    report.checks.append(
        {
            "name": name,
            "metric": "contract",
            "op": "==",
            "threshold": "names+axes" if name.startswith("io.") else "ok",
            "value": problem or "ok",
            "passed": problem is None,
            "why": why,
        }
    )


IO_WHY = "I/O names and dynamic axes of the graph contract"


def _structure_check(report: ParityReport, session, g: TracedGraph) -> bool:
    problem = B.session_io_problem(session, g)
    _contract_check(report, f"io.{g.name}", problem, IO_WHY)
    return problem is None


def _decoder_phase(report: ParityReport, stat, policy, lm_head, ref_steps, image, deep):
    """The episode through OnnxPolicy with exact reuse (the robot's path: the suffix case),
    plus a full prefill of each step's sequence and one appended token after it, compared with
    the reference; (the agreement per step, step 0's full-prefill feeds), or None when a step
    could not be compared (a failed check is then in the report)."""
    entries = {k: FrameEntry(r.frame) for k, r in enumerate(ref_steps)}
    action_ids = list(policy.bundle.action_token_ids)
    policy.reset(report.instruction)
    agree = []
    for k, r in enumerate(ref_steps):
        # This step's vision outputs for every frame, as the reference step saw them (dynamic
        # int8 quantises a batch as a whole, so a frame's outputs depend on its batch).
        for i, slot in enumerate(r.seq.frames):
            entries[slot.frame].embeds[slot.resolution] = image[k][i]
            entries[slot.frame].deepstack[slot.resolution] = deep[k][i]
        try:
            out = policy.step(entries[k])
        except PolicyFault as exc:
            _contract_check(report, "decoder.step", str(exc), "the runtime policy's decoder step")
            return None
        seq = policy.sequence
        fields = ("input_ids", "position_ids", "visual_mask")
        if not all(np.array_equal(getattr(seq, f), getattr(r.seq, f)) for f in fields):
            problem = f"step {k}: OnnxPolicy's tokens differ from the reference's"
            _contract_check(report, "decoder.sequence", problem, "one assembler for both")
            return None
        full = policy.prefill()
        if k == 0:
            embeds, visual, deepstack = policy.decoder_inputs(seq, 0, len(seq))
            feeds0 = policy.runner.feeds(embeds, seq.position_ids, visual, deepstack)
        stat("prefill.action_logits").add(r.actions, full.action_logits[0])
        stat("prefill.last_hidden_state").add(r.last, full.last_hidden[0])
        agree.append(int(np.argmax(full.action_logits[0])) == int(np.argmax(r.actions)))
        report.cases["prefill"] = report.cases.get("prefill", 0) + 1
        if out.tokens_reused:
            stat("suffix.action_logits").add(r.actions, out.logits)
            stat("suffix.last_hidden_state").add(r.last, policy.last_hidden[0])
            report.cases["suffix"] = report.cases.get("suffix", 0) + 1
            reused = report.cases.get("suffix_tokens_reused", 0) + out.tokens_reused
            report.cases["suffix_tokens_reused"] = reused
        one = policy.runner.one_token(
            policy.embed_table[[r.token]], seq.next_position, full.presents
        )
        stat("one_token.action_logits").add(r.one_logits[action_ids], one.action_logits[0])
        stat("one_token.last_hidden_state").add(r.one_last, one.last_hidden[0])
        if lm_head is not None:  # the optional text-action head (--text-head)
            hidden = one.last_hidden.astype(np.float32)
            head = lm_head.run(None, {"last_hidden_state": hidden})[0][0]
            stat("lm_head.logits").add(r.one_logits, head)
        report.cases["one_token"] = report.cases.get("one_token", 0) + 1
    return agree, feeds0


def _layer_breakdown(
    report: ParityReport, decoder: Path, feeds: dict, ref_rows, threads: int, half: bool
):
    """Each decoder layer's output (the residual stream, `/layers.{i}/h` in the stitched graph)
    on step 0's full prefill against transformers' at the same positions: a copy of the graph
    proto with those values as extra outputs, beside the original so that it reads the same
    external data, run once and removed. Names the layer a failing gate should look at."""
    import onnx

    model = onnx.load(str(decoder), load_external_data=False)
    produced = {o for n in model.graph.node for o in n.output}
    names = [f"/layers.{i}/h" for i in range(len(ref_rows) - 1)]
    if not all(n in produced for n in names):  # not a stitched decoder: nothing to break down
        return
    model.graph.output.extend(onnx.ValueInfoProto(name=n) for n in names)
    probe = decoder.with_name(".layer_probe.onnx")
    try:
        onnx.save(model, str(probe))
        del model
        session = open_session(probe, threads, half)
        outs = session.run(names, feeds)
        del session
    finally:
        probe.unlink(missing_ok=True)
    n = feeds["inputs_embeds"].shape[1]  # [1, n, H]
    rows = layer_rows(n)
    arrays = [np.asarray(feeds["inputs_embeds"][0], np.float32)[rows]]
    for out in outs:
        h = np.asarray(out, np.float32).reshape(-1, out.shape[-1])
        arrays.append(h[rows] if len(h) == n else h[-1:])  # the last layer may be last-only
    for i, (ref, x) in enumerate(zip(ref_rows, arrays, strict=True)):
        ref = ref if len(x) == len(ref) else ref[-1:]
        stat = ErrorStat()
        stat.add(ref, x)
        d = stat.as_dict()
        report.layers.append(
            {
                "layer": "inputs" if i == 0 else i - 1,
                "sqnr_db": d["sqnr_db"],
                "max_rel": d["max_rel"],
                "rows": int(len(x)),
            }  # fmt: skip
        )


def validate_bundle(
    ckpt: Checkpoint,
    bundle: B.Bundle,
    graphs: list[TracedGraph],
    steps: int = 6,
    seed: int = 0,
    model=None,
    threads: int = 2,
    frames: list[np.ndarray] | None = None,
    frames_label: str = "synthetic",
    counts: tuple[int, int, int] | None = None,
    extra_resolutions: tuple[int, ...] = (),
    on_stage=None,
) -> ParityReport:
    """Run every check on `bundle` (the staged bundle, read through the runtime's own Bundle
    before its manifest records the result); never raises for a failed check (the report says
    which failed).
    `frames`: the episode's frames (cycled) instead of smooth random scenes. `counts`: frames per
    tier for the episode (default the checkpoint's pyramid; a shorter sequence bounds the time of
    a real-size validation; the vision graph is still checked at every tier resolution).
    `extra_resolutions`: more resolutions to check the vision graph at (a profile's pyramid).

    Three phases, so that at most one large thing is resident at a time: the episode through
    transformers (decoder layers streamed), which is then released; the vision graph in its own
    onnxruntime session, run on every tier's frames and closed; the decoder (and the optional
    lm_head), through OnnxPolicy without a vision session. `on_stage(msg)` hears each phase
    start (memvln-export's progress lines; tools.rss_trace pairs its samples with them)."""
    import dataclasses

    from memvln_export.streamref import streamed_hf_model

    words = random.Random(seed).choices(INSTRUCTION_WORDS, k=8)
    pyramid = ckpt.spec.pyramid
    if counts is not None:
        pyramid = dataclasses.replace(pyramid, counts=tuple(counts)).validate("--validation-frames")
    precision, bundle_dir = bundle.precision, bundle.root
    report = ParityReport(precision, steps, seed, " ".join(words) + ".", frames_label)
    report.pyramid = {"counts": list(pyramid.counts), "resolutions": list(pyramid.resolutions)}
    limits = THRESHOLDS[precision]
    stats: dict[str, ErrorStat] = {}

    def stat(name: str) -> ErrorStat:
        return stats.setdefault(name, ErrorStat())

    stage = on_stage or (lambda _msg: None)
    release_heap()  # the export's freed graphs and tensors, before the first phase grows
    # 1. transformers itself, its decoder layers streamed from disk: any size fits (streamref.py)
    stage(f"validation 1/3: the transformers reference, {steps} steps")
    own_model = model is None
    model = model if model is not None else streamed_hf_model(ckpt)
    ep = Episode(ckpt, model, seed, frames, pyramid)
    resolutions = sorted(set(pyramid.resolutions) | set(extra_resolutions))
    ref_steps, extra = _reference_phase(ep, steps, resolutions, report.instruction)
    ep.model = ep.policy = model = None  # type: ignore[assignment]
    if own_model:
        release_heap()

    # 2. the vision graph alone: the ONNX image/deepstack embeddings of every frame, per tier,
    # fed the tables the runtime computes from the manifest's dims (so a wrong record fails here)
    d = bundle.dims
    tables = {
        r: vision_tables(r, d.patch_size, d.merge_size, d.vision_positions) for r in resolutions
    }
    stage("validation 2/3: the vision graph")
    image: list[list[np.ndarray | None]] = [[None] * len(r.seq.frames) for r in ref_steps]
    deep: list[list[np.ndarray | None]] = [[None] * len(r.seq.frames) for r in ref_steps]
    for g in graphs:
        if g.kind != "vision":
            continue
        half = computes_in_half(bundle.manifest.graphs[g.name])
        session = open_session(bundle_dir / g.file, threads, half)
        if not _structure_check(report, session, g):
            return report
        for res in resolutions:
            for k, r in enumerate(ref_steps):
                idx = _tier_index(r.seq).get(res)
                if not idx:
                    continue
                spans = _slices(r.seq)
                batch = np.stack(
                    [r.pixel_values[spans[i][0] : spans[i][0] + spans[i][1]] for i in idx]
                )
                emb, ds = _run_vision(session, batch, tables[res])
                for j, i in enumerate(idx):
                    image[k][i], deep[k][i] = emb[j], ds[j]
                stat(f"vision_{res}.image_embeds").add(r.vision[res][0], emb)
                stat(f"vision_{res}.deepstack_embeds").add(r.vision[res][1], ds)
            batch, ref_emb, ref_ds = extra[res]
            emb, ds = _run_vision(session, batch, tables[res])
            stat(f"vision_{res}.image_embeds").add(ref_emb, emb)
            stat(f"vision_{res}.deepstack_embeds").add(ref_ds, ds)
        del session
        release_heap()

    # The reference's patches and vision outputs are done with: the decoder phase feeds the
    # ONNX vision outputs (about 0.3 GB on the 2B cut's six steps, freed before its session).
    for r in ref_steps:
        r.pixel_values = r.vision = None  # type: ignore[assignment]
    del extra
    release_heap()

    # 3. the decoder through the runtime policy itself, fed the ONNX vision outputs
    stage("validation 3/3: the decoder through the runtime")
    half = computes_in_half(bundle.manifest.graphs["decoder"])
    try:
        policy = OnnxPolicy(bundle, session_config(threads, half), pyramid=pyramid, vision=False)
    except B.SessionIOError as exc:  # any other BundleError here is an export bug: raised
        _contract_check(report, "io.decoder", str(exc), IO_WHY)
        return report
    _contract_check(report, "io.decoder", None, IO_WHY)  # OnnxPolicy checked it on opening
    sessions = {}
    for g in graphs:
        if g.kind == "lm_head":
            half_head = computes_in_half(bundle.manifest.graphs[g.name])
            sessions[g.name] = open_session(bundle_dir / g.file, threads, half_head)
            if not _structure_check(report, sessions[g.name], g):
                return report
    done = _decoder_phase(report, stat, policy, sessions.get("lm_head"), ref_steps, image, deep)
    if done is None:
        return report
    agree, feeds0 = done
    decoder_file = bundle_dir / policy.bundle.manifest.graphs["decoder"].file
    del policy, sessions
    release_heap()
    if ref_steps[0].layer_rows is not None:
        stage("validation: the per-layer breakdown")
        _layer_breakdown(report, decoder_file, feeds0, ref_steps[0].layer_rows, threads, half)

    if frames:
        report.frames = f"{frames_label}; {ep.frames_drawn} frames drawn"
    report.metrics = {k: s.as_dict() for k, s in sorted(stats.items())}
    values = limits["values"]
    for name, s in report.metrics.items():
        limit = limits.get("lm_head", values) if name.startswith("lm_head.") else values
        report.add_check(name, limit, s[limit.metric])
    for case in ("prefill", "suffix", "one_token"):
        if not report.cases.get(case):
            report.checks.append(
                {
                    "name": f"cases.{case}",
                    "metric": "count",
                    "op": ">=",
                    "threshold": 1,
                    "value": 0,
                    "passed": False,
                    "why": "the episode must exercise every decoder case",
                }
            )
    rate = sum(agree) / len(agree) if agree else 0.0
    report.agreement = {"rate": rate, "steps": len(agree), "agreed": int(sum(agree))}
    report.add_check("actions.agreement", limits["agreement"], rate)
    return report

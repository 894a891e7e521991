"""What an export will need in memory, computed from the checkpoint's headers before any work.

The streamed export has two phases that never overlap:

    trace + precision pass   one part at a time (a decoder layer, a vision block, the text head):
                             its float32 weights in the module, in the traced program, and in the
                             quantiser's working copies  ->  PART_COPIES x the largest part
    validation               first transformers in float32 with every large module streamed
                             (memvln_export.streamref): the small resident tensors (norms,
                             patch and position embeddings) plus the largest module twice, two
                             chunks of the head and the episode's activations (the int8
                             SmoothQuant pass runs the same model before tracing); released,
                             then the vision graph in its own
                             onnxruntime session; then the decoder session with the mapped
                             embedding table. The peak is the largest of these, not their sum.

Both add the interpreter and libraries (BASE_BYTES). The constants were fitted to measured peaks
(docs/export.md, "Memory plan"); the estimate is conservative, not exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from memvln_edge.checkpoint import Checkpoint
from memvln_edge.errors import MemVLNError

BASE_BYTES = 1_500_000_000  # python, torch, onnxruntime, onnx, transformers imported
PART_COPIES = 4.0
# onnxruntime's sessions over the written graphs, relative to their bytes on disk (float32
# weights are used in place; quantised ones are prepacked, roughly one more copy).
SESSION_FACTOR = 2.5
TEXT_LAYERS = "model.language_model.layers."
_PER_BYTE = {"fp32": 4.0, "fp16": 2.0, "int8": 1.0, "int4": 0.625}  # stored bytes per parameter


# glibc's malloc serves a request of at least this many bytes with its own mapping, returned to
# the OS on free (keep_large_allocations_mapped below).
MMAP_THRESHOLD_BYTES = 1 << 20
_M_MMAP_THRESHOLD = -3  # mallopt's parameter number (malloc.h)


def keep_large_allocations_mapped(threshold: int = MMAP_THRESHOLD_BYTES) -> bool:
    """Pin glibc's mmap threshold for this process (True where it took effect).

    glibc raises its threshold each time a mapped block is freed, up to 32 MiB, so after the
    first few large tensors are freed every later one below 32 MiB comes from the heap, where
    freed space stays in the RSS and fragments. An export allocates and frees thousands of them
    (each streamed layer's float32 weights, transformers' activations); with the threshold pinned
    at 1 MiB each goes back to the OS when freed. Measured on the 2B 4/6 cut's int8 export,
    one run each way (docs/results.md): the validation reference phase 1,999 -> 1,119 MiB, the
    whole export's peak 2,023 -> 1,516 MiB, 153 -> 186 s. Not glibc (musl, macOS): nothing
    changes. The setting stays for the rest of the process."""
    import ctypes

    try:
        return bool(ctypes.CDLL("libc.so.6").mallopt(_M_MMAP_THRESHOLD, threshold))
    except (OSError, AttributeError):
        return False


@dataclass(frozen=True)
class ExportBudget:
    largest_part_bytes: int  # float32
    export_bytes: int
    validate_bytes: int  # 0 without validation
    available_bytes: int | None

    @property
    def needed_bytes(self) -> int:
        return max(self.export_bytes, self.validate_bytes)

    def as_dict(self) -> dict[str, float | None]:
        gib = 2**30
        return {
            "largest_part_gib": round(self.largest_part_bytes / gib, 2),
            "export_gib": round(self.export_bytes / gib, 2),
            "validate_gib": round(self.validate_bytes / gib, 2),
            "needed_gib": round(self.needed_bytes / gib, 2),
            "available_gib": None
            if self.available_bytes is None
            else round(self.available_bytes / gib, 2),
        }


def _numel(shape: tuple[int, ...]) -> int:
    return math.prod(shape)


def part_of(name: str) -> str:
    """Which traced part a checkpoint tensor belongs to (memvln_export.parts)."""
    for prefix in (TEXT_LAYERS, "model.visual.blocks."):
        if name.startswith(prefix):
            return prefix + name[len(prefix) :].split(".", 1)[0]
    if name.startswith("model.visual.deepstack_merger_list."):
        return "model.visual.blocks.deepstack"  # traced inside a block: counted with the largest
    if name.startswith("model.visual."):
        return "model.visual.rest"
    return name


# The streamed reference's head computes its logits this many vocabulary rows at a time
# (memvln_export.streamref reads it here: 64 MB of float32 at a hidden size of 2,048).
HEAD_CHUNK_ROWS = 8192
STREAMED = (TEXT_LAYERS, "model.visual.blocks.", "model.visual.deepstack_merger_list.")


def _streamed_module(name: str) -> str | None:
    """The streamed reference's module holding a tensor ("table" for the vocabulary tables,
    read a row or a chunk at a time), or None for a resident one (memvln_export.streamref)."""
    if name in ("lm_head.weight", "model.language_model.embed_tokens.weight"):
        return "table"
    for prefix in STREAMED:
        if name.startswith(prefix):
            return prefix + name[len(prefix) :].split(".", 1)[0]
    if name.startswith("model.visual.merger."):
        return "model.visual.merger"
    return None


def estimate(
    ckpt: Checkpoint,
    precision: str,
    validate: bool,
    text_head: bool,
    validation_tokens: int,
    available: int | None = None,
    calibrate: bool = False,
) -> ExportBudget:
    """The budget of exporting `ckpt` (see the module docstring). `calibrate`: the int8
    SmoothQuant pass runs the streamed transformers model before tracing (its resident tensors
    count in the export phase)."""
    parts: dict[str, int] = {}
    for name, info in ckpt.tensors.items():
        if name in ("lm_head.weight", "model.language_model.embed_tokens.weight"):
            continue  # written a chunk at a time, or only its ten action rows traced
        parts[part_of(name)] = parts.get(part_of(name), 0) + 4 * _numel(info.shape)
    ds = parts.pop("model.visual.blocks.deepstack", 0)
    n_ds = max(1, len(ckpt.vision_config.get("deepstack_visual_indexes", [])))
    blocks = [v for k, v in parts.items() if k.startswith("model.visual.blocks.")]
    if blocks:
        parts["model.visual.blocks.max+merger"] = max(blocks) + ds // n_ds
    tc = ckpt.text_config
    vocab_hidden = tc["vocab_size"] * tc["hidden_size"]
    if text_head:
        parts["lm_head"] = 4 * vocab_hidden
    largest = max(parts.values()) if parts else 0
    export = BASE_BYTES + int(PART_COPIES * largest)
    # transformers with every large module streamed (memvln_export.streamref): the small
    # tensors in fp32, the largest streamed module twice (its fp32 weights and the checkpoint
    # bytes read for them), two chunks of the head, and the episode's activations
    modules: dict[str, int] = {}
    resident = 0
    for name, info in ckpt.tensors.items():
        nbytes = 4 * _numel(info.shape)
        module = _streamed_module(name)
        if module is None:
            resident += nbytes
        elif module != "table":
            modules[module] = modules.get(module, 0) + nbytes
    resident += 2 * 4 * HEAD_CHUNK_ROWS * tc["hidden_size"]
    heads, L = tc["num_attention_heads"], validation_tokens
    activations = 4 * (2 * heads * L * L + 24 * L * tc["hidden_size"])
    reference = resident + 2 * max(modules.values(), default=0) + activations
    if calibrate:
        export = max(export, BASE_BYTES + reference)
    validate_bytes = 0
    if validate:
        # memvln_export.validate runs in phases that never overlap: the reference (above), then
        # the vision graph in its own session, then the decoder (+ lm_head) with the mapped
        # embedding table. The largest phase is the peak.
        per = _PER_BYTE[precision]
        vision = sum(
            _numel(i.shape) for n, i in ckpt.tensors.items() if n.startswith("model.visual.")
        )
        vocab = tc["vocab_size"] * tc["hidden_size"]
        text = (
            sum(
                _numel(i.shape)
                for n, i in ckpt.tensors.items()
                if not n.startswith("model.visual.") and n != "lm_head.weight"
            )
            - vocab
        )  # the embedding table is mapped, not a session weight
        decoder = SESSION_FACTOR * per * (text + (vocab if text_head else 0)) + per * vocab
        onnx_phase = max(SESSION_FACTOR * per * vision, decoder) + activations
        validate_bytes = int(BASE_BYTES + max(reference, onnx_phase))
    return ExportBudget(largest, export, validate_bytes, available)


def bundle_bytes(
    ckpt: Checkpoint, precision: str, text_head: bool, vision_per_byte: float | None = None
) -> int:
    """About what the bundle takes on disk: every weight at the precision's stored width (a
    tied or skipped head not counted twice; int8/int4 embeddings are int8 rows).
    `vision_per_byte`: the vision tower's matrices at this width instead (a per-token int8
    vision graph: 1, twice that with its mean correction's error matrices)."""
    per = _PER_BYTE[precision]
    total = 0
    for name, info in ckpt.tensors.items():
        if name == "lm_head.weight" and not text_head:
            continue
        width = min(per, 1.0) if name.endswith("embed_tokens.weight") else per
        if vision_per_byte is not None and name.startswith("model.visual.") and len(info.shape) > 1:
            width = vision_per_byte
        total += int(width * _numel(info.shape))
    return total


def available_memory() -> int | None:
    """MemAvailable from /proc/meminfo (None where there is no such file)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def check(budget: ExportBudget) -> None:
    """Raise MemVLNError (one line) when the budget exceeds the memory available now."""
    if budget.available_bytes is None or budget.needed_bytes <= budget.available_bytes:
        return
    gib = 2**30
    phase = "validation" if budget.validate_bytes >= budget.export_bytes else "tracing"
    hint = (
        "; --validation-frames 1,1,2 shortens the validation episode, --no-validate skips it"
        if phase == "validation"
        else ""
    )
    raise MemVLNError(
        f"this export needs about {budget.needed_bytes / gib:.1f} GiB ({phase} is the peak) and "
        f"{budget.available_bytes / gib:.1f} GiB is available; expected a machine with more free "
        f"memory{hint}"
    )

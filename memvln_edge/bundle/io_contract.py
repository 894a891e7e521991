"""The graph I/O contract: the names, shapes and dtypes each graph kind takes and returns
(graph_io, which memvln-export declares and the loader checks), and the check that a live
onnxruntime session has that I/O (session_io_problem)."""

from __future__ import annotations

import re
from typing import Any

from memvln_edge.bundle.schema import NUM_ACTIONS, ModelDims, TensorSpec
from memvln_edge.errors import BundleError


def past_names(layer: int) -> tuple[str, str]:
    return f"past_key_values.{layer}.key", f"past_key_values.{layer}.value"


def present_names(layer: int) -> tuple[str, str]:
    return f"present.{layer}.key", f"present.{layer}.value"


_KV_NAME = re.compile(r"(past_key_values|present)\.(\d+)\.(key|value)")


def graph_io(
    kind: str, d: ModelDims, last_kv_in_place: bool = False
) -> tuple[tuple[TensorSpec, ...], tuple[TensorSpec, ...]]:
    """The I/O contract of a graph kind: (inputs, outputs) with names, shapes (a string is a
    symbolic dim) and dtypes. memvln-export declares exactly these; the loader checks them.

    ``last_kv_in_place``: a decoder whose last layer is in-place (optimizer.last_layer_attention
    "in-place"): that layer's past may be a longer buffer ("capacity", of which the first
    attention_mask width - seq positions are valid) and its present is the new tokens' KV only
    ("seq"); the names, ranks and static sizes are the same."""
    h, f32 = d.hidden_size, "float32"
    if kind == "vision":
        vhd = d.vision_positions.head_dim
        return (
            TensorSpec("pixel_values", ("frames", "patches", d.patch_dim), f32),
            TensorSpec("pos_idx", ("patches", 4), "int64"),
            TensorSpec("pos_wts", ("patches", 4), f32),
            TensorSpec("rotary_cos", (1, "patches", vhd), f32),
            TensorSpec("rotary_sin", (1, "patches", vhd), f32),
        ), (
            TensorSpec("image_embeds", ("frames", "tokens", h), f32),
            TensorSpec("deepstack_embeds", ("frames", d.num_deepstack, "tokens", h), f32),
        )
    if kind == "lm_head":
        return (TensorSpec("last_hidden_state", ("batch", h), f32),), (
            TensorSpec("logits", ("batch", d.vocab_size), f32),
        )
    kv = ("batch", d.num_kv_heads, "past", d.head_dim)
    ins = [
        TensorSpec("inputs_embeds", ("batch", "seq", h), f32),
        TensorSpec("position_ids", (3, "batch", "seq"), "int64"),
        TensorSpec("attention_mask", ("batch", "total"), "int64"),
        TensorSpec("visual_mask", ("batch", "seq"), "bool"),
        TensorSpec("deepstack_embeds", (d.num_deepstack, "visual", h), f32),
    ]
    outs = [
        TensorSpec("action_logits", ("batch", NUM_ACTIONS), f32),
        TensorSpec("last_hidden_state", ("batch", h), f32),
    ]
    for i in range(d.num_layers):
        past, total = (
            ("capacity", "seq") if last_kv_in_place and i == d.num_layers - 1 else ("past", "total")
        )
        ins += [TensorSpec(n, (*kv[:2], past, kv[3]), f32) for n in past_names(i)]
        outs += [TensorSpec(n, (*kv[:2], total, kv[3]), f32) for n in present_names(i)]
    return tuple(ins), tuple(outs)


class SessionIOError(BundleError):
    """A live session's I/O differs from the manifest's (Bundle.check_session_io)."""


def session_io_problem(session: Any, graph: Any) -> str | None:
    """None, or why an onnxruntime session's I/O differs from `graph`'s (a GraphEntry, or the
    export's TracedGraph: `file`, `inputs`, `outputs`): names in order, ranks, static sizes,
    dynamic axes. The runtime's load check and the export's parity report both use it."""
    for label, have, want in (
        ("inputs", session.get_inputs(), graph.inputs),
        ("outputs", session.get_outputs(), graph.outputs),
    ):
        names = [v.name for v in have]
        if names != [t.name for t in want]:
            return f"{graph.file} {label} {names[:4]} differ from {[t.name for t in want][:4]}"
        for v, spec in zip(have, want, strict=True):
            if len(v.shape) != len(spec.shape):
                return f"{graph.file} {v.name} has rank {len(v.shape)}; expected {len(spec.shape)}"
            for axis, (got, dim) in enumerate(zip(v.shape, spec.shape, strict=True)):
                if isinstance(dim, str) and not isinstance(got, str):
                    return f"{graph.file} {v.name} axis {axis} is static {got}; expected dynamic {dim!r}"
                if isinstance(dim, int) and got != dim:
                    return f"{graph.file} {v.name} axis {axis} is {got}; expected {dim}"
    return None

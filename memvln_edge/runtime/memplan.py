"""The runtime memory plan: what a bundle will hold resident on a device, before anything runs.

    weights      every graph's bytes as onnxruntime holds them: the file (and external data),
                 times a per-method factor for the kernels' prepacked copies (WEIGHT_FACTOR)
    embeddings   memory-mapped: only the rows a step reads become resident (reported, not summed)
    kv_cache     past + present KV of every layer at the pyramid's longest sequence, float32 (the
                 decoder's I/O type), twice: a step holds its past inputs and its present outputs
    activations  the largest single call: a decoder prefill of the step's new tokens (the profile's
                 chunk, or the whole sequence) through one layer (MLP and attention scores), or a
                 tier's batch through one vision block, whichever is larger
    arena        onnxruntime's CPU arena keeps the activation peak (ARENA_FACTOR over it)
    base         the interpreter, numpy, onnxruntime and the tokenizer (BASE_MB)

The same function plans a hypothetical bundle of a released Qwen3-VL size (memvln_edge.sizes) so
`memvln-edge info` can say, per profile, which sizes and precisions fit. The factors were fitted
to measured peak RSS on the CPU provider (docs/results.md, "Memory plan against measured RSS").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from memvln_edge.sizes import parameter_counts

BASE_MB = 300.0
ARENA_FACTOR = 2.0
# Resident bytes per byte on disk, by quantisation method, on the CPU provider.
WEIGHT_FACTOR = {
    "none": 1.0,
    "fp16": 1.0,
    # fitted: 2B full int8 bundle 5,594 MB measured (plan +5%), the 2B cut to 4/6 layers 2,455 MB
    # (plan -15%); docs/results.md, "Runtime at real size"
    "dynamic_int8": 1.5,
    "static_int8_qdq": 2.0,
    # measured: on the 2B cut to 4/6 layers a run's peak RSS was 139 MB above the smooth
    # (dynamic_int8) bundle's for 323 MB of graph files, i.e. about 1.93x (docs/results.md)
    "per_token_int8": 2.0,
    "matmul_nbits": 2.0,  # prepacked blocks; 2B full int4 bundle 4,690 MB measured (plan +12%)
}
# Stored bytes per parameter of a hypothetical bundle, by precision (int4: 4 bits + one fp32
# scale per 32-weight block).
BYTES_PER_PARAM = {"fp32": 4.0, "fp16": 2.0, "int8": 1.0, "int4": 0.625}
METHOD_OF = {"fp32": "none", "fp16": "fp16", "int8": "dynamic_int8", "int4": "matmul_nbits"}
EMBED_BYTES = {"fp32": 4.0, "fp16": 2.0, "int8": 1.0, "int4": 1.0}


@dataclass(frozen=True)
class Shapes:
    """What the plan needs of a model (a bundle's dims, or a released config)."""

    hidden: int
    intermediate: int
    layers: int
    heads: int
    kv_heads: int
    head_dim: int
    vocab: int
    vision_hidden: int
    vision_heads: int
    patch: int
    merge: int


def sequence_tokens(pyramid, patch: int, merge: int, prompt_tokens: int = 128) -> int:
    """Visual tokens of a full pyramid, two delimiters a frame, and the prompt text."""
    factor = patch * merge
    visual = sum(
        c * (r // factor) ** 2 for c, r in zip(pyramid.counts, pyramid.resolutions, strict=True)
    )
    return visual + 2 * sum(pyramid.counts) + prompt_tokens


def plan(
    shapes: Shapes,
    weights_mb: dict[str, float],
    embeddings_mb: float,
    pyramid,
    decoder_chunk: int = 0,
) -> dict[str, Any]:
    """The plan in MiB. `weights_mb`: graph name -> resident MiB (already factored)."""
    s = shapes
    total_tokens = sequence_tokens(pyramid, s.patch, s.merge)
    kv = 2 * 2 * s.layers * s.kv_heads * s.head_dim * total_tokens * 4
    new = min(decoder_chunk, total_tokens) if decoder_chunk else total_tokens
    decoder_act = 4 * (
        new * s.intermediate * 3  # gate, up, their product
        + s.heads * new * total_tokens  # attention scores of the call
        + new * s.hidden * 8  # residual, norms, q/k/v/o
    )
    vision_act = 0
    for count, res in zip(pyramid.counts, pyramid.resolutions, strict=True):
        patches = (res // s.patch) ** 2
        vision_act = max(
            vision_act,
            4 * count * (s.vision_heads * patches * patches + patches * s.vision_hidden * 8),
        )
    act = max(decoder_act, vision_act)
    mib = 2**20
    weights = sum(weights_mb.values())
    parts = {
        "weights": weights,
        "kv_cache": kv / mib,
        "activations": act / mib,
        "arena": (ARENA_FACTOR - 1.0) * act / mib,
        "base": BASE_MB,
    }
    return {
        "sequence_tokens": total_tokens,
        "decoder_tokens_per_call": new,
        "weights_per_graph_mb": {k: round(v, 1) for k, v in weights_mb.items()},
        "embeddings_mapped_mb": round(embeddings_mb, 1),
        **{f"{k}_mb": round(v, 1) for k, v in parts.items()},
        "total_mb": round(sum(parts.values()), 1),
    }


def bundle_shapes(bundle) -> Shapes:
    d = bundle.dims
    return Shapes(
        hidden=d.hidden_size,
        intermediate=getattr(d, "intermediate_size", None) or 3 * d.hidden_size,
        layers=d.num_layers,
        heads=d.num_heads,
        kv_heads=d.num_kv_heads,
        head_dim=d.head_dim,
        vocab=d.vocab_size,
        vision_hidden=getattr(d, "vision_hidden_size", None) or d.hidden_size // 2,
        vision_heads=getattr(d, "vision_num_heads", None) or 16,
        patch=d.patch_size,
        merge=d.merge_size,
    )


def bundle_weights_mb(bundle) -> dict[str, float]:
    """Resident MiB per graph: its file and external data, times its method's WEIGHT_FACTOR."""
    out: dict[str, float] = {}
    for name, g in bundle.manifest.graphs.items():
        if name == "lm_head":
            continue  # loaded only for the text-action baseline
        files = [g.file] + [f.file for f in g.external_data]
        size = sum((bundle.root / f).stat().st_size for f in files if (bundle.root / f).is_file())
        out[name] = size / 2**20 * WEIGHT_FACTOR.get(g.quantisation.method, 2.0)
    return out


def size_plan(config: dict[str, Any], precision: str, pyramid, decoder_chunk: int = 0) -> dict:
    """The plan of a hypothetical bundle of a released config (memvln_edge.sizes.RELEASED)."""
    tc, vc = config["text_config"], config["vision_config"]
    counts = parameter_counts(config)
    factor = WEIGHT_FACTOR[METHOD_OF[precision]] * BYTES_PER_PARAM[precision] / 2**20
    weights = {
        "decoder": counts["decoder"] * factor,
        "vision": counts["vision"] * factor,  # one session for every tier resolution
    }
    shapes = Shapes(
        hidden=tc["hidden_size"],
        intermediate=tc["intermediate_size"],
        layers=tc["num_hidden_layers"],
        heads=tc["num_attention_heads"],
        kv_heads=tc["num_key_value_heads"],
        head_dim=tc["head_dim"],
        vocab=tc["vocab_size"],
        vision_hidden=vc["hidden_size"],
        vision_heads=vc["num_heads"],
        patch=vc["patch_size"],
        merge=vc["spatial_merge_size"],
    )
    embed = tc["vocab_size"] * tc["hidden_size"] * EMBED_BYTES[precision] / 2**20
    return plan(shapes, weights, embed, pyramid, decoder_chunk)

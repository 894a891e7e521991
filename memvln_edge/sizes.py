"""The released Qwen3-VL-Instruct sizes MemVLN is fine-tuned from, as data (no torch).

`RELEASED` holds Qwen/Qwen3-VL-{2B,4B,8B}-Instruct's config.json values as released
(transformers 4.57 format); `parameter_counts` counts a config's decoder, vision and embedding
parameters from the checkpoint contract's own tensor list. The export side writes random
checkpoints of these geometries (memvln_export.geometries); the runtime's memory plan uses them
to say which sizes fit a device (memvln_edge.runtime.memplan).
"""

from __future__ import annotations

import math
from typing import Any

from memvln_edge.checkpoint import expected_tensors


def _released(
    hidden: int,
    mlp: int,
    layers: int,
    heads: int,
    tied: bool,
    v_depth: int,
    v_hidden: int,
    v_mlp: int,
    deepstack: list[int],
) -> dict[str, Any]:
    text = {
        "attention_bias": False,
        "attention_dropout": 0.0,
        "bos_token_id": 151643,
        "dtype": "bfloat16",
        "eos_token_id": 151645,
        "head_dim": 128,
        "hidden_act": "silu",
        "hidden_size": hidden,
        "initializer_range": 0.02,
        "intermediate_size": mlp,
        "max_position_embeddings": 262144,
        "model_type": "qwen3_vl_text",
        "num_attention_heads": heads,
        "num_hidden_layers": layers,
        "num_key_value_heads": 8,
        "rms_norm_eps": 1e-06,
        "rope_scaling": {
            "mrope_interleaved": True,
            "mrope_section": [24, 20, 20],
            "rope_type": "default",
        },
        "rope_theta": 5000000,
        "use_cache": True,
        "vocab_size": 151936,
    }
    if tied:  # the 8B's released text_config has no such key (and is untied)
        text["tie_word_embeddings"] = True
    return {
        "architectures": ["Qwen3VLForConditionalGeneration"],
        "image_token_id": 151655,
        "model_type": "qwen3_vl",
        "text_config": text,
        "tie_word_embeddings": tied,
        "video_token_id": 151656,
        "vision_config": {
            "deepstack_visual_indexes": deepstack,
            "depth": v_depth,
            "hidden_act": "gelu_pytorch_tanh",
            "hidden_size": v_hidden,
            "in_channels": 3,
            "initializer_range": 0.02,
            "intermediate_size": v_mlp,
            "model_type": "qwen3_vl",
            "num_heads": 16,
            "num_position_embeddings": 2304,
            "out_hidden_size": hidden,
            "patch_size": 16,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
        },
        "vision_end_token_id": 151653,
        "vision_start_token_id": 151652,
    }


# Qwen/Qwen3-VL-{2B,4B,8B}-Instruct config.json as released (docs/checkpoint.md names the sources).
RELEASED: dict[str, dict[str, Any]] = {
    "2b": _released(2048, 6144, 28, 16, True, 24, 1024, 4096, [5, 11, 17]),
    "4b": _released(2560, 9728, 36, 32, True, 24, 1024, 4096, [5, 11, 17]),
    "8b": _released(4096, 12288, 36, 32, False, 27, 1152, 4304, [8, 16, 24]),
}


def parameter_counts(config: dict[str, Any]) -> dict[str, int]:
    """{"decoder": text layers + final norm, "vision": the vision tower, "embeddings": the text
    table, "lm_head": an untied head (0 when tied)} for a Qwen3-VL config."""
    counts = {"decoder": 0, "vision": 0, "embeddings": 0, "lm_head": 0}
    tied = bool(
        config.get("tie_word_embeddings", config["text_config"].get("tie_word_embeddings", False))
    )
    for name, shape in expected_tensors(config).items():
        n = math.prod(shape)
        if name == "lm_head.weight":
            counts["lm_head"] += 0 if tied else n
        elif name.endswith("embed_tokens.weight"):
            counts["embeddings"] += n
        elif name.startswith("model.visual."):
            counts["vision"] += n
        else:
            counts["decoder"] += n
    return counts

"""What config.json says about the Qwen3-VL model: the keys it must have, and the name and
shape of every tensor it implies (transformers' Qwen3VLForConditionalGeneration), checked
against the shards' headers."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from memvln_edge.checkpoint.jsonfile import _is_int
from memvln_edge.checkpoint.shards import INDEX_FILE, TensorInfo
from memvln_edge.errors import CheckpointError

MODEL_TYPE = "qwen3_vl"
FLOAT_DTYPES = frozenset(
    {"F64", "F32", "F16", "BF16", "F8_E4M3", "F8_E4M3FNUZ", "F8_E5M2", "F8_E5M2FNUZ"}
)
TEXT_PREFIX = "model.language_model."
VISION_PREFIX = "model.visual."
LM_HEAD = "lm_head.weight"
# Keys that fix a tensor shape must be written out: where transformers' default and the
# exporter's differ (head_dim, num_key_value_heads), guessing would make them disagree.
REQUIRED_INTS = {
    "text_config": (
        "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
        "num_key_value_heads", "head_dim", "vocab_size",
    ),
    "vision_config": (
        "hidden_size", "intermediate_size", "depth", "patch_size", "spatial_merge_size",
        "out_hidden_size",
    ),
}  # fmt: skip
# Optional keys whose default transformers and the exporter share.
DEFAULT_VISION_INTS = {"temporal_patch_size": 2, "in_channels": 3, "num_position_embeddings": 2304}
DEFAULT_DEEPSTACK = (8, 16, 24)


def _check_config(path: Path, config: Any) -> None:
    if not isinstance(config, dict):
        raise CheckpointError(f"{path}: top level is not an object; expected a JSON object")
    if config.get("model_type") != MODEL_TYPE:
        raise CheckpointError(
            f"{path}: model_type = {config.get('model_type')!r}; expected {MODEL_TYPE!r}"
        )
    for sub, keys in REQUIRED_INTS.items():
        block = config.get(sub)
        if not isinstance(block, dict):
            raise CheckpointError(f"{path}: {sub} is missing; expected an object")
        for key in keys:
            if not _is_int(block.get(key)) or block[key] <= 0:
                raise CheckpointError(
                    f"{path}: {sub}.{key} = {block.get(key)!r}; expected a positive integer"
                )
    vc, tc = config["vision_config"], config["text_config"]
    for key in DEFAULT_VISION_INTS:
        if key in vc and (not _is_int(vc[key]) or vc[key] <= 0):
            raise CheckpointError(
                f"{path}: vision_config.{key} = {vc[key]!r}; expected a positive integer"
            )
    if tc["num_attention_heads"] % tc["num_key_value_heads"]:
        raise CheckpointError(
            f"{path}: text_config.num_key_value_heads = {tc['num_key_value_heads']}; expected a "
            f"divisor of num_attention_heads = {tc['num_attention_heads']}"
        )
    if vc["out_hidden_size"] != tc["hidden_size"]:
        raise CheckpointError(
            f"{path}: vision_config.out_hidden_size = {vc['out_hidden_size']}; expected "
            f"text_config.hidden_size = {tc['hidden_size']} (the merger feeds the text model)"
        )
    deepstack = vc.get("deepstack_visual_indexes", list(DEFAULT_DEEPSTACK))
    if (
        not isinstance(deepstack, list)
        or not all(_is_int(i) and 0 <= i < vc["depth"] for i in deepstack)
        or len(set(deepstack)) != len(deepstack)
    ):
        raise CheckpointError(
            f"{path}: vision_config.deepstack_visual_indexes = {deepstack!r}; expected distinct "
            f"block indexes in 0..{vc['depth'] - 1}"
        )
    if not isinstance(tc.get("attention_bias", False), bool):
        raise CheckpointError(
            f"{path}: text_config.attention_bias = {tc['attention_bias']!r}; expected true or false"
        )
    tie_word_embeddings(path, config)
    for key in ("image_token_id", "video_token_id", "vision_start_token_id", "vision_end_token_id"):
        if not isinstance(config.get(key), int):
            raise CheckpointError(
                f"{path}: {key} = {config.get(key)!r}; expected an integer token id"
            )


def tie_word_embeddings(path: Path, config: dict[str, Any]) -> bool:
    """config.json's tie_word_embeddings: the top-level key (what transformers 5 reads), else
    text_config's (what transformers 4 read); both present must agree."""
    values = {
        where: block["tie_word_embeddings"]
        for where, block in (
            ("tie_word_embeddings", config),
            ("text_config.tie_word_embeddings", config["text_config"]),
        )
        if "tie_word_embeddings" in block
    }
    for where, value in values.items():
        if not isinstance(value, bool):
            raise CheckpointError(f"{path}: {where} = {value!r}; expected true or false")
    if len(set(values.values())) > 1:
        raise CheckpointError(
            f"{path}: tie_word_embeddings = {config['tie_word_embeddings']} but "
            f"text_config.tie_word_embeddings = {config['text_config']['tie_word_embeddings']}; "
            "expected them to agree"
        )
    return next(iter(values.values()), False)


def expected_tensors(config: dict[str, Any]) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every tensor transformers' Qwen3VLForConditionalGeneration loads for this
    config.json (modeling_qwen3_vl.py), lm_head.weight included although a tied checkpoint may
    omit it. export/modules.py reads the same names."""
    tc, vc = config["text_config"], config["vision_config"]
    hidden, inter, vocab = tc["hidden_size"], tc["intermediate_size"], tc["vocab_size"]
    head_dim, q_dim = tc["head_dim"], tc["num_attention_heads"] * tc["head_dim"]
    kv_dim = tc["num_key_value_heads"] * head_dim
    bias = tc.get("attention_bias", False)
    t = TEXT_PREFIX
    shapes: dict[str, tuple[int, ...]] = {
        t + "embed_tokens.weight": (vocab, hidden),
        t + "norm.weight": (hidden,),
        LM_HEAD: (vocab, hidden),
    }
    for i in range(tc["num_hidden_layers"]):
        a, m = f"{t}layers.{i}.self_attn.", f"{t}layers.{i}.mlp."
        for proj, out_dim, in_dim in (
            ("q_proj", q_dim, hidden), ("k_proj", kv_dim, hidden),
            ("v_proj", kv_dim, hidden), ("o_proj", hidden, q_dim),
        ):  # fmt: skip
            shapes[f"{a}{proj}.weight"] = (out_dim, in_dim)
            if bias:
                shapes[f"{a}{proj}.bias"] = (out_dim,)
        shapes[a + "q_norm.weight"] = shapes[a + "k_norm.weight"] = (head_dim,)
        shapes[m + "gate_proj.weight"] = shapes[m + "up_proj.weight"] = (inter, hidden)
        shapes[m + "down_proj.weight"] = (hidden, inter)
        shapes[f"{t}layers.{i}.input_layernorm.weight"] = (hidden,)
        shapes[f"{t}layers.{i}.post_attention_layernorm.weight"] = (hidden,)
    shapes.update(_vision_shapes(vc))
    return shapes


def _vision_shapes(vc: dict[str, Any]) -> dict[str, tuple[int, ...]]:
    width, inter, patch = vc["hidden_size"], vc["intermediate_size"], vc["patch_size"]
    ints = {k: vc.get(k, default) for k, default in DEFAULT_VISION_INTS.items()}
    merged = width * vc["spatial_merge_size"] ** 2
    v = VISION_PREFIX

    def linear(prefix: str, out_dim: int, in_dim: int) -> dict[str, tuple[int, ...]]:
        return {prefix + ".weight": (out_dim, in_dim), prefix + ".bias": (out_dim,)}

    def norm(prefix: str, dim: int) -> dict[str, tuple[int, ...]]:
        return {prefix + ".weight": (dim,), prefix + ".bias": (dim,)}

    def merger(prefix: str, norm_dim: int) -> dict[str, tuple[int, ...]]:
        return {
            **norm(prefix + "norm", norm_dim),
            **linear(prefix + "linear_fc1", merged, merged),
            **linear(prefix + "linear_fc2", vc["out_hidden_size"], merged),
        }

    kernel = (ints["in_channels"], ints["temporal_patch_size"], patch, patch)
    shapes = {
        v + "patch_embed.proj.weight": (width, *kernel),
        v + "patch_embed.proj.bias": (width,),
        v + "pos_embed.weight": (ints["num_position_embeddings"], width),
        **merger(v + "merger.", width),
    }
    for i in range(vc["depth"]):
        b = f"{v}blocks.{i}."
        shapes.update(norm(b + "norm1", width))
        shapes.update(norm(b + "norm2", width))
        shapes.update(linear(b + "attn.qkv", 3 * width, width))
        shapes.update(linear(b + "attn.proj", width, width))
        shapes.update(linear(b + "mlp.linear_fc1", inter, width))
        shapes.update(linear(b + "mlp.linear_fc2", width, inter))
    for j in range(len(vc.get("deepstack_visual_indexes", DEFAULT_DEEPSTACK))):
        shapes.update(merger(f"{v}deepstack_merger_list.{j}.", merged))
    return shapes


def _check_tensors(
    root: Path, config: dict[str, Any], files: tuple[Path, ...], tensors: dict[str, TensorInfo]
) -> None:
    """Every tensor config.json implies is present (a tied lm_head may be absent), of that shape
    and floating point; no other tensor is present."""
    expected = expected_tensors(config)
    tied = tie_word_embeddings(root / "config.json", config)
    index = root / INDEX_FILE
    source = index if index.is_file() else files[0]
    for name, shape in expected.items():
        info = tensors.get(name)
        if info is None:
            if name == LM_HEAD and tied:
                continue
            hint = " (config.json has tie_word_embeddings false)" if name == LM_HEAD else ""
            raise CheckpointError(
                f"{source}: tensor {name!r} is missing{hint}; expected every tensor of the "
                "Qwen3-VL model config.json describes (incomplete checkpoint?)"
            )
        if info.shape != shape:
            raise CheckpointError(
                f"{info.shard}: tensor {name!r} has shape {list(info.shape)}; "
                f"expected {list(shape)} from config.json"
            )
        if info.dtype not in FLOAT_DTYPES:
            raise CheckpointError(
                f"{info.shard}: tensor {name!r} has dtype {info.dtype}; "
                f"expected a floating-point dtype ({', '.join(sorted(FLOAT_DTYPES))})"
            )
    for name, info in tensors.items():
        if name not in expected:
            raise CheckpointError(
                f"{info.shard}: tensor {name!r} is not part of the Qwen3-VL model config.json "
                "describes; expected only its tensors (more layers than num_hidden_layers or "
                "depth, or biases with attention_bias false?)"
            )

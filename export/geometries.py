"""Random MemVLN checkpoints with the released Qwen3-VL-2B/4B/8B-Instruct geometries, written shard
by shard (never the whole model in memory), for the real-size benchmarks and cut-down tests.

The config values are those of the released config.json files (Qwen/Qwen3-VL-{2B,4B,8B}-Instruct,
transformers 4.57 format: `rope_theta` and `rope_scaling` with `mrope_section` [24, 20, 20] and
`mrope_interleaved`), with the same token ids: <|endoftext|> 151643, <|vision_start|> 151652,
<|vision_end|> 151653, <|image_pad|> 151655, <|video_pad|> 151656, a 151,936-row vocabulary. The
tokenizer is this project's small BPE, padded with unreachable filler entries so that Qwen's
special tokens get their released ids; the ten action tokens follow them (151657..151666).

Two ways to draw the weights (`init`):

- "normal" (default): bf16, N(0, 0.02) for matrices (the configs' initializer_range), ones for
  norm scales, zeros for biases; tensor names and shapes are transformers' own (read from a model
  built on the meta device, so nothing is allocated), written shard by shard.
- "transformers": the model is built by transformers itself (`Qwen3VLForConditionalGeneration`
  with the library's own `_init_weights`, in bf16) and written with `save_pretrained`, as a user's
  checkpoint is made; the ten action rows of the tied embedding are then scaled by
  ACTION_ROW_SCALE so the decision is not near-uniform. The whole model is in memory once (bf16:
  2 bytes a parameter).

`--text-layers` / `--vision-layers` cut the depth (DeepStack indexes past the cut are dropped) for
tests that must stay fast.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

from memvln_edge.errors import MemVLNError
from memvln_edge.sizes import RELEASED
from memvln_edge.spec import DEFAULT_ACTION_TOKENS, PyramidConfig
from memvln_export.tiny import checkpoint_dir, instruction_corpus, write_json, write_side_files

_SPECIAL_IDS = {
    "<|endoftext|>": 151643,
    "<|im_start|>": 151644,
    "<|im_end|>": 151645,
    "<|object_ref_start|>": 151646,
    "<|object_ref_end|>": 151647,
    "<|box_start|>": 151648,
    "<|box_end|>": 151649,
    "<|quad_start|>": 151650,
    "<|quad_end|>": 151651,
    "<|vision_start|>": 151652,
    "<|vision_end|>": 151653,
    "<|vision_pad|>": 151654,
    "<|image_pad|>": 151655,
    "<|video_pad|>": 151656,
}
FIRST_SPECIAL_ID = 151643
INITS = ("normal", "transformers")
# --init transformers: the action rows of the (tied) embedding are multiplied by this, so the ten
# logits spread (N(0, 0.02) rows against a unit-RMS hidden state give logits of std 0.9).
ACTION_ROW_SCALE = 8.0


# The paper's pyramid: 4/8/32 frames at 512/256/128.
PAPER_PYRAMID = PyramidConfig(counts=(4, 8, 32), resolutions=(512, 256, 128))
DEFAULT_SHARD_BYTES = 2_000_000_000


def real_config(
    size: str, text_layers: int | None = None, vision_layers: int | None = None
) -> dict[str, Any]:
    """The released config of `size`, optionally cut to fewer text / vision layers."""
    if size not in RELEASED:
        raise MemVLNError(f"--size {size!r}; expected one of {', '.join(RELEASED)}")
    config = copy.deepcopy(RELEASED[size])
    tc, vc = config["text_config"], config["vision_config"]
    if text_layers is not None:
        if not 1 <= text_layers <= tc["num_hidden_layers"]:
            raise MemVLNError(
                f"--text-layers {text_layers}; expected 1..{tc['num_hidden_layers']} for {size}"
            )
        tc["num_hidden_layers"] = text_layers
    if vision_layers is not None:
        if not 1 <= vision_layers <= vc["depth"]:
            raise MemVLNError(
                f"--vision-layers {vision_layers}; expected 1..{vc['depth']} for {size}"
            )
        vc["depth"] = vision_layers
        kept = [i for i in vc["deepstack_visual_indexes"] if i < vision_layers]
        # At least one DeepStack level, so cut-down models still exercise the injection.
        vc["deepstack_visual_indexes"] = kept or [vision_layers - 1]
    return config


def tensor_shapes(config: dict[str, Any]) -> dict[str, tuple[int, ...]]:
    """Every tensor a transformers Qwen3-VL model of `config` saves, with its shape, in the order
    transformers lists them (built on the meta device: nothing is allocated)."""
    import torch
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    with torch.device("meta"):
        model = Qwen3VLForConditionalGeneration(Qwen3VLConfig(**config))
    shapes = {name: tuple(p.shape) for name, p in model.state_dict().items()}
    if config.get("tie_word_embeddings"):
        shapes.pop("lm_head.weight", None)
    return shapes


def _init(name: str, shape: tuple[int, ...], gen) -> Any:
    import torch

    leaf = name.rsplit(".", 2)
    if name.endswith(".bias"):
        return torch.zeros(shape, dtype=torch.bfloat16)
    if len(shape) == 1 and ("norm" in name or leaf[-2].startswith("norm")):
        return torch.ones(shape, dtype=torch.bfloat16)
    t = torch.empty(shape, dtype=torch.float32)
    t.normal_(0.0, 0.02, generator=gen)
    return t.to(torch.bfloat16)


def real_tokenizer(seed: int) -> Any:
    """The project's BPE padded to Qwen's special-token ids, plus the ten action tokens."""
    from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers, trainers

    base = Tokenizer(models.BPE())
    base.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    trainer = trainers.BpeTrainer(
        vocab_size=4000, initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False
    )
    base.train_from_iterator(instruction_corpus(seed), trainer=trainer)
    data = json.loads(base.to_str())
    vocab: dict[str, int] = data["model"]["vocab"]
    merges = [
        tuple(m.split(" ")) if isinstance(m, str) else tuple(m) for m in data["model"]["merges"]
    ]
    # Filler entries no merge can produce ("\n" never survives the byte-level pre-tokenizer as a
    # literal), so the encodings of real text are unchanged.
    for i in range(len(vocab), FIRST_SPECIAL_ID):
        vocab[f"\n<filler{i}>"] = i
    tok = Tokenizer(models.BPE(vocab=vocab, merges=merges))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    for text, want in _SPECIAL_IDS.items():
        tok.add_special_tokens([AddedToken(text, special=True, normalized=False)])
        if tok.token_to_id(text) != want:  # a bug here, not user input
            raise RuntimeError(f"{text} got id {tok.token_to_id(text)}, expected {want}")
    tok.add_special_tokens(
        [AddedToken(t, special=True, normalized=False) for t in DEFAULT_ACTION_TOKENS]
    )
    return tok


def make_real_checkpoint(
    out: str | Path,
    size: str,
    text_layers: int | None = None,
    vision_layers: int | None = None,
    seed: int = 0,
    shard_bytes: int = DEFAULT_SHARD_BYTES,
    overwrite: bool = False,
    pyramid: PyramidConfig = PAPER_PYRAMID,
    init: str = "normal",
) -> Path:
    """Write the checkpoint atomically (temp dir, then rename); with init "normal" one shard in
    memory at a time, with "transformers" the whole bf16 model (see the module docstring)."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise MemVLNError(f"{out}: already exists; expected a new path (or pass --overwrite)")
    if shard_bytes < 1:
        raise MemVLNError(f"--shard-size {shard_bytes}; expected a positive number of bytes")
    if init not in INITS:
        raise MemVLNError(f"--init {init!r}; expected one of {', '.join(INITS)}")
    config = real_config(size, text_layers, vision_layers)
    with checkpoint_dir(out) as tmp:
        if init == "transformers":
            _write_transformers_weights(tmp, config, seed, shard_bytes)
        else:
            _write_normal_weights(tmp, config, seed, shard_bytes)
        vc = config["vision_config"]
        write_side_files(
            tmp,
            real_tokenizer(seed),
            config["text_config"]["max_position_embeddings"],
            (vc["patch_size"], vc["spatial_merge_size"], vc["temporal_patch_size"]),
            65536,  # Qwen3-VL's released preprocessor_config.json
            16777216,
            pyramid,
        )
    return out


def _write_transformers_weights(tmp: Path, config: dict, seed: int, shard_bytes: int) -> None:
    """transformers' own initialisation and save_pretrained (bf16 shards, tied embeddings); the
    released config.json as written by this transformers version."""
    import torch
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    torch.manual_seed(seed)
    model = Qwen3VLForConditionalGeneration._from_config(
        Qwen3VLConfig(**config), dtype=torch.bfloat16
    )
    first = FIRST_SPECIAL_ID + len(_SPECIAL_IDS)  # the action tokens follow Qwen's specials
    with torch.no_grad():
        rows = model.get_input_embeddings().weight[first : first + len(DEFAULT_ACTION_TOKENS)]
        rows.mul_(ACTION_ROW_SCALE)
    model.save_pretrained(str(tmp), max_shard_size=shard_bytes)
    del model
    for f in tmp.iterdir():
        f.chmod(0o644)


def _write_normal_weights(tmp: Path, config: dict, seed: int, shard_bytes: int) -> None:
    import torch
    from safetensors.torch import save_file

    shapes = tensor_shapes(config)
    groups: list[list[str]] = [[]]
    size_of = {n: math.prod(s) * 2 for n, s in shapes.items()}
    for name in shapes:
        if groups[-1] and sum(size_of[n] for n in groups[-1]) + size_of[name] > shard_bytes:
            groups.append([])
        groups[-1].append(name)
    gen = torch.Generator().manual_seed(seed)
    weight_map: dict[str, str] = {}
    for k, names in enumerate(groups):
        file = f"model-{k + 1:05d}-of-{len(groups):05d}.safetensors"
        shard = {n: _init(n, shapes[n], gen) for n in names}
        save_file(shard, str(tmp / file), metadata={"format": "pt"})
        (tmp / file).chmod(0o644)
        del shard
        weight_map.update(dict.fromkeys(names, file))
    write_json(
        tmp / "model.safetensors.index.json",
        {"metadata": {"total_size": sum(size_of.values())}, "weight_map": weight_map},
    )
    write_json(tmp / "config.json", config)


def parse_bytes(text: str) -> int:
    """'200KB', '2GB', '1500000' -> bytes (decimal units, as transformers' max_shard_size)."""
    units = {"KB": 10**3, "MB": 10**6, "GB": 10**9, "B": 1}
    t = text.strip().upper()
    for unit, factor in units.items():
        if t.endswith(unit) and t[: -len(unit)].strip().replace(".", "", 1).isdigit():
            return int(float(t[: -len(unit)]) * factor)
    if t.isdigit():
        return int(t)
    raise MemVLNError(f"--shard-size {text!r}; expected bytes such as 2GB, 200MB or 1500000")


OUTLIER_CHANNELS = 4


def add_outliers(ckpt: str | Path, seed: int = 0, low: float = 20.0, high: float = 100.0) -> int:
    """Scale OUTLIER_CHANNELS channels of every text layer's RMSNorm weights (input and
    post-attention) by a factor in [low, high]: the few hidden channels that carry activations
    20-100x the rest in real LLMs (LLM.int8, SmoothQuant), which random weights lack and which
    per-tensor dynamic int8 handles worst. The same channels in every layer, as in real models.
    Rewrites the shards in place, one at a time; returns the number of tensors changed."""
    import torch
    from safetensors.torch import load_file, save_file

    root = Path(ckpt)
    config = json.loads((root / "config.json").read_text())
    hidden = config["text_config"]["hidden_size"]
    gen = torch.Generator().manual_seed(seed)
    channels = torch.randperm(hidden, generator=gen)[:OUTLIER_CHANNELS]
    factors = low + (high - low) * torch.rand(OUTLIER_CHANNELS, generator=gen)
    changed = 0
    for shard in sorted(root.glob("*.safetensors")):
        tensors = load_file(str(shard))
        hit = False
        for name, t in tensors.items():
            if name.startswith("model.language_model.layers.") and name.endswith(
                ("input_layernorm.weight", "post_attention_layernorm.weight")
            ):
                t[channels] = (t[channels].float() * factors).to(t.dtype)
                changed += 1
                hit = True
        if hit:
            save_file(tensors, str(shard), metadata={"format": "pt"})
        del tensors
    return changed

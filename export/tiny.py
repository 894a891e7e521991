"""Random MemVLN checkpoints in the contract's format, deterministic by seed.

Two sizes: "tiny" (tests: builds and runs in seconds) and "bench" (about 27M parameters with the
paper's token counts: 4/8/32 frames at 512/256/128, patch 16, merge 2; for timing). The tokenizer
is a small byte-level BPE trained with `tokenizers` on an instruction corpus generated here, plus
Qwen3-VL's special tokens and the ten action tokens.
"""

from __future__ import annotations

import contextlib
import json
import random
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from memvln_edge.errors import MemVLNError
from memvln_edge.spec import DEFAULT_ACTION_TOKENS, MemVLNSpec, PyramidConfig

QWEN_SPECIAL_TOKENS = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)


@dataclass(frozen=True)
class CheckpointSize:
    vision: dict[str, Any]
    text: dict[str, Any]
    pyramid: PyramidConfig
    bpe_vocab: int


def vision_config(**shape: Any) -> dict[str, Any]:
    """A Qwen3-VL vision_config: `shape` (depth, widths, heads, position table, DeepStack
    indexes) with the paper's patch 16, 2x2 merge and 2-frame temporal patch."""
    return {"patch_size": 16, "spatial_merge_size": 2, "temporal_patch_size": 2, **shape}


def text_config(rope_theta: float, mrope_section: list[int], **shape: Any) -> dict[str, Any]:
    """A Qwen3-VL text_config: `shape` with interleaved M-RoPE at `rope_theta`."""
    rope = {"rope_type": "default", "rope_theta": rope_theta, "mrope_section": mrope_section}
    return {**shape, "rope_parameters": {**rope, "mrope_interleaved": True}}


SIZES: dict[str, CheckpointSize] = {
    "tiny": CheckpointSize(
        vision=vision_config(
            depth=3,
            hidden_size=32,
            intermediate_size=64,
            num_heads=2,
            out_hidden_size=64,
            num_position_embeddings=64,
            deepstack_visual_indexes=[0, 1],
        ),
        text=text_config(
            500000.0,
            [4, 2, 2],
            hidden_size=64,
            intermediate_size=128,
            num_hidden_layers=3,
            num_attention_heads=4,
            num_key_value_heads=2,
            head_dim=16,
            max_position_embeddings=4096,
        ),
        pyramid=PyramidConfig(counts=(2, 2, 4), resolutions=(96, 64, 32)),
        bpe_vocab=600,
    ),
    "bench": CheckpointSize(
        vision=vision_config(
            depth=4,
            hidden_size=256,
            intermediate_size=1024,
            num_heads=4,
            out_hidden_size=512,
            num_position_embeddings=1024,
            deepstack_visual_indexes=[1, 2, 3],
        ),
        text=text_config(
            500000.0,
            [12, 10, 10],
            hidden_size=512,
            intermediate_size=1536,
            num_hidden_layers=6,
            num_attention_heads=8,
            num_key_value_heads=4,
            head_dim=64,
            max_position_embeddings=32768,
        ),
        pyramid=PyramidConfig(counts=(4, 8, 32), resolutions=(512, 256, 128)),
        bpe_vocab=4000,
    ),
}

COLOURS = ("red", "green", "blue", "yellow", "purple", "white", "orange", "grey")
OBJECTS = ("box", "ball", "key", "door", "chair", "table", "plant", "sofa")
PLACES = ("hallway", "corridor", "room", "kitchen", "bedroom", "stairs", "doorway")
VERBS = ("go", "walk", "move", "head", "continue")


def instruction_corpus(seed: int, n: int = 3000) -> list[str]:
    """Navigation instructions and NaVILA-style text actions for training the BPE."""
    rng = random.Random(seed)
    lines = []
    for _ in range(n):
        c, o, p, v = rng.choice(COLOURS), rng.choice(OBJECTS), rng.choice(PLACES), rng.choice(VERBS)
        lines.append(
            rng.choice(
                [
                    f"{v} down the {p} and stop at the {c} {o}.",
                    f"{v} to the {c} {o} and stop.",
                    f"turn {rng.choice(['left', 'right'])} at the {p}, then {v} to the {c} {o}.",
                    f"{v} past the {c} {o} into the {p} and wait there.",
                ]
            )
        )
        lines.append(
            rng.choice(
                [
                    "The next action is stop.",
                    f"The next action is move forward {rng.choice([25, 50, 75])} cm.",
                    f"The next action is turn {rng.choice(['left', 'right'])} {rng.choice([15, 30, 45])} degrees.",
                ]
            )
        )
    return lines


def train_tokenizer(seed: int, vocab_size: int, action_tokens: tuple[str, ...]) -> Any:
    from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=list(QWEN_SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(instruction_corpus(seed), trainer=trainer)
    tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in action_tokens])
    return tok


def make_checkpoint(
    out: str | Path,
    size: str = "tiny",
    seed: int = 0,
    shard_size: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a random MemVLN checkpoint to `out` (atomically: temp dir, then rename)."""
    import torch
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    if size not in SIZES:
        raise MemVLNError(
            f"checkpoint size {size!r} is unknown; expected one of {', '.join(SIZES)}"
        )
    out = Path(out)
    if out.exists() and not overwrite:
        raise MemVLNError(f"{out}: already exists; expected a new path (or pass --overwrite)")
    spec_size = SIZES[size]
    tokenizer = train_tokenizer(seed, spec_size.bpe_vocab, DEFAULT_ACTION_TOKENS)
    ids = {t: tokenizer.token_to_id(t) for t in QWEN_SPECIAL_TOKENS}
    vocab = -(-tokenizer.get_vocab_size() // 64) * 64
    config = Qwen3VLConfig(
        text_config=dict(spec_size.text, vocab_size=vocab, rms_norm_eps=1e-6, hidden_act="silu"),
        vision_config=dict(spec_size.vision, hidden_act="gelu_pytorch_tanh"),
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
        tie_word_embeddings=False,
    )
    torch.manual_seed(seed)
    model = Qwen3VLForConditionalGeneration(config).eval()

    with checkpoint_dir(out) as tmp:
        kwargs = {"max_shard_size": shard_size} if shard_size else {}
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()
        model.save_pretrained(tmp, **kwargs)
        v = spec_size.vision
        write_side_files(
            tmp,
            tokenizer,
            spec_size.text["max_position_embeddings"],
            (v["patch_size"], v["spatial_merge_size"], v["temporal_patch_size"]),
            (v["patch_size"] * v["spatial_merge_size"]) ** 2,
            1024 * 1024,
            spec_size.pyramid,
        )
    return out


@contextlib.contextmanager
def checkpoint_dir(out: Path):
    """A temp dir beside `out`, renamed to `out` (replacing it) on success, removed otherwise."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    tmp.chmod(0o755)
    try:
        yield tmp
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_side_files(
    tmp: Path,
    tokenizer: Any,
    max_length: int,
    patch_merge_temporal: tuple[int, int, int],
    shortest_edge: int,
    longest_edge: int,
    pyramid: PyramidConfig,
) -> None:
    """Everything of a checkpoint but its weights and config.json: the tokenizer files, the
    image processor's config (Qwen3-VL's 0.5 mean/std) and memvln.json."""
    patch, merge, temporal = patch_merge_temporal
    tokenizer.save(str(tmp / "tokenizer.json"))
    write_json(
        tmp / "tokenizer_config.json",
        {
            "tokenizer_class": "PreTrainedTokenizerFast",
            "model_max_length": max_length,
            "eos_token": "<|im_end|>",
            "pad_token": "<|endoftext|>",
        },
    )
    write_json(
        tmp / "preprocessor_config.json",
        {
            "image_processor_type": "Qwen2VLImageProcessor",
            "patch_size": patch,
            "merge_size": merge,
            "temporal_patch_size": temporal,
            "image_mean": [0.5, 0.5, 0.5],
            "image_std": [0.5, 0.5, 0.5],
            "size": {"shortest_edge": shortest_edge, "longest_edge": longest_edge},
        },
    )
    write_json(tmp / "memvln.json", MemVLNSpec(pyramid=pyramid).as_dict())


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")

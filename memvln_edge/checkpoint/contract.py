"""The Checkpoint and load_checkpoint: config.json (qwen3vl.py), the vision geometry,
memvln.json, the tokenizer, the special and action tokens, then the weights (shards.py)
against the tensors config.json implies (qwen3vl.py)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from memvln_edge.checkpoint.jsonfile import _read_json
from memvln_edge.checkpoint.qwen3vl import _check_config, _check_tensors, tie_word_embeddings
from memvln_edge.checkpoint.shards import TensorInfo, _read_weights
from memvln_edge.common import SpecialTokens, VisionGeometry, digest_files
from memvln_edge.errors import CheckpointError
from memvln_edge.spec import MemVLNSpec, parse_spec

TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json")
# Qwen3-VL's image processor defaults, used when preprocessor_config.json is absent.
DEFAULT_IMAGE_MEAN = (0.5, 0.5, 0.5)
DEFAULT_IMAGE_STD = (0.5, 0.5, 0.5)


@dataclass(frozen=True)
class Checkpoint:
    """A validated checkpoint. `tokenizer` is a tokenizers.Tokenizer; `tensors` maps every
    tensor name to where its bytes lie (no tensor data is loaded)."""

    path: Path
    config: dict[str, Any]
    spec: MemVLNSpec
    vision: VisionGeometry
    special: SpecialTokens
    action_token_ids: tuple[int, ...]
    weight_files: tuple[Path, ...]
    tensors: Mapping[str, TensorInfo]
    tokenizer: Any

    @property
    def tied_embeddings(self) -> bool:
        """Whether lm_head is the text embedding (config.json's tie_word_embeddings)."""
        return tie_word_embeddings(self.path / "config.json", self.config)

    @property
    def text_config(self) -> dict[str, Any]:
        return self.config["text_config"]

    @property
    def vision_config(self) -> dict[str, Any]:
        return self.config["vision_config"]

    def digest(self) -> str:
        """sha256 over config, memvln.json, tokenizer and weight files (names and bytes)."""
        names = ["config.json", "memvln.json", *TOKENIZER_FILES]
        files = [self.path / n for n in names] + list(self.weight_files)
        return digest_files(self.path, files)


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Load and validate a MemVLN checkpoint directory. Raises CheckpointError."""
    root = Path(path)
    if not root.is_dir():
        raise CheckpointError(f"{root}: not a directory; expected a MemVLN checkpoint directory")
    config = _read_json(root / "config.json", required=True)
    _check_config(root / "config.json", config)
    vision = _vision_geometry(root, config)
    spec = parse_spec(
        _read_json(root / "memvln.json", required=True), root / "memvln.json", vision.factor
    )
    tokenizer = _load_tokenizer(root)
    special = _special_tokens(root, config, tokenizer)
    action_ids = _action_token_ids(root, spec, tokenizer, special)
    vocab = config["text_config"]["vocab_size"]
    too_big = [i for i in action_ids if i >= vocab]
    if too_big:
        raise CheckpointError(
            f"{root / 'memvln.json'}: action_tokens ids {too_big} are outside the model's "
            f"vocabulary; expected ids < text_config.vocab_size = {vocab}"
        )
    weights, tensors = _read_weights(root)
    _check_tensors(root, config, weights, tensors)
    return Checkpoint(
        path=root,
        config=config,
        spec=spec,
        vision=vision,
        special=special,
        action_token_ids=action_ids,
        weight_files=weights,
        tensors=tensors,
        tokenizer=tokenizer,
    )


def _vision_geometry(root: Path, config: dict[str, Any]) -> VisionGeometry:
    vc = config["vision_config"]
    pre = _read_json(root / "preprocessor_config.json", required=False) or {}
    where = root / "preprocessor_config.json"
    mean, std = pre.get("image_mean", DEFAULT_IMAGE_MEAN), pre.get("image_std", DEFAULT_IMAGE_STD)

    def numbers(v: Any) -> bool:
        return (
            isinstance(v, (list, tuple))
            and len(v) == 3
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
            and all(math.isfinite(x) for x in v)
        )

    if not (numbers(mean) and numbers(std) and all(s > 0 for s in std)):
        raise CheckpointError(
            f"{where}: image_mean/image_std = {mean!r:.80}/{std!r:.80}; expected three finite "
            "numbers each, std > 0"
        )
    mean, std = tuple(mean), tuple(std)
    geometry = VisionGeometry(
        patch_size=vc["patch_size"],
        merge_size=vc["spatial_merge_size"],
        temporal_patch_size=vc.get("temporal_patch_size", 2),
        in_channels=vc.get("in_channels", 3),
        image_mean=mean,  # type: ignore[arg-type]
        image_std=std,  # type: ignore[arg-type]
    )
    for key, want in (
        ("patch_size", geometry.patch_size),
        ("merge_size", geometry.merge_size),
        ("temporal_patch_size", geometry.temporal_patch_size),
    ):
        if key in pre and pre[key] != want:
            raise CheckpointError(
                f"{where}: {key} = {pre[key]!r}; expected {want} as in config.json vision_config"
            )
    return geometry


def _load_tokenizer(root: Path) -> Any:
    from tokenizers import Tokenizer

    for name in TOKENIZER_FILES:
        if not (root / name).is_file():
            raise CheckpointError(
                f"{root / name}: file is missing; expected the tokenizer files {list(TOKENIZER_FILES)}"
            )
    _read_json(root / "tokenizer_config.json", required=True)
    try:
        return Tokenizer.from_file(str(root / "tokenizer.json"))
    except Exception as exc:  # tokenizers raises a bare Exception on malformed files
        raise CheckpointError(
            f"{root / 'tokenizer.json'}: cannot be loaded ({exc}); expected a tokenizers JSON file"
        ) from None


def _special_tokens(root: Path, config: dict[str, Any], tokenizer: Any) -> SpecialTokens:
    special = SpecialTokens(
        image=config["image_token_id"],
        video=config["video_token_id"],
        vision_start=config["vision_start_token_id"],
        vision_end=config["vision_end_token_id"],
    )
    for name, tid in vars(special).items():
        if tokenizer.id_to_token(tid) is None:
            raise CheckpointError(
                f"{root / 'config.json'}: {name} token id {tid} is not in tokenizer.json; "
                "expected config.json and the tokenizer to agree"
            )
    return special


def _action_token_ids(
    root: Path, spec: MemVLNSpec, tokenizer: Any, special: SpecialTokens
) -> tuple[int, ...]:
    ids = []
    reserved = set(vars(special).values())
    for i, token in enumerate(spec.action_tokens):
        encoded = tokenizer.encode(token, add_special_tokens=False).ids
        if len(encoded) != 1:
            raise CheckpointError(
                f"{root / 'memvln.json'}: action_tokens[{i}] = {token!r} encodes to {len(encoded)} "
                "tokens; expected exactly one token of the tokenizer"
            )
        if encoded[0] in reserved:
            raise CheckpointError(
                f"{root / 'memvln.json'}: action_tokens[{i}] = {token!r} is a vision special token; "
                "expected a token not used for images"
            )
        ids.append(encoded[0])
    if len(set(ids)) != len(ids):
        raise CheckpointError(
            f"{root / 'memvln.json'}: action_tokens map to duplicate token ids {ids}; expected 10 distinct ids"
        )
    return tuple(ids)

"""The MemVLN checkpoint contract: a Hugging Face Qwen3-VL directory plus memvln.json.

Loading reads only JSON, the tokenizer (with the `tokenizers` library) and the safetensors
headers; it imports neither torch nor transformers and never unpickles. Every violation raises
CheckpointError with one line naming the file, the field and what was expected
(docs/checkpoint.md lists them all).
"""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from memvln_edge.errors import CheckpointError
from memvln_edge.spec import MemVLNSpec, parse_spec

MODEL_TYPE = "qwen3_vl"
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json")
# Qwen3-VL's image processor defaults, used when preprocessor_config.json is absent.
DEFAULT_IMAGE_MEAN = (0.5, 0.5, 0.5)
DEFAULT_IMAGE_STD = (0.5, 0.5, 0.5)
MAX_SAFETENSORS_HEADER = 100 * 1024 * 1024


@dataclass(frozen=True)
class VisionGeometry:
    """What the host side needs to know about the vision tower to build its inputs."""

    patch_size: int
    merge_size: int
    temporal_patch_size: int
    in_channels: int
    image_mean: tuple[float, float, float]
    image_std: tuple[float, float, float]

    @property
    def factor(self) -> int:
        """Side lengths must be multiples of this (one merged token = factor x factor pixels)."""
        return self.patch_size * self.merge_size

    @property
    def patch_dim(self) -> int:
        return self.in_channels * self.temporal_patch_size * self.patch_size**2

    def tokens_per_frame(self, resolution: int) -> int:
        """Visual tokens of one square frame: (side / (patch * merge))^2."""
        return (resolution // self.factor) ** 2


@dataclass(frozen=True)
class SpecialTokens:
    image: int
    video: int
    vision_start: int
    vision_end: int


@dataclass(frozen=True)
class Checkpoint:
    """A validated checkpoint. `tokenizer` is a tokenizers.Tokenizer."""

    path: Path
    config: dict[str, Any]
    spec: MemVLNSpec
    vision: VisionGeometry
    special: SpecialTokens
    action_token_ids: tuple[int, ...]
    weight_files: tuple[Path, ...]
    tokenizer: Any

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


def digest_files(root: Path, files: list[Path]) -> str:
    h = hashlib.sha256()
    for f in sorted(files):
        h.update(str(f.relative_to(root)).encode() + b"\0")
        h.update(sha256_file(f).encode())
    return h.hexdigest()


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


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
    weights = _weight_files(root)
    return Checkpoint(root, config, spec, vision, special, action_ids, weights, tokenizer)


def _read_json(path: Path, required: bool) -> Any:
    if not path.is_file():
        if required:
            raise CheckpointError(
                f"{path}: file is missing; expected it in the checkpoint directory"
            )
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: invalid JSON ({exc}); expected a JSON object") from None


def _check_config(path: Path, config: Any) -> None:
    if not isinstance(config, dict):
        raise CheckpointError(f"{path}: top level is not an object; expected a JSON object")
    if config.get("model_type") != MODEL_TYPE:
        raise CheckpointError(
            f"{path}: model_type = {config.get('model_type')!r}; expected {MODEL_TYPE!r}"
        )
    for sub, keys in {
        "text_config": ("hidden_size", "num_hidden_layers", "num_attention_heads", "vocab_size"),
        "vision_config": ("hidden_size", "depth", "patch_size", "spatial_merge_size"),
    }.items():
        block = config.get(sub)
        if not isinstance(block, dict):
            raise CheckpointError(f"{path}: {sub} is missing; expected an object")
        for key in keys:
            if not isinstance(block.get(key), int) or block[key] <= 0:
                raise CheckpointError(
                    f"{path}: {sub}.{key} = {block.get(key)!r}; expected a positive integer"
                )
    for key in ("image_token_id", "video_token_id", "vision_start_token_id", "vision_end_token_id"):
        if not isinstance(config.get(key), int):
            raise CheckpointError(
                f"{path}: {key} = {config.get(key)!r}; expected an integer token id"
            )


def _vision_geometry(root: Path, config: dict[str, Any]) -> VisionGeometry:
    vc = config["vision_config"]
    pre = _read_json(root / "preprocessor_config.json", required=False) or {}
    where = root / "preprocessor_config.json"
    mean = tuple(pre.get("image_mean", DEFAULT_IMAGE_MEAN))
    std = tuple(pre.get("image_std", DEFAULT_IMAGE_STD))
    if len(mean) != 3 or len(std) != 3 or any(s <= 0 for s in std):
        raise CheckpointError(
            f"{where}: image_mean/image_std = {list(mean)}/{list(std)}; expected three numbers each, std > 0"
        )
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


def _weight_files(root: Path) -> tuple[Path, ...]:
    index = root / "model.safetensors.index.json"
    if index.is_file():
        data = _read_json(index, required=True)
        weight_map = data.get("weight_map") if isinstance(data, dict) else None
        if not isinstance(weight_map, dict) or not weight_map:
            raise CheckpointError(
                f"{index}: weight_map is missing; expected an object tensor -> shard file"
            )
        names = sorted(set(weight_map.values()))
        files = []
        for name in names:
            shard = (root / name).resolve()
            if root.resolve() not in shard.parents:
                raise CheckpointError(
                    f"{index}: shard {name!r} is outside the checkpoint; expected a file name in {root}"
                )
            files.append(root / name)
    elif (root / "model.safetensors").is_file():
        files = [root / "model.safetensors"]
    else:
        bins = sorted(p.name for p in root.glob("*.bin")) + sorted(
            p.name for p in root.glob("*.pt")
        )
        hint = f" (found {bins}: pickle formats are refused)" if bins else ""
        raise CheckpointError(
            f"{root}: no model.safetensors or model.safetensors.index.json{hint}; expected safetensors weights"
        )
    for f in files:
        read_safetensors_header(f)
    return tuple(files)


def read_safetensors_header(path: Path) -> dict[str, Any]:
    """The JSON header of a safetensors file (tensor name -> dtype, shape, offsets)."""
    if not path.is_file():
        raise CheckpointError(f"{path}: file is missing; expected a safetensors shard")
    size = path.stat().st_size
    with open(path, "rb") as fh:
        raw = fh.read(8)
        if len(raw) != 8:
            raise CheckpointError(f"{path}: truncated; expected a safetensors file")
        (n,) = struct.unpack("<Q", raw)
        if n > min(size - 8, MAX_SAFETENSORS_HEADER):
            raise CheckpointError(
                f"{path}: header length {n} is invalid; expected a safetensors file"
            )
        try:
            header = json.loads(fh.read(n))
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise CheckpointError(
                f"{path}: header is not JSON; expected a safetensors file"
            ) from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: header is not an object; expected a safetensors file")
    return header

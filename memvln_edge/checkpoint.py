"""The MemVLN checkpoint contract: a Hugging Face Qwen3-VL directory plus memvln.json.

Loading reads only JSON, the tokenizer (with the `tokenizers` library) and the safetensors
headers; it imports neither torch nor transformers and never unpickles. The headers are parsed
here with json + struct, before torch or the safetensors library sees a shard, and every tensor
Qwen3-VL's config.json implies is checked for presence, shape and layout in its file; tensor data
is never read. Every violation raises CheckpointError with one line naming the file, the field
(or tensor) and what was expected (docs/checkpoint.md lists them all).
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from collections.abc import Mapping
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
# The safetensors library refuses longer headers (MAX_HEADER_SIZE in its Rust source).
MAX_SAFETENSORS_HEADER = 100_000_000
# Bytes per element of every safetensors dtype that safetensors.torch can load.
SAFETENSORS_DTYPES = {
    "BOOL": 1, "U8": 1, "I8": 1, "F8_E4M3": 1, "F8_E4M3FNUZ": 1, "F8_E5M2": 1, "F8_E5M2FNUZ": 1,
    "I16": 2, "U16": 2, "F16": 2, "BF16": 2,
    "I32": 4, "U32": 4, "F32": 4,
    "I64": 8, "U64": 8, "F64": 8, "C64": 8,
}  # fmt: skip
FLOAT_DTYPES = frozenset(
    {"F64", "F32", "F16", "BF16", "F8_E4M3", "F8_E4M3FNUZ", "F8_E5M2", "F8_E5M2FNUZ"}
)
TEXT_PREFIX = "model.language_model."
VISION_PREFIX = "model.visual."
LM_HEAD = "lm_head.weight"


@dataclass(frozen=True)
class TensorInfo:
    """One tensor as its shard's header describes it. `start` and `end` are absolute byte offsets
    in `shard` (the header's data_offsets plus 8 + the header length), ready for a lazy reader."""

    shard: Path
    dtype: str
    shape: tuple[int, ...]
    start: int
    end: int

    @property
    def nbytes(self) -> int:
        return self.end - self.start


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


def _read_json(path: Path, required: bool) -> Any:
    if not path.is_file():
        if required:
            raise CheckpointError(
                f"{path}: file is missing; expected it in the checkpoint directory"
            )
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: invalid JSON ({exc}); expected a JSON object") from None
    except RecursionError:  # deeper than the json module's own limit (about 1000 levels)
        raise CheckpointError(f"{path}: nested too deeply; expected a JSON object") from None
    if not isinstance(data, dict):  # every checkpoint JSON file is an object
        raise CheckpointError(f"{path}: a JSON {type(data).__name__}; expected a JSON object")
    return data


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


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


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


# ------------------------------------------------------------------------------------ weights

INDEX_FILE = "model.safetensors.index.json"
SINGLE_FILE = "model.safetensors"


def _read_weights(root: Path) -> tuple[tuple[Path, ...], dict[str, TensorInfo]]:
    """The weight files and every tensor's header entry, index and shards cross-checked."""
    index = root / INDEX_FILE
    if index.is_file():
        weight_map = _read_index(root, index)
        files = [root / name for name in sorted(set(weight_map.values()))]
    elif (root / SINGLE_FILE).is_file():
        weight_map, files = None, [root / SINGLE_FILE]
    else:
        bins = sorted(p.name for p in root.glob("*.bin")) + sorted(
            p.name for p in root.glob("*.pt")
        )
        hint = f" (found {bins}: pickle formats are refused)" if bins else ""
        raise CheckpointError(
            f"{root}: no {SINGLE_FILE} or {INDEX_FILE}{hint}; expected safetensors weights"
        )
    tensors: dict[str, TensorInfo] = {}
    for f in files:
        for name, info in read_safetensors_header(f).items():
            if name in tensors:
                raise CheckpointError(
                    f"{f}: tensor {name!r} is also in {tensors[name].shard.name}; "
                    "expected each tensor in exactly one shard"
                )
            tensors[name] = info
    if weight_map is not None:
        _check_index(root, index, weight_map, tensors)
    return tuple(files), tensors


def _read_index(root: Path, index: Path) -> dict[str, str]:
    data = _read_json(index, required=True)
    weight_map = data.get("weight_map") if isinstance(data, dict) else None
    if not isinstance(weight_map, dict) or not weight_map:
        raise CheckpointError(
            f"{index}: weight_map is missing; expected an object tensor -> shard file"
        )
    for tensor, name in weight_map.items():
        if not isinstance(name, str) or not name:
            raise CheckpointError(
                f"{index}: weight_map[{tensor!r}] = {_short(name)}; expected a shard file name"
            )
    for name in sorted(set(weight_map.values())):
        shard = root / name
        if "\0" in name or root.resolve() not in shard.resolve().parents:
            raise CheckpointError(
                f"{index}: shard {name!r} is outside the checkpoint; expected a file name in {root}"
            )
        if not shard.is_file():
            named = sorted(t for t, n in weight_map.items() if n == name)
            more = f" and {len(named) - 1} more" if len(named) > 1 else ""
            raise CheckpointError(
                f"{shard}: shard is missing but {index.name} puts tensor {named[0]!r}{more} in it; "
                "expected every shard the index names (incomplete download?)"
            )
    return weight_map


def _check_index(
    root: Path, index: Path, weight_map: dict[str, str], tensors: dict[str, TensorInfo]
) -> None:
    for name, shard_name in sorted(weight_map.items()):
        info = tensors.get(name)
        if info is None:
            raise CheckpointError(
                f"{root / shard_name}: tensor {name!r} is not in this shard; "
                f"expected it there as {index.name} says"
            )
        if info.shard != root / shard_name:
            raise CheckpointError(
                f"{info.shard}: tensor {name!r} is in this shard but {index.name} puts it in "
                f"{shard_name}; expected the index and the shards to agree"
            )
    for name, info in sorted(tensors.items()):
        if name not in weight_map:
            raise CheckpointError(
                f"{info.shard}: tensor {name!r} is not in {index.name}; "
                "expected the index to list every tensor of every shard"
            )


def read_safetensors_header(path: Path) -> dict[str, TensorInfo]:
    """Parse and check the header of a safetensors file: 8 bytes of little-endian header length,
    then a JSON object tensor -> {dtype, shape, data_offsets} (plus an optional "__metadata__"
    of strings). Reads only the header and the file size, never tensor data. The checks are at
    least as strict as the safetensors library's, so a file that passes loads without its errors.
    Raises CheckpointError."""
    if not path.is_file():
        raise CheckpointError(f"{path}: file is missing; expected a safetensors shard")
    try:
        size, n, text = _read_header_bytes(path)
    except OSError as exc:
        raise CheckpointError(
            f"{path}: cannot be read ({exc.strerror or exc}); expected a readable safetensors shard"
        ) from None
    try:
        header = json.loads(text.decode("utf-8"), object_pairs_hook=_unique_keys)
    except (ValueError, RecursionError) as exc:  # JSON, UTF-8 and duplicate-key errors
        raise CheckpointError(
            f"{path}: header is not valid JSON ({_short(str(exc), 120)}); "
            "expected a safetensors header"
        ) from None
    if not isinstance(header, dict):
        raise CheckpointError(
            f"{path}: header is a JSON {type(header).__name__}; expected an object (safetensors)"
        )
    metadata = header.pop("__metadata__", {})
    if not isinstance(metadata, dict) or not all(isinstance(v, str) for v in metadata.values()):
        raise CheckpointError(
            f"{path}: __metadata__ = {_short(metadata)}; expected an object of strings"
        )
    data_start = 8 + n
    tensors = {name: _tensor_info(path, name, e, data_start) for name, e in header.items()}
    _check_layout(path, tensors, data_start, size)
    return tensors


def _read_header_bytes(path: Path) -> tuple[int, int, bytes]:
    """(file size, header length, header bytes): the first 8 + n bytes, nothing more."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        raw = fh.read(8)
        if len(raw) != 8:
            raise CheckpointError(
                f"{path}: the file has {size} bytes; expected at least the 8-byte header length "
                "of a safetensors file (truncated download?)"
            )
        (n,) = struct.unpack("<Q", raw)
        if not 2 <= n <= MAX_SAFETENSORS_HEADER:
            raise CheckpointError(
                f"{path}: header length {n} is invalid; expected 2..{MAX_SAFETENSORS_HEADER} "
                "bytes (is it a safetensors file?)"
            )
        if 8 + n > size:
            raise CheckpointError(
                f"{path}: the header ends at byte {8 + n} but the file has {size}; "
                "expected a complete shard (truncated download?)"
            )
        return size, n, fh.read(n)


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    keys = [k for k, _ in pairs]
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise ValueError(f"key {dup!r} appears twice")
    return dict(pairs)


def _short(value: Any, limit: int = 60) -> str:
    """repr of a value from an untrusted file, cut to keep the error one short line."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _tensor_info(path: Path, name: str, entry: Any, data_start: int) -> TensorInfo:
    if not isinstance(entry, dict):
        raise CheckpointError(
            f"{path}: tensor {name!r} has header entry {_short(entry)}; "
            "expected an object with dtype, shape, data_offsets"
        )
    dtype, shape, offsets = entry.get("dtype"), entry.get("shape"), entry.get("data_offsets")
    if dtype not in SAFETENSORS_DTYPES:
        raise CheckpointError(
            f"{path}: tensor {name!r} has dtype {_short(dtype)}; expected a safetensors dtype "
            f"({', '.join(SAFETENSORS_DTYPES)})"
        )
    if not isinstance(shape, list) or not all(_is_int(d) and d >= 0 for d in shape):
        raise CheckpointError(
            f"{path}: tensor {name!r} has shape {_short(shape)}; "
            "expected a list of non-negative integers"
        )
    if (
        not isinstance(offsets, list)
        or len(offsets) != 2
        or not all(_is_int(o) and o >= 0 for o in offsets)
    ):
        raise CheckpointError(
            f"{path}: tensor {name!r} has data_offsets {_short(offsets)}; "
            "expected [begin, end], two non-negative integers"
        )
    begin, end = offsets
    if begin > end:
        raise CheckpointError(
            f"{path}: tensor {name!r} has data_offsets [{begin}, {end}]; expected begin <= end"
        )
    want = math.prod(shape) * SAFETENSORS_DTYPES[dtype]
    if end - begin != want:
        raise CheckpointError(
            f"{path}: tensor {name!r} spans {end - begin} bytes (data_offsets [{begin}, {end}]); "
            f"expected {want} for shape {shape} of {dtype}"
        )
    return TensorInfo(path, dtype, tuple(shape), data_start + begin, data_start + end)


def _check_layout(path: Path, tensors: dict[str, TensorInfo], data_start: int, size: int) -> None:
    """Tensors packed back to back from the end of the header to the end of the file, as the
    safetensors library requires: a truncated file, an overlap or a gap is refused."""
    order = sorted(tensors.items(), key=lambda item: (item[1].start, item[1].end))
    for name, info in order:
        if info.end > size:
            raise CheckpointError(
                f"{path}: tensor {name!r} ends at byte {info.end} but the file has {size}; "
                "expected a complete shard (truncated download?)"
            )
    pos = data_start
    for name, info in order:
        if info.start != pos:
            how = (
                "overlaps the tensor before it"
                if info.start < pos
                else f"leaves {info.start - pos} unused bytes before it"
            )
            raise CheckpointError(
                f"{path}: tensor {name!r} begins at byte {info.start} and {how}; "
                f"expected tensors packed back to back from byte {data_start}"
            )
        pos = info.end
    if pos != size:
        raise CheckpointError(
            f"{path}: the tensors end at byte {pos} but the file has {size}; "
            "expected the tensors to cover the file exactly"
        )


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

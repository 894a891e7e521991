"""safetensors weights: the single file, or the index and the shards it names, and each
shard's header, parsed with json + struct before torch or the safetensors library sees the
file. Reads the headers and the file sizes only, never tensor data."""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from memvln_edge.checkpoint.jsonfile import _is_int, _read_json
from memvln_edge.errors import CheckpointError

# The safetensors library refuses longer headers (MAX_HEADER_SIZE in its Rust source).
MAX_SAFETENSORS_HEADER = 100_000_000
# Bytes per element of every safetensors dtype that safetensors.torch can load.
SAFETENSORS_DTYPES = {
    "BOOL": 1, "U8": 1, "I8": 1, "F8_E4M3": 1, "F8_E4M3FNUZ": 1, "F8_E5M2": 1, "F8_E5M2FNUZ": 1,
    "I16": 2, "U16": 2, "F16": 2, "BF16": 2,
    "I32": 4, "U32": 4, "F32": 4,
    "I64": 8, "U64": 8, "F64": 8, "C64": 8,
}  # fmt: skip
INDEX_FILE = "model.safetensors.index.json"
SINGLE_FILE = "model.safetensors"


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

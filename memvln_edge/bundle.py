"""The bundle contract: what `memvln-export` writes and what the runtime trusts (docs/bundle.md).

A bundle is a directory with `manifest.json`, the ONNX graphs (`vision.onnx`, `decoder.onnx`,
`lm_head.onnx`, each optionally with external-data files), the text-embedding table
(`embed_tokens.npy`) and the tokenizer files. This module defines the manifest as dataclasses,
the graph I/O names, and the validation the runtime relies on: format and version, paths that stay
inside the bundle, the I/O names each graph kind must have, and the sha256 of every file.

It imports numpy and the standard library only (no torch, no onnx, no onnxruntime at import).
Every violation raises BundleError with one line naming the file, the field and what was expected,
and so does every failure to read the bundle (a path the OS refuses, a symlink loop, a manifest
nested too deeply): nothing else escapes from loading.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import stat
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from memvln_edge.checkpoint import SpecialTokens, VisionGeometry, sha256_file
from memvln_edge.errors import BundleError, MemVLNError
from memvln_edge.spec import MemVLNSpec, parse_spec
from memvln_edge.vision_tables import VisionPositions

FORMAT = "memvln-bundle"
# 2: one vision graph for every resolution (its position tables are inputs; format 1 had a
# vision_{res}.onnx per tier resolution, each loading its own copy of the vision weights).
FORMAT_VERSION = 2
MANIFEST = "manifest.json"
EMBEDDINGS_FILE = "embed_tokens.npy"
EMBED_SCALES_FILE = "embed_scales.npy"  # int8 embeddings: one float32 scale per row
DECODER_FILE = "decoder.onnx"
VISION_FILE = "vision.onnx"
LM_HEAD_FILE = "lm_head.onnx"
PRECISIONS = ("fp32", "fp16", "int8", "int4")
GRAPH_KINDS = ("vision", "decoder", "lm_head")
DTYPES = ("float32", "float16", "int64", "bool")
NUM_ACTIONS = 10

# The manifest's deepest real nesting is 5 (graphs.decoder.quantisation.options.<key>); 32 leaves
# room for options while a hostile file fails here instead of as a RecursionError.
MAX_DEPTH = 32
# A real manifest is kilobytes to a few megabytes (node lists of a large int8 model).
MAX_MANIFEST_BYTES = 64 * 2**20


def past_names(layer: int) -> tuple[str, str]:
    return f"past_key_values.{layer}.key", f"past_key_values.{layer}.value"


def present_names(layer: int) -> tuple[str, str]:
    return f"present.{layer}.key", f"present.{layer}.value"


# ------------------------------------------------------------------------------ dataclasses


@dataclass(frozen=True)
class TensorSpec:
    """One graph input or output; symbolic dims are strings (e.g. "batch", "past")."""

    name: str
    shape: tuple[int | str, ...]
    dtype: str

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "shape": list(self.shape), "dtype": self.dtype}


@dataclass(frozen=True)
class FileRef:
    file: str
    sha256: str

    def as_dict(self) -> dict[str, Any]:
        return {"file": self.file, "sha256": self.sha256}


@dataclass(frozen=True)
class Quantisation:
    """How a graph's weights were stored.
    method: none | fp16 | dynamic_int8 | static_int8_qdq | matmul_nbits."""

    method: str = "none"
    weight_type: str = "float32"
    block_size: int | None = None
    algorithm: str | None = None
    per_channel: bool | None = None
    quantised_nodes: tuple[str, ...] = ()
    kept_fp: tuple[str, ...] = ()
    options: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["quantised_nodes"] = list(self.quantised_nodes)
        d["kept_fp"] = list(self.kept_fp)
        return d


@dataclass(frozen=True)
class GraphEntry:
    name: str
    file: str
    kind: str
    precision: str
    quantisation: Quantisation
    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]
    sha256: str
    external_data: tuple[FileRef, ...] = ()

    def input(self, name: str) -> TensorSpec:
        return _by_name(self.inputs, name, f"graphs.{self.name}.inputs")

    def output(self, name: str) -> TensorSpec:
        return _by_name(self.outputs, name, f"graphs.{self.name}.outputs")

    def as_dict(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "kind": self.kind,
            "precision": self.precision,
            "quantisation": self.quantisation.as_dict(),
            "inputs": [t.as_dict() for t in self.inputs],
            "outputs": [t.as_dict() for t in self.outputs],
            "sha256": self.sha256,
            "external_data": [f.as_dict() for f in self.external_data],
        }


@dataclass(frozen=True)
class RopeConfig:
    """The decoder's M-RoPE as the export builds it (export/parts.py, DecoderPrologue.rotary):
    frequency j < head_dim/2 is theta^(-2j/head_dim), driven by position axis t, h or w by the
    interleaved mrope_section layout. Host-side re-rotation of cached keys needs it
    (memvln_edge/runtime/rerotate.py, approximate reuse)."""

    theta: float
    mrope_section: tuple[int, int, int]
    interleaved: bool = True

    def as_dict(self) -> dict[str, Any]:
        return {
            "theta": self.theta,
            "mrope_section": list(self.mrope_section),
            "interleaved": self.interleaved,
        }


@dataclass(frozen=True)
class ModelDims:
    hidden_size: int
    num_layers: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    vocab_size: int
    num_deepstack: int
    patch_size: int
    merge_size: int
    temporal_patch_size: int
    in_channels: int
    patch_dim: int
    image_mean: tuple[float, float, float]
    image_std: tuple[float, float, float]
    rope: RopeConfig
    vision_positions: VisionPositions  # what the vision graph's table inputs are computed from

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["image_mean"], d["image_std"] = list(self.image_mean), list(self.image_std)
        d["rope"] = self.rope.as_dict()
        d["vision_positions"] = self.vision_positions.as_dict()
        return d


@dataclass(frozen=True)
class Embeddings:
    """The text-embedding table: float32, float16, or int8 rows with one float32 scale per row
    (`scales`, a [vocab] array: row r is table[r] * scales[r])."""

    file: str
    dtype: str
    shape: tuple[int, int]
    sha256: str
    scales: FileRef | None = None

    def as_dict(self) -> dict[str, Any]:
        d = {
            "file": self.file,
            "dtype": self.dtype,
            "shape": list(self.shape),
            "sha256": self.sha256,
        }
        if self.scales is not None:
            d["scales"] = self.scales.as_dict()
        return d


EMBEDDING_DTYPES = ("float32", "float16", "int8")


class EmbeddingTable:
    """A memory-mapped embedding table: `rows(ids)` (or `table[ids]`) reads only those rows and
    returns them as float32, whatever the stored dtype; nothing else of the table is touched."""

    def __init__(self, table: np.ndarray, scales: np.ndarray | None = None) -> None:
        self.table, self.scales = table, scales

    @property
    def shape(self) -> tuple[int, ...]:
        return self.table.shape

    @property
    def dtype(self) -> np.dtype:
        return self.table.dtype

    def rows(self, ids: Any) -> np.ndarray:
        ids = np.asarray(ids, dtype=np.int64)
        out = np.asarray(self.table[ids], dtype=np.float32)
        if self.scales is not None:
            out *= np.asarray(self.scales[ids], dtype=np.float32)[..., None]
        return out

    __getitem__ = rows

    @property
    def nbytes(self) -> int:
        return int(self.table.nbytes + (0 if self.scales is None else self.scales.nbytes))


@dataclass(frozen=True)
class Manifest:
    format_version: int
    created_by: dict[str, str]
    source: dict[str, str]  # {"path", "digest"}
    precision: str
    opset: int
    graphs: dict[str, GraphEntry]
    embeddings: Embeddings
    tokenizer: tuple[FileRef, ...]
    dims: ModelDims
    memvln: dict[str, Any]  # the checkpoint's memvln.json content (normalised)
    action_token_ids: tuple[int, ...]
    actions: tuple[dict[str, Any], ...]
    special: dict[str, int]
    parity: dict[str, Any]
    optimizer: dict[str, Any] = field(default_factory=dict)

    @property
    def spec(self) -> MemVLNSpec:
        return parse_spec(self.memvln, f"{MANIFEST}: memvln")

    def as_dict(self) -> dict[str, Any]:
        spec = self.spec
        return {
            "format": FORMAT,
            "format_version": self.format_version,
            "created_by": dict(self.created_by),
            "source": dict(self.source),
            "precision": self.precision,
            "opset": self.opset,
            "graphs": {name: g.as_dict() for name, g in self.graphs.items()},
            "embeddings": self.embeddings.as_dict(),
            "tokenizer": [f.as_dict() for f in self.tokenizer],
            "dims": self.dims.as_dict(),
            "memvln": self.memvln,
            "pyramid": spec.pyramid.as_dict(),
            "prompt": spec.prompt,
            "text_action_max_tokens": spec.text_action_max_tokens,
            "actions": [dict(a) for a in self.actions],
            "action_token_ids": list(self.action_token_ids),
            "special": dict(self.special),
            "optimizer": dict(self.optimizer),
            "parity": self.parity,
        }

    def files(self) -> list[FileRef]:
        """Every file the manifest vouches for, with its digest."""
        refs = [FileRef(g.file, g.sha256) for g in self.graphs.values()]
        refs += [f for g in self.graphs.values() for f in g.external_data]
        refs.append(FileRef(self.embeddings.file, self.embeddings.sha256))
        if self.embeddings.scales is not None:
            refs.append(self.embeddings.scales)
        return refs + list(self.tokenizer)


# ---------------------------------------------------------------------------------- parsing


def _by_name(specs: tuple[TensorSpec, ...], name: str, where: str) -> TensorSpec:
    for s in specs:
        if s.name == name:
            return s
    raise BundleError(f"{MANIFEST}: {where} has no {name!r}; expected it in the graph I/O contract")


class _Reader:
    """Typed access to the manifest JSON with one-line errors naming the field."""

    def __init__(self, data: Any, where: str) -> None:
        if not isinstance(data, dict):
            raise BundleError(
                f"{MANIFEST}: {where or 'top level'} is not an object; expected a JSON object"
            )
        self.data, self.where = data, where

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def get(self, key: str, types: type | tuple[type, ...], default: Any = ...) -> Any:
        if key not in self.data:
            if default is not ...:
                return default
            raise BundleError(
                f"{MANIFEST}: {self._name(key)} is missing; expected it (docs/bundle.md)"
            )
        value = self.data[key]
        bad_bool = isinstance(value, bool) and bool not in (
            types if isinstance(types, tuple) else (types,)
        )
        if not isinstance(value, types) or bad_bool:
            raise BundleError(
                f"{MANIFEST}: {self._name(key)} = {value!r:.80}; expected {_type_names(types)}"
            )
        return value

    def sub(self, key: str) -> _Reader:
        return _Reader(self.get(key, dict), self._name(key))


def _type_names(types: type | tuple[type, ...]) -> str:
    ts = types if isinstance(types, tuple) else (types,)
    return " or ".join(
        {
            dict: "an object",
            list: "a list",
            str: "a string",
            int: "an integer",
            float: "a number",
            bool: "a boolean",
            type(None): "null",
        }.get(t, t.__name__)
        for t in ts
    )


def _rel_path(value: str, where: str) -> str:
    """A bundle-relative POSIX path that cannot leave the bundle."""
    p = PurePosixPath(value)
    if (
        not value
        or p.is_absolute()
        or "\\" in value
        or any(part in ("..", "") for part in p.parts)
        or ":" in value
    ):
        raise BundleError(
            f"{MANIFEST}: {where} = {value!r}; expected a relative path inside the bundle"
        )
    return value


def _sha(value: str, where: str) -> str:
    if len(value) != 64 or any(c not in "0123456789abcdef" for c in value):
        raise BundleError(f"{MANIFEST}: {where} = {value!r:.80}; expected a sha256 hex digest")
    return value


def _file_ref(r: _Reader) -> FileRef:
    return FileRef(
        _rel_path(r.get("file", str), r._name("file")),
        _sha(r.get("sha256", str), r._name("sha256")),
    )


def _tensor(r: _Reader) -> TensorSpec:
    shape = r.get("shape", list)
    for d in shape:
        if not (isinstance(d, str) and d) and not (
            isinstance(d, int) and not isinstance(d, bool) and d >= 0
        ):
            raise BundleError(
                f"{MANIFEST}: {r._name('shape')} = {shape!r}; expected non-negative ints or dim names"
            )
    dtype = r.get("dtype", str)
    if dtype not in DTYPES:
        raise BundleError(
            f"{MANIFEST}: {r._name('dtype')} = {dtype!r}; expected one of {', '.join(DTYPES)}"
        )
    return TensorSpec(r.get("name", str), tuple(shape), dtype)


def _quantisation(r: _Reader) -> Quantisation:
    return Quantisation(
        method=r.get("method", str),
        weight_type=r.get("weight_type", str),
        block_size=r.get("block_size", (int, type(None)), None),
        algorithm=r.get("algorithm", (str, type(None)), None),
        per_channel=r.get("per_channel", (bool, type(None)), None),
        quantised_nodes=tuple(r.get("quantised_nodes", list, [])),
        kept_fp=tuple(r.get("kept_fp", list, [])),
        options=r.get("options", dict, {}),
    )


def _graph(name: str, r: _Reader, dims: ModelDims) -> GraphEntry:
    kind = r.get("kind", str)
    if kind not in GRAPH_KINDS:
        raise BundleError(
            f"{MANIFEST}: {r._name('kind')} = {kind!r}; expected one of {', '.join(GRAPH_KINDS)}"
        )
    inputs = tuple(
        _tensor(_Reader(t, f"{r.where}.inputs[{i}]")) for i, t in enumerate(r.get("inputs", list))
    )
    outputs = tuple(
        _tensor(_Reader(t, f"{r.where}.outputs[{i}]")) for i, t in enumerate(r.get("outputs", list))
    )
    if kind == "decoder":  # first: graph_io builds names for num_layers layers
        _check_layers(r.where, inputs, outputs, dims.num_layers)
    want_in, want_out = graph_io(kind, dims)
    for label, want_specs, have in (("inputs", want_in, inputs), ("outputs", want_out, outputs)):
        names = [t.name for t in have]
        want = [t.name for t in want_specs]
        missing = [n for n in want if n not in names]
        if missing:
            raise BundleError(
                f"{MANIFEST}: {r.where}.{label} lacks {missing[:3]}{'...' if len(missing) > 3 else ''}; "
                f"expected the {kind} graph I/O contract (docs/bundle.md)"
            )
    precision = r.get("precision", str)
    if precision not in PRECISIONS:
        raise BundleError(
            f"{MANIFEST}: {r.where}.precision = {precision!r}; expected one of {', '.join(PRECISIONS)}"
        )
    ext = tuple(
        _file_ref(_Reader(f, f"{r.where}.external_data[{i}]"))
        for i, f in enumerate(r.get("external_data", list, []))
    )
    return GraphEntry(
        name=name,
        file=_rel_path(r.get("file", str), r._name("file")),
        kind=kind,
        precision=precision,
        quantisation=_quantisation(r.sub("quantisation")),
        inputs=inputs,
        outputs=outputs,
        sha256=_sha(r.get("sha256", str), r._name("sha256")),
        external_data=ext,
    )


def _dims(r: _Reader) -> ModelDims:
    ints = {f.name: r.get(f.name, int) for f in fields(ModelDims) if f.type == "int"}
    for k, v in ints.items():
        if v < (0 if k == "num_deepstack" else 1):
            raise BundleError(f"{MANIFEST}: dims.{k} = {v}; expected a positive integer")
    triples = {}
    # Pixels are scaled to [0, 1] and then normalised as (x - mean) / std per channel: a std that
    # is not positive divides by zero (or flips the image), a mean outside [0, 1] is no pixel mean.
    for k, ok, want in (
        ("image_mean", lambda x: 0.0 <= x <= 1.0, "three numbers in [0, 1]"),
        ("image_std", lambda x: x > 0.0, "three positive numbers"),
    ):
        v = r.get(k, list)
        if (
            len(v) != 3
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)
            or not all(math.isfinite(x) and ok(x) for x in v)
        ):
            raise BundleError(
                f"{MANIFEST}: dims.{k} = {v!r:.80}; expected {want} (one per RGB channel)"
            )
        triples[k] = tuple(float(x) for x in v)
    expected_patch = ints["in_channels"] * ints["temporal_patch_size"] * ints["patch_size"] ** 2
    if ints["patch_dim"] != expected_patch:
        raise BundleError(
            f"{MANIFEST}: dims.patch_dim = {ints['patch_dim']}; expected in_channels x "
            f"temporal_patch_size x patch_size^2 = {expected_patch}"
        )
    return ModelDims(
        **ints,
        **triples,
        rope=_rope(r.sub("rope")),
        vision_positions=_positions(r.sub("vision_positions")),
    )


def _positions(r: _Reader) -> VisionPositions:
    head_dim, side = r.get("head_dim", int), r.get("table_side", int)
    theta = r.get("rope_theta", (int, float))
    for k, v in (("head_dim", head_dim), ("table_side", side)):
        if v < 1:
            raise BundleError(f"{MANIFEST}: {r._name(k)} = {v}; expected a positive integer")
    if head_dim % 4:
        raise BundleError(
            f"{MANIFEST}: {r._name('head_dim')} = {head_dim}; expected a multiple of 4 (rows and "
            "columns each rotate half of the head)"
        )
    if not (math.isfinite(theta) and theta > 1.0):
        raise BundleError(
            f"{MANIFEST}: {r._name('rope_theta')} = {theta!r}; expected a finite number above 1"
        )
    return VisionPositions(head_dim, float(theta), side)


def _check_rope(d: ModelDims) -> None:
    """After the graphs agree with dims.head_dim: the M-RoPE sections cover its frequencies."""
    if sum(d.rope.mrope_section) != d.head_dim // 2:
        raise BundleError(
            f"{MANIFEST}: dims.rope.mrope_section = {list(d.rope.mrope_section)}; expected three "
            f"non-negative integers summing to head_dim / 2 = {d.head_dim // 2}"
        )


def _rope(r: _Reader) -> RopeConfig:
    theta = r.get("theta", (int, float))
    if not (math.isfinite(theta) and theta > 1.0):
        raise BundleError(
            f"{MANIFEST}: {r._name('theta')} = {theta!r}; expected a finite number above 1"
        )
    section = r.get("mrope_section", list)
    if len(section) != 3 or not all(
        isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in section
    ):
        raise BundleError(
            f"{MANIFEST}: {r._name('mrope_section')} = {section!r:.80}; expected three "
            "non-negative integers summing to head_dim / 2"
        )
    interleaved = r.get("interleaved", bool)
    if not interleaved:
        raise BundleError(
            f"{MANIFEST}: {r._name('interleaved')} = false; expected true (the only M-RoPE "
            "layout memvln-export writes)"
        )
    return RopeConfig(float(theta), (section[0], section[1], section[2]), interleaved)


_KV_NAME = re.compile(r"(past_key_values|present)\.(\d+)\.(key|value)")


def graph_io(kind: str, d: ModelDims) -> tuple[tuple[TensorSpec, ...], tuple[TensorSpec, ...]]:
    """The I/O contract of a graph kind: (inputs, outputs) with names, shapes (a string is a
    symbolic dim) and dtypes. memvln-export declares exactly these; the loader checks them."""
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
        ins += [TensorSpec(n, kv, f32) for n in past_names(i)]
        outs += [TensorSpec(n, (*kv[:2], "total", kv[3]), f32) for n in present_names(i)]
    return tuple(ins), tuple(outs)


def _expected_shapes(g: GraphEntry, d: ModelDims) -> dict[str, tuple[int | None, ...]]:
    """The shape each tensor of `g` must have given `dims` (None: any size, e.g. a batch)."""
    ins, outs = graph_io(g.kind, d)
    return {t.name: tuple(None if isinstance(x, str) else x for x in t.shape) for t in ins + outs}


def _check_layers(
    where: str,
    inputs: tuple[TensorSpec, ...],
    outputs: tuple[TensorSpec, ...],
    num_layers: int,
) -> None:
    """The decoder's past/present tensors are for layers 0..num_layers-1 exactly."""
    for label, specs in (("inputs", inputs), ("outputs", outputs)):
        layers = {int(m.group(2)) for t in specs if (m := _KV_NAME.fullmatch(t.name))}
        # The length first: a hostile num_layers never becomes a range to build.
        if len(layers) != num_layers or layers != set(range(num_layers)):
            raise BundleError(
                f"{MANIFEST}: {where}.{label} has key/value tensors for {len(layers)} layers; "
                f"expected one pair per layer for dims.num_layers = {num_layers}"
            )


def _check_against_dims(graphs: dict[str, GraphEntry], d: ModelDims) -> None:
    """The graphs' I/O lists agree with `dims` (widths, token counts; the layer count is
    checked in _graph): a bundle whose manifest contradicts its graphs is refused when it
    loads, not at the first step."""
    for g in graphs.values():
        want = _expected_shapes(g, d)
        for label, specs in (("inputs", g.inputs), ("outputs", g.outputs)):
            for t in specs:
                shape = want.get(t.name)
                if shape is None:
                    continue
                ok = len(t.shape) == len(shape) and all(
                    w is None or not isinstance(h, int) or h == w
                    for h, w in zip(t.shape, shape, strict=True)
                )
                if not ok:
                    shown = ["*" if w is None else w for w in shape]
                    raise BundleError(
                        f"{MANIFEST}: graphs.{g.name}.{label} {t.name} has shape "
                        f"{list(t.shape)}; expected {shown} from dims"
                    )


def parse_manifest(data: Any) -> Manifest:
    """Validate a loaded manifest.json object (structure, paths, I/O contract); no file access."""
    r = _Reader(data, "")
    fmt = r.get("format", str)
    if fmt != FORMAT:
        raise BundleError(f"{MANIFEST}: format = {fmt!r}; expected {FORMAT!r}")
    version = r.get("format_version", int)
    if version != FORMAT_VERSION:
        raise BundleError(
            f"{MANIFEST}: format_version = {version}; expected {FORMAT_VERSION} (re-export the "
            "bundle with this memvln-export: format 1 had a vision graph per resolution)"
        )
    precision = r.get("precision", str)
    if precision not in PRECISIONS:
        raise BundleError(
            f"{MANIFEST}: precision = {precision!r}; expected one of {', '.join(PRECISIONS)}"
        )
    dims = _dims(r.sub("dims"))
    graphs_r = r.sub("graphs")
    graphs = {name: _graph(name, graphs_r.sub(name), dims) for name in graphs_r.data}
    _check_against_dims(graphs, dims)
    _check_rope(dims)
    memvln = r.get("memvln", dict)
    try:
        spec = parse_spec(memvln, f"{MANIFEST}: memvln", dims.patch_size * dims.merge_size)
    except MemVLNError as exc:
        raise BundleError(str(exc)) from None
    _check_graph_set(graphs, spec)
    emb_r = r.sub("embeddings")
    shape = emb_r.get("shape", list)
    if len(shape) != 2 or shape != [dims.vocab_size, dims.hidden_size]:
        raise BundleError(
            f"{MANIFEST}: embeddings.shape = {shape!r}; expected [vocab_size, hidden_size] = "
            f"[{dims.vocab_size}, {dims.hidden_size}]"
        )
    emb_dtype = emb_r.get("dtype", str)
    if emb_dtype not in EMBEDDING_DTYPES:
        raise BundleError(
            f"{MANIFEST}: embeddings.dtype = {emb_dtype!r}; expected one of {', '.join(EMBEDDING_DTYPES)}"
        )
    scales = _file_ref(emb_r.sub("scales")) if "scales" in emb_r.data else None
    if (emb_dtype == "int8") != (scales is not None):
        raise BundleError(
            f"{MANIFEST}: embeddings.scales {'is missing' if scales is None else 'is set'} for "
            f"dtype {emb_dtype}; expected per-row scales exactly for int8 embeddings"
        )
    embeddings = Embeddings(
        _rel_path(emb_r.get("file", str), "embeddings.file"),
        emb_dtype,
        (shape[0], shape[1]),
        _sha(emb_r.get("sha256", str), "embeddings.sha256"),
        scales,
    )
    tokenizer = tuple(
        _file_ref(_Reader(f, f"tokenizer[{i}]")) for i, f in enumerate(r.get("tokenizer", list))
    )
    if "tokenizer.json" not in [t.file for t in tokenizer]:
        raise BundleError(
            f"{MANIFEST}: tokenizer lists no tokenizer.json; expected the tokenizer files"
        )
    ids = r.get("action_token_ids", list)
    if len(ids) != NUM_ACTIONS or not all(
        isinstance(i, int) and 0 <= i < dims.vocab_size for i in ids
    ):
        raise BundleError(
            f"{MANIFEST}: action_token_ids = {ids!r:.80}; expected {NUM_ACTIONS} token ids < vocab_size"
        )
    actions = r.get("actions", list)
    if not all(isinstance(a, dict) for a in actions):
        raise BundleError(f"{MANIFEST}: actions = {actions!r:.80}; expected a list of objects")
    special = r.get("special", dict)
    for key in ("image", "video", "vision_start", "vision_end"):
        tid = special.get(key)
        if not (isinstance(tid, int) and not isinstance(tid, bool) and 0 <= tid < dims.vocab_size):
            raise BundleError(
                f"{MANIFEST}: special.{key} = {tid!r:.40}; expected an integer token id "
                f"< vocab_size {dims.vocab_size}"
            )
    return Manifest(
        format_version=version,
        created_by=r.get("created_by", dict),
        source=r.get("source", dict),
        precision=precision,
        opset=r.get("opset", int),
        graphs=graphs,
        embeddings=embeddings,
        tokenizer=tokenizer,
        dims=dims,
        memvln=memvln,
        action_token_ids=tuple(ids),
        actions=tuple(actions),
        special={k: special[k] for k in ("image", "video", "vision_start", "vision_end")},
        parity=r.get("parity", dict),
        optimizer=r.get("optimizer", dict, {}),
    )


def _check_graph_set(graphs: dict[str, GraphEntry], spec: MemVLNSpec) -> None:
    if "decoder" not in graphs or graphs["decoder"].kind != "decoder":
        raise BundleError(f"{MANIFEST}: graphs.decoder is missing; expected a decoder graph")
    if "lm_head" in graphs and graphs["lm_head"].kind != "lm_head":  # optional: text actions
        raise BundleError(
            f"{MANIFEST}: graphs.lm_head has kind {graphs['lm_head'].kind!r}; expected lm_head"
        )
    if "vision" not in graphs or graphs["vision"].kind != "vision":
        raise BundleError(f"{MANIFEST}: graphs.vision is missing; expected a vision graph")


# ------------------------------------------------------------------------------ file checks


def _shown(path: Path | str) -> str:
    """A path for a one-line message: NUL bytes visible, a very long path shortened."""
    text = str(path).replace("\0", "\\0")
    return text if len(text) <= 200 else f"{text[:120]}...{text[-60:]} ({len(text)} characters)"


def _reason(exc: BaseException) -> str:
    if isinstance(exc, RecursionError):
        return f"nested too deeply; expected at most {MAX_DEPTH} levels"
    if isinstance(exc, RuntimeError) and "loop" in str(exc):  # pathlib.resolve before 3.13
        return "a symlink loop"
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror  # the filename is in the message already
    if isinstance(exc, ValueError) and "null" in str(exc):
        return "the path contains a NUL byte"
    return f"{type(exc).__name__}: {exc}"


@contextlib.contextmanager
def _read_errors(path: Path | str) -> Iterator[None]:
    """Any failure to read the bundle (OS errors, paths the OS refuses, symlink loops, which
    pathlib reports as RuntimeError, deep nesting) as one BundleError naming `path`."""
    try:
        yield
    except MemVLNError:
        raise
    except (OSError, ValueError, RuntimeError) as exc:
        raise BundleError(
            f"{_shown(path)}: cannot be read ({_reason(exc)}); expected a bundle written by "
            "memvln-export"
        ) from None


def resolve_inside(root: Path, rel: str) -> Path:
    """root/rel, refusing anything (symlinks included) that resolves outside root."""
    with _read_errors(root / rel):
        base = root.resolve()
        target = (base / rel).resolve()
    if target != base and base not in target.parents:
        raise BundleError(
            f"{root / MANIFEST}: {rel!r} resolves outside the bundle; expected a file inside {root}"
        )
    return target


def _load_array(path: Path, mmap: bool) -> np.ndarray:
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise BundleError(
            f"{path}: not a readable .npy array ({exc}); expected a numeric array"
        ) from None


def export_embeddings(root: Path) -> EmbeddingTable:
    """The table an export has just written (before its manifest exists): calibration reads it
    exactly as the runtime will."""
    table = _load_array(root / EMBEDDINGS_FILE, True)
    scales = root / EMBED_SCALES_FILE
    return EmbeddingTable(table, _load_array(scales, True) if scales.exists() else None)


def open_embeddings(root: Path, want: Embeddings, mmap: bool = True) -> EmbeddingTable:
    """The embedding table `want` describes, checked against it (dtype, shape, scales)."""
    path = resolve_inside(root, want.file)
    table = _load_array(path, mmap)
    if table.shape != want.shape or str(table.dtype) != want.dtype:
        raise BundleError(
            f"{path}: array {table.dtype}{list(table.shape)}; expected {want.dtype}{list(want.shape)} as in {MANIFEST}"
        )
    scales = None
    if want.scales is not None:
        spath = resolve_inside(root, want.scales.file)
        scales = _load_array(spath, mmap)
        if scales.shape != (want.shape[0],) or scales.dtype != np.float32:
            raise BundleError(
                f"{spath}: array {scales.dtype}{list(scales.shape)}; expected float32[{want.shape[0]}] (one scale per row)"
            )
    return EmbeddingTable(table, scales)


def verify_files(root: Path, manifest: Manifest) -> None:
    """Every listed file exists inside the bundle and matches its sha256 (a file that several
    graphs share, like the vision weights, is hashed once)."""
    for ref in dict.fromkeys(manifest.files()):
        path = resolve_inside(root, ref.file)
        if not path.is_file():
            raise BundleError(
                f"{root / ref.file}: file is missing; expected it as listed in {MANIFEST}"
            )
        with _read_errors(root / ref.file):
            digest = sha256_file(path)
        if digest != ref.sha256:
            raise BundleError(
                f"{root / ref.file}: sha256 {digest[:12]}... does not match the manifest's {ref.sha256[:12]}...; "
                "expected an unmodified bundle (re-export it)"
            )


def _too_deep(mf: Path) -> BundleError:
    return BundleError(
        f"{_shown(mf)}: nested deeper than {MAX_DEPTH} levels; expected a manifest written by "
        "memvln-export"
    )


def _check_depth(data: Any, mf: Path) -> None:
    """Refuse JSON nested deeper than MAX_DEPTH (iteratively: no recursion to exhaust)."""
    stack = [(data, 1)]
    while stack:
        value, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise _too_deep(mf)
        children = value.values() if isinstance(value, dict) else value
        stack.extend((c, depth + 1) for c in children if isinstance(c, dict | list))


def _read_manifest(root: Path) -> Any:
    """manifest.json's JSON: a regular file inside the bundle (a symlink must stay inside)."""
    mf = root / MANIFEST
    with _read_errors(mf):
        if not os.path.lexists(mf):
            raise BundleError(
                f"{_shown(mf)}: file is missing; expected a bundle written by memvln-export"
            )
        real = resolve_inside(root, MANIFEST)
        st = real.stat()
        if not stat.S_ISREG(st.st_mode):
            raise BundleError(
                f"{_shown(mf)}: is not a regular file; expected the bundle's JSON manifest"
            )
        if st.st_size > MAX_MANIFEST_BYTES:
            raise BundleError(
                f"{_shown(mf)}: {st.st_size} bytes; expected a manifest of at most "
                f"{MAX_MANIFEST_BYTES} bytes"
            )
        raw = real.read_bytes()
    try:
        data = json.loads(raw.decode("utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BundleError(f"{_shown(mf)}: invalid JSON ({exc}); expected a JSON object") from None
    except RecursionError:  # deeper than the json module's own limit (about 1000)
        raise _too_deep(mf) from None
    _check_depth(data, mf)
    return data


def load_manifest(path: str | Path, verify: bool = True) -> Manifest:
    """Read and validate `path/manifest.json`; with verify, check every file's digest too.

    Raises BundleError (one line) for anything wrong, including paths the OS cannot read.
    """
    root = Path(path)
    with _read_errors(root):
        try:
            mode = os.stat(root).st_mode
        except FileNotFoundError:
            mode = 0
    if not stat.S_ISDIR(mode):
        raise BundleError(
            f"{_shown(root)}: not a directory; expected a bundle written by memvln-export"
        )
    manifest = parse_manifest(_read_manifest(root))
    _check_not_refused(root, manifest.parity)
    for ref in manifest.files():
        resolve_inside(root, ref.file)
    if verify:
        verify_files(root, manifest)
    return manifest


def is_refused(parity: Any) -> bool:
    """A manifest's parity record of a refused export (kept as OUT.refused): failed, not forced
    (`memvln-export --accept` records parity.forced)."""
    return isinstance(parity, dict) and parity.get("passed") is False and not parity.get("forced")


def _check_not_refused(root: Path, parity: Any) -> None:
    """A refused bundle runs only once accepted."""
    if not is_refused(parity):
        return
    checks = parity.get("checks")
    failed = (
        [c.get("name") for c in checks if isinstance(c, dict) and c.get("passed") is False]
        if isinstance(checks, list)
        else []
    )
    what = f" ({', '.join(map(str, failed[:3]))} failed)" if failed else ""
    raise BundleError(
        f"{_shown(root)}: refused by its export's parity gate{what}; expected a bundle that "
        f"passed or was accepted: memvln-export --accept {_shown(root)} accepts it"
    )


def write_manifest(path: Path, manifest: Manifest) -> None:
    path.write_text(json.dumps(manifest.as_dict(), indent=2) + "\n", encoding="utf-8")


# ---------------------------------------------------------------------------------- Bundle


class Bundle:
    """A validated bundle: everything the runtime needs, no checkpoint required."""

    def __init__(self, root: Path, manifest: Manifest) -> None:
        self.root = root
        self.manifest = manifest

    @classmethod
    def open(cls, path: str | Path, verify: bool = True) -> Bundle:
        """Load and validate; raises BundleError (digests are checked unless verify=False)."""
        return cls(Path(path), load_manifest(path, verify=verify))

    @property
    def dims(self) -> ModelDims:
        return self.manifest.dims

    @property
    def precision(self) -> str:
        return self.manifest.precision

    def graph(self, name: str) -> GraphEntry:
        try:
            return self.manifest.graphs[name]
        except KeyError:
            raise BundleError(
                f"{self.root / MANIFEST}: no graph {name!r}; expected one of {', '.join(sorted(self.manifest.graphs))}"
            ) from None

    def graph_path(self, name: str) -> Path:
        return resolve_inside(self.root, self.graph(name).file)

    def embeddings(self, mmap: bool = True) -> EmbeddingTable:
        """The [vocab, hidden] text-embedding table, memory-mapped (never unpickles)."""
        return open_embeddings(self.root, self.manifest.embeddings, mmap)

    # The pieces the shared SequenceAssembler needs, rebuilt from the bundle alone.
    def tokenizer(self) -> Any:
        from tokenizers import Tokenizer

        path = resolve_inside(self.root, "tokenizer.json")
        try:
            return Tokenizer.from_file(str(path))
        except Exception as exc:  # tokenizers raises a bare Exception on malformed files
            raise BundleError(
                f"{path}: cannot be loaded ({exc}); expected a tokenizers JSON file"
            ) from None

    @property
    def spec(self) -> MemVLNSpec:
        return self.manifest.spec

    @property
    def geometry(self) -> VisionGeometry:
        d = self.dims
        return VisionGeometry(
            d.patch_size,
            d.merge_size,
            d.temporal_patch_size,
            d.in_channels,
            d.image_mean,
            d.image_std,
        )

    @property
    def special(self) -> SpecialTokens:
        return SpecialTokens(**self.manifest.special)

    @property
    def action_token_ids(self) -> tuple[int, ...]:
        return self.manifest.action_token_ids

    def assembler(self, spec: MemVLNSpec | None = None):
        """A SequenceAssembler equal to the one the reference builds from the checkpoint."""
        from memvln_edge.assembler import SequenceAssembler

        return SequenceAssembler(self.tokenizer(), spec or self.spec, self.geometry, self.special)

    def check_session_io(self, name: str, session: Any) -> None:
        """An onnxruntime session's inputs and outputs are the manifest's for graph `name`."""
        problem = session_io_problem(session, self.graph(name))
        if problem is not None:
            raise SessionIOError(f"{self.root}/{problem}; expected the I/O of {MANIFEST}")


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

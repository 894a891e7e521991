"""parse_manifest: manifest.json's object checked field by field (types, paths inside the
bundle, digests, dims, the graph I/O contract, the memvln spec), one BundleError line per
violation. No file access: files.py reads the file."""

from __future__ import annotations

import math
from dataclasses import fields
from pathlib import PurePosixPath
from typing import Any

from memvln_edge.bundle.io_contract import _KV_NAME, graph_io
from memvln_edge.bundle.schema import (
    DTYPES,
    EMBEDDING_DTYPES,
    FORMAT,
    FORMAT_VERSION,
    GRAPH_KINDS,
    MANIFEST,
    NUM_ACTIONS,
    PRECISIONS,
    Embeddings,
    FileRef,
    GraphEntry,
    Manifest,
    ModelDims,
    Quantisation,
    RopeConfig,
    TensorSpec,
)
from memvln_edge.errors import BundleError, MemVLNError
from memvln_edge.spec import MemVLNSpec, parse_spec
from memvln_edge.vision_tables import VisionPositions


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

"""The manifest as dataclasses, and the constants of the bundle format (file names, precisions,
graph kinds, dtypes, limits). parse_manifest (manifest.py) builds these from manifest.json."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from memvln_edge.errors import BundleError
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


def _by_name(specs: tuple[TensorSpec, ...], name: str, where: str) -> TensorSpec:
    for s in specs:
        if s.name == name:
            return s
    raise BundleError(f"{MANIFEST}: {where} has no {name!r}; expected it in the graph I/O contract")

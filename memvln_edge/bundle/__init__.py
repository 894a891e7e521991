"""The bundle contract: what `memvln-export` writes and what the runtime trusts (docs/bundle.md).

A bundle is a directory with `manifest.json`, the ONNX graphs (`vision.onnx`, `decoder.onnx`,
`lm_head.onnx`, each optionally with external-data files), the text-embedding table
(`embed_tokens.npy`) and the tokenizer files. This package defines the manifest as dataclasses
(schema.py), the graph I/O names (io_contract.py), and the validation the runtime relies on:
format and version, the I/O names each graph kind must have (manifest.py), paths that stay inside
the bundle and the sha256 of every file (files.py, with the Bundle class).

It imports numpy and the standard library only (no torch, no onnx, no onnxruntime at import, and
not the checkpoint validator). Every violation raises BundleError with one line naming the file,
the field and what was expected, and so does every failure to read the bundle (a path the OS
refuses, a symlink loop, a manifest nested too deeply): nothing else escapes from loading.
"""

from memvln_edge.bundle.files import (
    Bundle,
    EmbeddingTable,
    export_embeddings,
    is_refused,
    load_manifest,
    open_embeddings,
    resolve_inside,
    verify_files,
    write_manifest,
)
from memvln_edge.bundle.io_contract import (
    SessionIOError,
    graph_io,
    past_names,
    present_names,
    session_io_problem,
)
from memvln_edge.bundle.manifest import parse_manifest
from memvln_edge.bundle.schema import (
    DECODER_FILE,
    DTYPES,
    EMBED_SCALES_FILE,
    EMBEDDING_DTYPES,
    EMBEDDINGS_FILE,
    FORMAT,
    FORMAT_VERSION,
    GRAPH_KINDS,
    LM_HEAD_FILE,
    MANIFEST,
    MAX_DEPTH,
    MAX_MANIFEST_BYTES,
    NUM_ACTIONS,
    PRECISIONS,
    VISION_FILE,
    Embeddings,
    FileRef,
    GraphEntry,
    Manifest,
    ModelDims,
    Quantisation,
    RopeConfig,
    TensorSpec,
)
from memvln_edge.common import SpecialTokens, VisionGeometry, sha256_file
from memvln_edge.errors import BundleError

__all__ = [
    "DECODER_FILE",
    "DTYPES",
    "EMBEDDINGS_FILE",
    "EMBEDDING_DTYPES",
    "EMBED_SCALES_FILE",
    "FORMAT",
    "FORMAT_VERSION",
    "GRAPH_KINDS",
    "LM_HEAD_FILE",
    "MANIFEST",
    "MAX_DEPTH",
    "MAX_MANIFEST_BYTES",
    "NUM_ACTIONS",
    "PRECISIONS",
    "VISION_FILE",
    "Bundle",
    "BundleError",
    "EmbeddingTable",
    "Embeddings",
    "FileRef",
    "GraphEntry",
    "Manifest",
    "ModelDims",
    "Quantisation",
    "RopeConfig",
    "SessionIOError",
    "SpecialTokens",
    "TensorSpec",
    "VisionGeometry",
    "export_embeddings",
    "graph_io",
    "is_refused",
    "load_manifest",
    "open_embeddings",
    "parse_manifest",
    "past_names",
    "present_names",
    "resolve_inside",
    "session_io_problem",
    "sha256_file",
    "verify_files",
    "write_manifest",
]

"""Reading a bundle from disk: every failure to read as one BundleError, paths that stay inside
the bundle, the sha256 of every file, manifest.json itself (size, depth, refused exports), the
memory-mapped embedding table, and the Bundle the runtime opens."""

from __future__ import annotations

import contextlib
import json
import os
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from memvln_edge.bundle.io_contract import SessionIOError, session_io_problem
from memvln_edge.bundle.manifest import parse_manifest
from memvln_edge.bundle.schema import (
    EMBED_SCALES_FILE,
    EMBEDDINGS_FILE,
    MANIFEST,
    MAX_DEPTH,
    MAX_MANIFEST_BYTES,
    Embeddings,
    GraphEntry,
    Manifest,
    ModelDims,
)
from memvln_edge.common import SpecialTokens, VisionGeometry, sha256_file
from memvln_edge.errors import BundleError, MemVLNError
from memvln_edge.spec import MemVLNSpec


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

"""Atomic bundle writing and the export pipeline that fills it.

    <out parent>/.<out name>.partial-XXXX/   everything is written here (with a pid file)
        -> validated -> manifest.json written last -> renamed to <out>

An exception, Ctrl-C or SIGTERM removes the temp dir; a SIGKILL or power loss leaves one, and the
next export to the same --out removes temp dirs whose writer process is gone. --out is never a
half-written bundle: it either does not exist, is the previous bundle, or is the complete new one
(with --overwrite the old bundle is moved aside, the new one renamed in, then the old one deleted).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from memvln_edge import bundle as B
from memvln_edge.actions import ACTIONS
from memvln_edge.checkpoint import TOKENIZER_FILES, Checkpoint, load_checkpoint
from memvln_edge.errors import MemVLNError
from memvln_export.quantize import QuantConfig

PARTIAL = ".partial-"
PID_FILE = ".memvln-export.pid"


class ParityError(MemVLNError):
    """The exported graphs failed a parity check (the message names it)."""


def _partial_prefix(out: Path) -> str:
    return f".{out.name}{PARTIAL}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale(out: Path) -> list[Path]:
    """Remove temp dirs beside `out` left by writers that no longer run; return them."""
    removed = []
    if not out.parent.is_dir():
        return removed
    for p in out.parent.glob(_partial_prefix(out) + "*"):
        pid_file = p / PID_FILE
        try:
            pid = int(pid_file.read_text().strip())
        except (OSError, ValueError):
            pid = -1
        if pid <= 0 or pid == os.getpid() or not _pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


@contextlib.contextmanager
def atomic_dir(out: Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temp dir beside `out`; on clean exit rename it to `out`, else delete it."""
    out = Path(out)
    if out.exists() and not overwrite:
        raise MemVLNError(f"--out {out}: already exists; expected a new path (or pass --overwrite)")
    out.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(out)
    tmp = Path(tempfile.mkdtemp(prefix=_partial_prefix(out), dir=out.parent))
    try:
        (tmp / PID_FILE).write_text(str(os.getpid()))
        yield tmp
        (tmp / PID_FILE).unlink()
        tmp.chmod(0o755)
        for f in tmp.iterdir():  # some writers (external data) create 0600 files
            f.chmod(0o644)
        _replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _replace(tmp: Path, out: Path) -> None:
    if not out.exists():
        tmp.rename(out)
        return
    old = Path(tempfile.mkdtemp(prefix=_partial_prefix(out) + "old-", dir=out.parent))
    old.rmdir()
    out.rename(old)
    try:
        tmp.rename(out)
    except BaseException:
        old.rename(out)
        raise
    shutil.rmtree(old, ignore_errors=True)


# ------------------------------------------------------------------------------- pipeline


@dataclass
class ExportOptions:
    ckpt: Path
    out: Path
    quant: QuantConfig = field(default_factory=QuantConfig)
    force: bool = False
    overwrite: bool = False
    steps: int = 6
    seed: int = 0
    threads: int = 2
    validate: bool = True
    attention: str = "fused"  # decoder attention: "fused" GroupQueryAttention or "eager" ops
    extra_resolutions: tuple[int, ...] = ()  # vision graphs beyond the checkpoint's tiers
    calibration_steps: int = 8  # static int8 (quant.static): calibration episode length
    frames: list | None = None  # uint8 RGB frames (--frames); None = smooth random scenes
    frames_source: str = "synthetic"  # what the manifest records about them

    def split_frames(self) -> tuple[list | None, list | None, str, str]:
        """(calibration frames, validation frames, their labels): with static int8 the first
        half of the files (natural order) calibrates and the second half validates (disjoint)."""
        if not self.frames:
            return None, None, "synthetic", "synthetic"
        if not self.quant.static:
            return None, self.frames, "synthetic", self.frames_source
        n, half = len(self.frames), len(self.frames) // 2
        return (
            self.frames[:half],
            self.frames[half:],
            f"{self.frames_source}: files 1-{half}",
            f"{self.frames_source}: files {half + 1}-{n}",
        )


@dataclass
class ExportResult:
    out: Path
    manifest: B.Manifest
    parity: dict[str, Any]
    seconds: float


def check_paths(ckpt: Path, out: Path) -> None:
    """--out may not be inside --ckpt (nor contain it): overwriting must never touch the source."""
    c, o = ckpt.resolve(), out.resolve()
    if o == c or c in o.parents:
        raise MemVLNError(
            f"--out {out}: is inside the checkpoint {ckpt}; expected a path outside it"
        )
    if o in c.parents:
        raise MemVLNError(
            f"--out {out}: contains the checkpoint {ckpt}; expected a path outside it"
        )


def export_bundle(opts: ExportOptions, on_stage=None) -> ExportResult:
    """Export, quantise, validate and write a bundle atomically. Raises MemVLNError (bad input),
    ParityError (a failed check, unless opts.force)."""
    t0 = time.perf_counter()
    opts.quant.validate()
    check_paths(opts.ckpt, opts.out)
    ckpt = load_checkpoint(opts.ckpt)
    if opts.out.exists() and not opts.overwrite:
        raise MemVLNError(
            f"--out {opts.out}: already exists; expected a new path (or pass --overwrite)"
        )
    stage = on_stage or (lambda _msg: None)
    with atomic_dir(opts.out, opts.overwrite) as tmp:
        graphs, records, meta = build_graphs(
            ckpt,
            tmp,
            opts.quant,
            stage,
            attention=opts.attention,
            extra=opts.extra_resolutions,
            calibration=opts if opts.quant.static else None,
        )
        parity: dict[str, Any] = {"skipped": True, "passed": None}
        if opts.validate:
            from memvln_export.validate import validate_bundle

            stage("validating against transformers")
            _, val_frames, _, val_label = opts.split_frames()
            report = validate_bundle(
                ckpt,
                tmp,
                graphs,
                opts.quant.precision,
                opts.steps,
                opts.seed,
                threads=opts.threads,
                frames=val_frames,
                frames_label=val_label,
            )
            parity = report.as_dict()
            parity["forced"] = bool(opts.force and not report.passed)
            if not report.passed and not opts.force:
                raise ParityError(
                    report.first_failure() + " (no bundle written; --force writes it anyway)"
                )
        manifest = make_manifest(ckpt, tmp, graphs, records, meta, opts, parity)
        B.write_manifest(tmp / B.MANIFEST, manifest)
        B.load_manifest(tmp)  # the runtime's own check, before the bundle becomes visible
    return ExportResult(opts.out, manifest, parity, time.perf_counter() - t0)


def build_graphs(
    ckpt: Checkpoint,
    tmp: Path,
    quant: QuantConfig,
    stage,
    attention: str = "fused",
    extra: tuple[int, ...] = (),
    calibration: ExportOptions | None = None,
) -> tuple[list, dict, dict]:
    """Trace fp32 graphs into tmp/.fp32, apply the precision pass into tmp, write the rest.

    With `calibration` (static int8), the fp32 graphs first run a calibration episode
    (memvln_export.calibrate) whose recorded inputs set every activation scale."""
    import numpy as np

    from memvln_export import modules as M
    from memvln_export import trace
    from memvln_export.calibrate import CALIBRATION_SEED_OFFSET
    from memvln_export.quantize import quantize_graph

    text, vision = M.checkpoint_dims(ckpt)
    state = M.load_state_dict(ckpt)
    staging = tmp / ".fp32"
    staging.mkdir()
    graphs = []
    n_ds = len(vision.deepstack_indexes)
    for res in sorted(set(ckpt.spec.pyramid.resolutions) | set(extra)):
        stage(f"tracing vision_{res}")
        graphs.append(
            trace.trace_vision(
                M.VisionTower(state, vision, res).eval(), vision, text.hidden_size, res, staging
            )
        )
    stage("tracing decoder")
    graphs.append(
        trace.trace_decoder(
            M.DecoderStep(state, text, ckpt.action_token_ids, n_ds, attention).eval(),
            text,
            n_ds,
            staging,
        )
    )
    stage("tracing lm_head")
    graphs.append(trace.trace_lm_head(M.LMHead(state).eval(), text, staging))
    np.save(
        tmp / B.EMBEDDINGS_FILE,
        np.ascontiguousarray(M.embed_tokens(state), dtype=np.float32),
        allow_pickle=False,
    )
    del state
    feeds: dict[str, list] = {}
    if calibration is not None:
        from memvln_export.calibrate import calibration_feeds

        calib_frames, _, calib_label, _ = calibration.split_frames()
        stage(f"calibrating on a {calibration.calibration_steps}-step episode ({calib_label})")
        feeds, drawn = calibration_feeds(
            ckpt,
            staging,
            tmp / B.EMBEDDINGS_FILE,
            graphs,
            calibration.calibration_steps,
            calibration.seed,
            calib_frames,
            calibration.threads,
        )
    records = {}
    for g in graphs:
        stage(f"{quant.precision}{' static' if quant.static else ''} {g.name}")
        records[g.name] = quantize_graph(
            staging / g.file, tmp / g.file, g, quant, text.num_layers, feeds.get(g.name)
        )
        precision, q = records[g.name]
        if calibration is not None and q.method == "static_int8_qdq":
            episode = {
                "calibration_steps": calibration.calibration_steps,
                "calibration_seed": calibration.seed + CALIBRATION_SEED_OFFSET,
                "calibration_frames": calib_label
                + (f"; {drawn} frames drawn" if calib_frames else ""),
            }
            records[g.name] = (precision, dataclasses.replace(q, options={**q.options, **episode}))
    shutil.rmtree(staging)
    for name in TOKENIZER_FILES:
        shutil.copyfile(ckpt.path / name, tmp / name)
    meta = {"text": text, "vision": vision}
    return graphs, records, meta


def _versions() -> dict[str, str]:
    import onnx
    import onnxruntime
    import torch
    import transformers

    from memvln_edge import __version__

    return {
        "memvln_export": __version__,
        "torch": torch.__version__,
        "transformers": transformers.__version__,
        "onnx": onnx.__version__,
        "onnxruntime": onnxruntime.__version__,
    }


def _external_files(tmp: Path, graph_file: str) -> list[str]:
    import onnx

    model = onnx.load(str(tmp / graph_file), load_external_data=False)
    files = set()
    for init in model.graph.initializer:
        for kv in init.external_data:
            if kv.key == "location":
                files.add(kv.value)
    return sorted(files)


def make_manifest(
    ckpt: Checkpoint, tmp: Path, graphs, records, meta, opts: ExportOptions, parity: dict[str, Any]
) -> B.Manifest:
    from memvln_export.trace import OPSET

    text, vision = meta["text"], meta["vision"]
    entries = {}
    for g in graphs:
        precision, q = records[g.name]
        ext = tuple(B.FileRef(f, B.sha256_file(tmp / f)) for f in _external_files(tmp, g.file))
        entries[g.name] = B.GraphEntry(
            g.name,
            g.file,
            g.kind,
            g.resolution,
            precision,
            q,
            g.inputs,
            g.outputs,
            B.sha256_file(tmp / g.file),
            ext,
        )
    geo = ckpt.vision
    dims = B.ModelDims(
        hidden_size=text.hidden_size,
        num_layers=text.num_layers,
        num_heads=text.num_heads,
        num_kv_heads=text.num_kv_heads,
        head_dim=text.head_dim,
        vocab_size=text.vocab_size,
        num_deepstack=len(vision.deepstack_indexes),
        patch_size=geo.patch_size,
        merge_size=geo.merge_size,
        temporal_patch_size=geo.temporal_patch_size,
        in_channels=geo.in_channels,
        patch_dim=geo.patch_dim,
        image_mean=tuple(geo.image_mean),
        image_std=tuple(geo.image_std),  # type: ignore[arg-type]
    )
    spec = ckpt.spec
    actions = tuple(
        {
            "id": a.id,
            "name": a.name,
            "token": spec.action_tokens[a.id],
            "token_id": ckpt.action_token_ids[a.id],
        }
        for a in ACTIONS
    )
    embeddings = B.Embeddings(
        B.EMBEDDINGS_FILE,
        "float32",
        (text.vocab_size, text.hidden_size),
        B.sha256_file(tmp / B.EMBEDDINGS_FILE),
    )
    return B.Manifest(
        format_version=B.FORMAT_VERSION,
        created_by=_versions(),
        source={"path": str(ckpt.path.resolve()), "digest": ckpt.digest()},
        precision=opts.quant.precision,
        opset=OPSET,
        graphs=entries,
        embeddings=embeddings,
        tokenizer=tuple(B.FileRef(n, B.sha256_file(tmp / n)) for n in TOKENIZER_FILES),
        dims=dims,
        memvln=spec.as_dict(),
        action_token_ids=tuple(ckpt.action_token_ids),
        actions=actions,
        special=dict(vars(ckpt.special)),
        parity=parity,
        optimizer={
            "onnxruntime.transformers.optimizer": "not run",
            "session": "onnxruntime ORT_ENABLE_ALL graph optimisations at load time",
            "attention": opts.attention,
        },
    )

"""Atomic bundle writing and the export pipeline that fills it.

    <out parent>/.<out name>.partial-XXXX/   everything is written here (with a pid file)
        -> manifest.json -> validated through it (the result recorded in it) -> renamed to <out>

An exception, Ctrl-C or SIGTERM removes the temp dir; a SIGKILL or power loss leaves one, and the
next export to the same --out removes temp dirs whose writer process is gone. --out is never a
half-written bundle: it either does not exist, is the previous bundle, or is the complete new one
(with --overwrite the old bundle is moved aside, the new one renamed in, then the old one deleted).

One export at a time per --out: <out parent>/.<out name>.lock is held (flock) from before --out
is checked until the rename, so a second export to the same path exits 2 in one line while the
first runs (with or without --overwrite: two writers never interleave), and finds --out existing
after it. The lock file is removed by its holder; a killed holder's lock is released by the
kernel.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from memvln_edge import bundle as B
from memvln_edge.actions import ACTIONS
from memvln_edge.bundle import Quantisation
from memvln_edge.checkpoint import TOKENIZER_FILES, Checkpoint, load_checkpoint
from memvln_edge.errors import MemVLNError
from memvln_export import budget
from memvln_export.quantize import QuantConfig

PARTIAL = ".partial-"
PID_FILE = ".memvln-export.pid"
REFUSED_SUFFIX = ".refused"  # a bundle its parity gate refused, kept beside --out


class ParityError(MemVLNError):
    """The exported graphs failed a parity check (the message names it and where the refused
    bundle was kept)."""


def refused_path(out: Path) -> Path:
    """Where a refused export of `out` is kept: OUT.refused beside it."""
    return out.with_name(out.name + REFUSED_SUFFIX)


def _dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _is_refused_bundle(path: Path) -> bool:
    """A directory this exporter kept after a refusal: its manifest says parity failed, unforced."""
    try:
        parity = json.loads((path / B.MANIFEST).read_text(encoding="utf-8")).get("parity", {})
    except (OSError, ValueError, AttributeError):
        return False
    return B.is_refused(parity)


def remove_stale_refused(out: Path) -> Path | None:
    """A new export to `out` replaces what an earlier refusal kept; returns the path removed.
    Raises MemVLNError if OUT.refused exists and is not a refused bundle (never deleted)."""
    stale = refused_path(out)
    if not stale.exists():
        return None
    if not _is_refused_bundle(stale):
        raise MemVLNError(
            f"{stale}: exists and is not a bundle refused by memvln-export; expected it absent "
            "(a refused export is kept there): move it away"
        )
    shutil.rmtree(stale)
    return stale


def keep_refused(tmp: Path, out: Path) -> tuple[Path, int]:
    """Move the staged (refused) bundle to OUT.refused; returns (path, bytes)."""
    keep = refused_path(out)
    (tmp / PID_FILE).unlink(missing_ok=True)
    tmp.chmod(0o755)
    for f in tmp.iterdir():
        f.chmod(0o644)
    tmp.rename(keep)
    return keep, _dir_bytes(keep)


def accept_refused(refused: Path, out: Path | None = None, overwrite: bool = False) -> Path:
    """Accept a refused bundle: record `forced: true` in its manifest and move it to `out`
    (default: its path without .refused). Raises MemVLNError (one line) for anything else."""
    refused = Path(refused)
    _check_refused(refused)
    if out is None:
        if not refused.name.endswith(REFUSED_SUFFIX):
            raise MemVLNError(
                f"--accept {refused}: its name does not end in {REFUSED_SUFFIX}; expected --out "
                "to say where the accepted bundle goes"
            )
        out = refused.with_name(refused.name[: -len(REFUSED_SUFFIX)])
    out = Path(out)
    # The lock of --out, and of the export the bundle was refused for: an export running there
    # would otherwise replace the accepted bundle (at its rename) or delete the refused one (at
    # its start) while this moves it.
    locked = {out}
    if refused.name.endswith(REFUSED_SUFFIX):
        locked.add(refused.with_name(refused.name[: -len(REFUSED_SUFFIX)]))
    with contextlib.ExitStack() as locks:
        for path in sorted(locked, key=str):
            locks.enter_context(out_lock(path))
        _check_refused(refused)  # again, under the locks
        return _accept(refused, out, overwrite)


def _check_refused(refused: Path) -> None:
    if not _is_refused_bundle(refused):
        raise MemVLNError(
            f"--accept {refused}: not a bundle refused by its parity gate; expected the "
            f"OUT{REFUSED_SUFFIX} directory a refused memvln-export kept"
        )


def _accept(refused: Path, out: Path, overwrite: bool) -> Path:
    if out.exists() and not overwrite:
        raise MemVLNError(f"--out {out}: already exists; expected a new path (or pass --overwrite)")
    manifest_path = refused / B.MANIFEST
    data = json.loads(manifest_path.read_text(encoding="utf-8"))
    data["parity"]["forced"] = True
    data["parity"]["accepted_after_refusal"] = True
    # The runtime's own checks, digests included, before anything changes: a damaged refused
    # bundle is left as it was (one line, exit 2).
    manifest = B.parse_manifest(data)
    for ref in manifest.files():
        B.resolve_inside(refused, ref.file)
    B.verify_files(refused, manifest)
    tmp = manifest_path.with_name(B.MANIFEST + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, manifest_path)  # the manifest is not among the digested files
    _replace(refused, out)
    return out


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


_HELD: set[tuple[str, int]] = set()  # (lock path, thread) this process holds: re-entrant


@contextlib.contextmanager
def out_lock(out: Path) -> Iterator[None]:
    """Holds the lock of ``out`` (see the module docstring); re-entrant in one thread. Raises
    MemVLNError when another process holds it. Holds nothing when ``out``'s parent does not
    exist yet (atomic_dir creates it and locks then) or without fcntl (not POSIX)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    path = Path(out).parent / f".{Path(out).name}.lock"
    key = (str(path.absolute()), threading.get_ident())
    if key in _HELD or not path.parent.is_dir():
        yield
        return
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES):
                raise
            raise MemVLNError(
                f"--out {out}: another memvln-export (pid {holder}) is writing it; expected a "
                "different --out, or that export to end first"
            ) from None
        try:  # the file we locked is still the lock file (its holder may have just removed it)
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    _HELD.add(key)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield
    finally:
        _HELD.discard(key)
        with contextlib.suppress(OSError):
            os.unlink(path)  # while still holding it: a waiter then retries on a new file
        os.close(fd)


@contextlib.contextmanager
def atomic_dir(out: Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temp dir beside `out`; on clean exit rename it to `out`, else delete it. Holds
    `out`'s lock throughout (MemVLNError when another export holds it)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out_lock(out):
        if out.exists() and not overwrite:
            raise MemVLNError(
                f"--out {out}: already exists; expected a new path (or pass --overwrite)"
            )
        yield from _atomic_dir(out)


def _atomic_dir(out: Path) -> Iterator[Path]:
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
    # the last layer's (export/parts.py, PartsPlan.last_attention): "in-place" (one query over
    # the runtime's KV buffer, its new KV returned), "eager" (one query over a copy of its past)
    # or "fused" (every position's query; its KV in the runtime's shared buffer)
    last_layer_attention: str = "in-place"
    # Resolutions beyond the checkpoint's tiers (a profile's pyramid) that calibration and
    # validation also run the vision graph at.
    extra_resolutions: tuple[int, ...] = ()
    calibration_steps: int = 8  # static int8 (quant.static): calibration episode length
    frames: list | None = None  # uint8 RGB frames (--frames); None = smooth random scenes
    frames_source: str = "synthetic"  # what the manifest records about them
    text_head: bool = False  # also write lm_head.onnx (the full head, for text actions only)
    validation_counts: tuple[int, int, int] | None = None  # frames per tier when validating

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
    """Export, quantise, validate and write a bundle atomically, holding --out's lock from the
    start (another export to it is refused before anything loads). Raises MemVLNError (bad
    input, --out being written), ParityError (a failed check, unless opts.force)."""
    with out_lock(opts.out):
        return _export_bundle(opts, on_stage)


def _export_bundle(opts: ExportOptions, on_stage=None) -> ExportResult:
    t0 = time.perf_counter()
    opts.quant.validate()
    check_paths(opts.ckpt, opts.out)
    ckpt = load_checkpoint(opts.ckpt)
    if opts.out.exists() and not opts.overwrite:
        raise MemVLNError(
            f"--out {opts.out}: already exists; expected a new path (or pass --overwrite)"
        )
    stage = on_stage or (lambda _msg: None)
    budget.keep_large_allocations_mapped()  # before the first large tensor (budget.py)
    plan = plan_memory(ckpt, opts)
    stage(
        f"memory plan: about {plan.needed_bytes / 2**30:.1f} GiB at peak, "
        + (
            f"{plan.available_bytes / 2**30:.1f} GiB available"
            if plan.available_bytes
            else "available unknown"
        )
    )
    budget.check(plan)  # before any work: one line if it cannot fit
    q = opts.quant
    vision_width = (2.0 if q.mean_correction else 1.0) if q.per_token_vision else None
    disk = budget.bundle_bytes(ckpt, q.precision, opts.text_head, vision_width)
    free = shutil.disk_usage(opts.out.parent if opts.out.parent.is_dir() else Path.cwd()).free
    stage(
        f"disk: the bundle takes about {disk / 1e9:.2f} GB beside --out ({free / 1e9:.1f} GB "
        f"free); a bundle its parity gate refuses is kept at {refused_path(opts.out)}"
    )
    stale = remove_stale_refused(opts.out)
    if stale is not None:
        stage(f"removed {stale}, an earlier refused export to this --out")
    with atomic_dir(opts.out, opts.overwrite) as tmp:
        graphs, records, meta = build_graphs(
            ckpt,
            tmp,
            opts.quant,
            stage,
            attention=opts.attention,
            last_attention=opts.last_layer_attention,
            calibration=opts if opts.quant.static else None,
            text_head=opts.text_head,
            calibration_counts=opts.validation_counts,
        )
        parity: dict[str, Any] = {"skipped": True, "passed": None}
        manifest = make_manifest(ckpt, tmp, graphs, records, meta, opts, parity)
        B.write_manifest(tmp / B.MANIFEST, manifest)  # validation reads the bundle through it
        if opts.validate:
            from memvln_export.validate import validate_bundle

            stage("validating against transformers")
            _, val_frames, _, val_label = opts.split_frames()
            report = validate_bundle(
                ckpt,
                B.Bundle.open(tmp, verify=False),  # digests just computed by make_manifest
                graphs,
                opts.steps,
                opts.seed,
                threads=opts.threads,
                frames=val_frames,
                frames_label=val_label,
                counts=opts.validation_counts,
                extra_resolutions=opts.extra_resolutions,
                on_stage=stage,
            )
            parity = report.as_dict()
            parity["forced"] = bool(opts.force and not report.passed)
            manifest = dataclasses.replace(manifest, parity=parity)
            B.write_manifest(tmp / B.MANIFEST, manifest)
            if not report.passed and not opts.force:
                keep, size = keep_refused(tmp, opts.out)
                weakest = report.weakest_layer()
                where = f" (decoder: {weakest}; parity.layers)" if weakest else ""
                raise ParityError(
                    f"{report.first_failure()}{where}; nothing written at {opts.out}: the refused "
                    f"bundle ({size / 1e9:.2f} GB) is kept at {keep} with its parity report; "
                    f"accept it with: memvln-export --accept {keep}"
                )
        stage(f"checking the bundle as the runtime reads it, then moving it to {opts.out}")
        B.load_manifest(tmp)  # the runtime's own check, before the bundle becomes visible
    return ExportResult(opts.out, manifest, parity, time.perf_counter() - t0)


INLINE_MAX_BYTES = 256 * 2**20  # a graph whose weights are smaller keeps them inside its .onnx


def plan_memory(ckpt: Checkpoint, opts: ExportOptions) -> budget.ExportBudget:
    """The export's memory estimate (memvln_export.budget) against what is available now."""
    pyramid = ckpt.spec.pyramid
    counts = opts.validation_counts or pyramid.counts
    tokens = sum(
        c * ckpt.vision.tokens_per_frame(r)
        for c, r in zip(counts, pyramid.resolutions, strict=True)
    )
    tokens += 2 * sum(counts) + 128  # vision delimiters, instruction and prompt text
    return budget.estimate(
        ckpt,
        opts.quant.precision,
        opts.validate,
        opts.text_head,
        tokens,
        budget.available_memory(),
        calibrate=opts.quant.smooth_alpha is not None,
    )


def build_graphs(
    ckpt: Checkpoint,
    tmp: Path,
    quant: QuantConfig,
    stage,
    attention: str = "fused",
    last_attention: str = "in-place",
    calibration: ExportOptions | None = None,
    inline_max_bytes: int = INLINE_MAX_BYTES,
    text_head: bool = False,
    calibration_counts: tuple[int, int, int] | None = None,
) -> tuple[list, dict, dict]:
    """Trace every graph a part at a time (memvln_export.parts), apply the precision pass to each
    part, stitch the parts into tmp, and write the embeddings and tokenizer.

    Static int8 (`calibration`) needs whole graphs: the parts are stitched in fp32 first, run a
    calibration episode (memvln_export.calibrate) whose recorded inputs set every activation
    scale, and only then quantised graph by graph."""
    from memvln_export import parts as P
    from memvln_export.stitch import DataFile, inline

    plan = P.plan_of(ckpt, attention, last_attention)
    state = P.LazyState(ckpt.tensors)
    static = calibration is not None
    work = tmp / ".parts"
    (work / "q").mkdir(parents=True)
    done: dict[str, list[tuple[str, Quantisation]]] = {"vision": [], "decoder": [], "lm_head": []}

    def on_part(kind: str):
        def run(name: str, file: Path) -> Path:
            if static or quant.precision == "fp32":
                done[kind].append(("fp32", Quantisation()))
                return file
            from memvln_export.quantize import quantize_graph

            part = trace.TracedGraph(name, file.name, kind, (), (), True)
            dst = work / "q" / file.name
            done[kind].append(quantize_graph(file, dst, part, quant, plan.text.num_layers))
            _remove_graph(file)
            return dst

        return run

    from memvln_export import trace

    stage_dir = tmp / ".fp32" if static else tmp
    stage_dir.mkdir(exist_ok=True)
    stage(f"tracing vision (one part per block, {plan.vision.depth} blocks)")
    vparts = P.vision_parts(state, plan, work, on_part("vision"))
    graphs = []
    vdata = DataFile(stage_dir / (B.VISION_FILE + ".data"))
    ins, outs = P.stitch_vision(vparts, plan, stage_dir / B.VISION_FILE, vdata)
    graphs.append(trace.TracedGraph("vision", B.VISION_FILE, "vision", ins, outs, True))
    smoothing = None
    if quant.smooth_alpha is not None:
        stage(f"calibrating SmoothQuant scales (alpha {quant.smooth_alpha})")
        smoothing = (_smooth_stats(ckpt, state, calibration_counts), quant.smooth_alpha)
    stage(f"tracing decoder (one part per layer, {plan.text.num_layers} layers)")
    dparts = P.decoder_parts(state, plan, work, on_part("decoder"), smoothing)
    ddata = DataFile(stage_dir / (B.DECODER_FILE + ".data"))
    ins, outs = P.stitch_decoder(dparts, plan, stage_dir / B.DECODER_FILE, ddata)
    graphs.append(trace.TracedGraph("decoder", B.DECODER_FILE, "decoder", ins, outs, True))
    datas = [vdata, ddata]
    if text_head:
        stage("tracing lm_head")
        head = on_part("lm_head")("lm_head", P.lm_head_part(state, plan, work))
        wiring = ({"last_hidden_state": "last_hidden_state"}, {"logits": "logits"})
        datas.append(DataFile(stage_dir / (B.LM_HEAD_FILE + ".data")))
        ins, outs = B.graph_io("lm_head", plan.dims)
        P.stitch(
            [P.Part(head, "lm_head", *wiring)], ins, outs, stage_dir / B.LM_HEAD_FILE, datas[-1]
        )
        graphs.append(trace.TracedGraph("lm_head", B.LM_HEAD_FILE, "lm_head", ins, outs, True))
    shutil.rmtree(work)
    # A graph whose weights are small keeps them inside its .onnx (one file).
    small = {d.path.name for d in datas if d.size <= inline_max_bytes}
    for g in graphs:
        if g.file + ".data" in small:
            inline(stage_dir / g.file)
            (stage_dir / (g.file + ".data")).unlink(missing_ok=True)
    graphs = [
        dataclasses.replace(g, external_data=(stage_dir / (g.file + ".data")).exists())
        for g in graphs
    ]
    stage(f"writing embeddings ({EMBEDDING_DTYPE[quant.precision]})")
    _write_embeddings(state, tmp, quant.precision)
    records = {}
    if static:
        records = _static_pass(ckpt, tmp, graphs, quant, calibration, stage, plan)
    else:
        for g in graphs:
            records[g.name] = _merged_record(done[g.kind])
        if smoothing is not None:
            from memvln_export.smooth import SITES

            precision, q = records["decoder"]
            smooth = {
                "alpha": smoothing[1],
                "sites": list(SITES),
                "calibration": f"{SMOOTH_CALIBRATION_STEPS} steps of transformers (streamed) "
                f"on synthetic scenes, validation tiers",
            }
            records["decoder"] = (
                precision,
                dataclasses.replace(q, options={**q.options, "smoothquant": smooth}),
            )
    for name in TOKENIZER_FILES:
        shutil.copyfile(ckpt.path / name, tmp / name)
    meta = {"text": plan.text, "vision": plan.vision, "dims": plan.dims}
    return graphs, records, meta


SMOOTH_CALIBRATION_STEPS = 2


def _smooth_stats(ckpt: Checkpoint, state, counts: tuple[int, int, int] | None):
    """Channel absmax of every decoder layer's MatMul inputs over a short synthetic episode of
    transformers itself (layers streamed), with the validation episode's tiers."""
    import random

    import numpy as np

    from memvln_edge.reference import ReferencePolicy
    from memvln_export.smooth import CALIBRATION_SEED_OFFSET, calibrate
    from memvln_export.streamref import streamed_hf_model
    from memvln_export.validate import INSTRUCTION_WORDS, smooth_scene

    model = streamed_hf_model(ckpt, state)
    pyramid = ckpt.spec.pyramid
    if counts is not None:
        pyramid = dataclasses.replace(pyramid, counts=counts)
    policy = ReferencePolicy(ckpt, dtype="fp32", device="cpu", model=model, pyramid=pyramid)
    seed = CALIBRATION_SEED_OFFSET
    rng = np.random.default_rng(seed)
    frames = [smooth_scene(rng) for _ in range(SMOOTH_CALIBRATION_STEPS)]
    words = random.Random(seed).choices(INSTRUCTION_WORDS, k=8)
    stats = calibrate(model, policy, frames, " ".join(words) + ".")
    del policy, model
    return stats


def _remove_graph(file: Path) -> None:
    (file.parent / (file.name + ".data")).unlink(missing_ok=True)
    file.unlink()


def _merged_record(records: list[tuple[str, Quantisation]]) -> tuple[str, Quantisation]:
    """One graph's (precision, Quantisation) from its parts': the quantised parts' method and
    options, every part's quantised and kept nodes."""
    quantised = [r for r in records if r[1].method != "none"]
    precision, template = quantised[0] if quantised else records[0]
    kept = tuple(n for _, q in records for n in q.kept_fp)
    if quantised and "all" in kept:
        kept = tuple(n for n in kept if n != "all")
    elif not quantised and any("all" in q.kept_fp for _, q in records):
        kept = ("all",)
    options = dict(template.options)
    for _, q in quantised[1:]:  # a part may add keys (the int4 forms' int8 node counts)
        for key, value in q.options.items():
            if key in ("per_token_int8_nodes", "int8_block_nodes"):
                options[key] = options.get(key, 0) + value
            elif key == "per_token_int8_mlp_layers":  # each layer's part names its own
                options[key] = sorted({*options.get(key, []), *value})
            else:
                options.setdefault(key, value)
    return precision, dataclasses.replace(
        template,
        quantised_nodes=tuple(n for _, q in records for n in q.quantised_nodes),
        kept_fp=kept,
        options=options,
    )


# The stored width of the text embeddings per bundle precision: a bundle is never larger than its
# checkpoint, and a step reads only its rows (memvln_edge.bundle.EmbeddingTable).
EMBEDDING_DTYPE = {"fp32": "float32", "fp16": "float16", "int8": "int8", "int4": "int8"}


def _write_embeddings(state, tmp: Path, precision: str) -> None:
    """embed_tokens.npy at the precision's width, a chunk of rows at a time; int8 rows are
    symmetric per row (scale = max |row| / 127) with embed_scales.npy beside them."""
    import numpy as np

    from memvln_export import parts as P

    dtype = EMBEDDING_DTYPE[precision]
    name = P.M.TEXT_PREFIX + "embed_tokens.weight"
    shape = state.info(name).shape
    table = np.lib.format.open_memmap(tmp / B.EMBEDDINGS_FILE, "w+", np.dtype(dtype), shape)
    scales = None
    if dtype == "int8":
        scales = np.lib.format.open_memmap(tmp / B.EMBED_SCALES_FILE, "w+", np.float32, shape[:1])
    for start, rows in P.embedding_chunks(state):
        stop = start + len(rows)
        if scales is None:
            table[start:stop] = rows
            continue
        scale = np.abs(rows).max(axis=1) / 127.0
        scale[scale == 0] = 1.0
        table[start:stop] = np.clip(np.rint(rows / scale[:, None]), -127, 127)
        scales[start:stop] = scale
    for a in (table, scales):
        if a is not None:
            a.flush()
    del table, scales


def _static_pass(ckpt, tmp, graphs, quant, calibration, stage, plan) -> dict:
    from memvln_export.calibrate import CALIBRATION_SEED_OFFSET, calibration_feeds
    from memvln_export.quantize import quantize_graph

    staging = tmp / ".fp32"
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
        calibration.extra_resolutions,
    )
    records = {}
    for g in graphs:
        stage(f"{quant.precision} static {g.name}")
        records[g.name] = quantize_graph(
            staging / g.file, tmp / g.file, g, quant, plan.text.num_layers, feeds.get(g.name)
        )
        precision, q = records[g.name]
        if q.method == "static_int8_qdq":
            episode = {
                "calibration_steps": calibration.calibration_steps,
                "calibration_seed": calibration.seed + CALIBRATION_SEED_OFFSET,
                "calibration_frames": calib_label
                + (f"; {drawn} frames drawn" if calib_frames else ""),
            }
            records[g.name] = (precision, dataclasses.replace(q, options={**q.options, **episode}))
    shutil.rmtree(staging)
    return records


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

    entries = {}
    for g in graphs:
        precision, q = records[g.name]
        ext = tuple(B.FileRef(f, B.sha256_file(tmp / f)) for f in _external_files(tmp, g.file))
        entries[g.name] = B.GraphEntry(
            g.name,
            g.file,
            g.kind,
            precision,
            q,
            g.inputs,
            g.outputs,
            B.sha256_file(tmp / g.file),
            ext,
        )
    dims = meta["dims"]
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
    scales = tmp / B.EMBED_SCALES_FILE
    embeddings = B.Embeddings(
        B.EMBEDDINGS_FILE,
        EMBEDDING_DTYPE[opts.quant.precision],
        (dims.vocab_size, dims.hidden_size),
        B.sha256_file(tmp / B.EMBEDDINGS_FILE),
        B.FileRef(scales.name, B.sha256_file(scales)) if scales.exists() else None,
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
            "last_layer_attention": opts.last_layer_attention,
        },
    )

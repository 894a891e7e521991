"""Fuzz harness (issue 16, item 10): what a user or a robot feeds the tools never breaks them.

Targets: a bundle's manifest.json (and, with a matching digest, its other files), a checkpoint's
memvln.json, device-profile TOML, image files and `memvln-edge` command lines. Each case goes
through the real entry points: the loaders (Bundle.open, load_checkpoint, load_profile, the image
decoder), then, for inputs they accept, `memvln_edge.cli.main` (and `memvln_export.cli.main` for
checkpoints the loader refuses, or every checkpoint in a long run). The property, per case:

- exit 0 with valid output: JSON records on stdout and in every file sink, a `summary:` line;
- or exit 2 with one `error: ...` line last on stderr (a bad command line included: both CLIs'
  argparse report it as that one line, without the usage) and no record anywhere;
- or exit 1 (a fault) with STOP first: a STOP record (action 0 with a reason) on the outputs, or
  as `stop: {...}` on stderr when an output failed, before the `fault at step` line, and as the
  last record of every sink that still works;
- never a traceback, a MemVLNError escaping a CLI, another exit status, a hang (each case has a
  time limit, MEMVLN_FUZZ_CASE_SECONDS, default 60) or a half-written file: every file a run
  leaves is complete JSON lines, an export that fails leaves nothing at --out or beside it.

A loader must return or raise MemVLNError with a one-line message; anything else is a bug.

Cases run in a worker subprocess (the CLIs in-process there, so sessions and imports are paid once;
a case that outlives its limit is a hang: the worker is killed and restarted). Its stdout and
stderr are taps that record the order of what was written, encoding stdout strictly as UTF-8 the
way a real pipe does. Two things the worker changes, both outside what is fuzzed: the embedded
default bundle (run with no --bundle) resolves to the test bundle instead of being exported, and
the address space is capped (MEMVLN_FUZZ_MEMORY_GB, default 6) so an input that makes the tools
allocate without bound fails the case instead of the machine.

Budget: MEMVLN_FUZZ_SECONDS in total (default 60, the CI run, which replays fixed seeds),
shared by the targets in SHARES.
Hypothesis runs sessions back to back until a target's share is spent. A longer run:

    MEMVLN_FUZZ_SECONDS=600 python -m pytest -q -s tests/test_fuzz.py

(-s shows each target's case counts; MEMVLN_FUZZ_REPORT=FILE appends them as JSON lines). With a
budget of 300 s or more (or MEMVLN_FUZZ_EXPORTS=1; =0 turns it off), checkpoints the loader
accepts are also exported (about 25 s each on an idle 2-core host) and export command lines are
not forced to carry a refused option. A target's share is checked between cases: the case
running when it ends finishes.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import os
import select
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

BUDGET_S = float(os.environ.get("MEMVLN_FUZZ_SECONDS", "60"))
# The CI run (no MEMVLN_FUZZ_SECONDS) replays fixed seeds, so a red CI is reproducible and the
# same commit gives the same cases; a longer run explores new ones every time.
FIXED_SEEDS = "MEMVLN_FUZZ_SECONDS" not in os.environ
CASE_LIMIT_S = float(os.environ.get("MEMVLN_FUZZ_CASE_SECONDS", "60"))
MEMORY_GB = float(os.environ.get("MEMVLN_FUZZ_MEMORY_GB", "6"))
EXPORT_LOADABLE = os.environ.get("MEMVLN_FUZZ_EXPORTS", "1" if BUDGET_S >= 300 else "0") == "1"
SHARES = {"manifest": 0.22, "checkpoint": 0.14, "profile": 0.16, "images": 0.18, "cli": 0.30}
OUTCOMES: dict[str, dict[str, int]] = {}
FAULTS: set[str] = set()  # the kinds of fault the runs ended with (reported, not asserted)


# =============================================================================== the worker
# Runs in the subprocess: one JSON request per line on stdin, one JSON reply per line on the
# descriptor that was stdout (fd 1 itself is pointed at stderr, so native code that prints
# cannot corrupt the replies).


class _Tap(io.TextIOBase):
    """A text stream that records each write, in order, with the stream's name."""

    def __init__(self, name: str, events: list, errors: str) -> None:
        self.stream_name, self.events, self._errors = name, events, errors

    @property
    def encoding(self) -> str:
        return "utf-8"

    @property
    def name(self) -> str:
        return f"<{self.stream_name}>"

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        text.encode("utf-8", self._errors)  # a real pipe refuses what UTF-8 cannot encode
        self.events.append((self.stream_name, text))
        return len(text)


def _worker_ops() -> dict:
    from memvln_edge.bundle import Bundle
    from memvln_edge.checkpoint import load_checkpoint
    from memvln_edge.profiles import load_profile
    from memvln_edge.sources.images import decode

    def edge(req):
        from memvln_edge.cli import main

        return {"rc": main(req["argv"])}

    def export(req):
        from memvln_export.cli import main

        rc = main(req["argv"])
        reply = {"rc": rc}
        if rc == 0:  # written means complete: the bundle must load and verify
            try:
                Bundle.open(req["out"])
                reply["bundle_ok"] = True
            except Exception as exc:  # noqa: BLE001 - reported to the parent
                reply["bundle_ok"] = f"{type(exc).__name__}: {exc}"
        return reply

    def bundle(req):
        b = Bundle.open(req["path"])
        return {"value": sorted(b.manifest.graphs)}

    def checkpoint(req):
        c = load_checkpoint(req["path"])
        return {"value": list(c.spec.pyramid.resolutions)}

    def profile(req):
        p = load_profile(req["path"])
        return {"value": p.name}

    def image(req):
        arr = decode(Path(req["path"]))
        return {"value": [list(arr.shape), str(arr.dtype)]}

    return {
        "edge": edge,
        "export": export,
        "bundle": bundle,
        "checkpoint": checkpoint,
        "profile": profile,
        "image": image,
    }


def _worker_handle(ops: dict, req: dict) -> dict:
    import contextlib
    import traceback

    from memvln_edge.errors import MemVLNError

    events: list = []
    out, err = _Tap("out", events, "strict"), _Tap("err", events, "backslashreplace")
    os.chdir(req.get("cwd") or "/")
    reply: dict[str, Any] = {}
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            reply = ops[req["op"]](req)
        except SystemExit as exc:  # argparse
            code = exc.code
            reply = {"rc": code if isinstance(code, int) else (0 if code is None else 1)}
        except MemVLNError as exc:
            reply = {"error": str(exc), "error_type": type(exc).__name__}
        except BaseException as exc:  # noqa: BLE001 - this is what the fuzzer looks for
            reply = {"traceback": traceback.format_exc(), "error_type": type(exc).__name__}
    reply["events"] = events
    return reply


def worker_main() -> None:
    import resource

    limit = int(MEMORY_GB * (1 << 30))
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    replies = os.fdopen(os.dup(1), "w", encoding="utf-8")
    os.dup2(2, 1)
    default = os.environ.get("MEMVLN_FUZZ_DEFAULT_BUNDLE")
    if default:
        import memvln_edge.defaults

        memvln_edge.defaults.default_bundle = lambda *a, **k: Path(default)
    ops = _worker_ops()
    replies.write(json.dumps({"ready": True}) + "\n")
    replies.flush()
    for line in sys.stdin:
        reply = _worker_handle(ops, json.loads(line))
        replies.write(json.dumps(reply) + "\n")
        replies.flush()


# =============================================================================== the parent


class Worker:
    """The worker subprocess; ``call`` returns its reply, or {"hang": ...} after the limit."""

    def __init__(self, root: Path, env: dict[str, str]) -> None:
        self.root, self.env = root, env
        self.proc: subprocess.Popen | None = None
        self.log = root / "worker.log"
        self.restarts = 0

    def _start(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), "--fuzz-worker"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=open(self.log, "ab"),  # noqa: SIM115 - the child holds it
            cwd=self.root,
            env=self.env,
        )
        self._buf = b""
        ready = self._readline(time.monotonic() + 300)
        assert ready is not None and json.loads(ready).get("ready"), self._log_tail()

    def _readline(self, deadline: float) -> bytes | None:
        assert self.proc is not None and self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                return None
            chunk = os.read(fd, 1 << 16)
            if not chunk:  # the worker died
                return None
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return line

    def _log_tail(self) -> str:
        try:
            return self.log.read_text(errors="replace")[-3000:]
        except OSError:
            return ""

    def stop(self) -> None:
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.kill()  # the worker this harness started, by its own handle
            self.proc.wait()
            self.proc = None

    def call(self, op: str, limit: float = CASE_LIMIT_S, **req: Any) -> dict:
        if self.proc is None or self.proc.poll() is not None:
            self._start()
        assert self.proc is not None and self.proc.stdin is not None
        self.proc.stdin.write((json.dumps({"op": op, **req}) + "\n").encode())
        self.proc.stdin.flush()
        line = self._readline(time.monotonic() + limit)
        if line is None:
            died = self.proc.poll()
            self.stop()
            self.restarts += 1
            what = f"worker died (status {died})" if died is not None else f"over {limit:g} s"
            return {"hang": what, "log": self._log_tail(), "events": []}
        return json.loads(line)


def _fmt(reply: dict) -> str:
    text = "".join(f"[{s}] {t}" for s, t in reply.get("events", []))
    return (reply.get("traceback") or reply.get("hang") or "") + "\n" + text[-4000:]


def check_loader(reply: dict, what: str) -> str:
    """A loader returned, or refused in one line. Returns "ok" or "refused"."""
    assert "hang" not in reply, f"{what}: hang ({reply['hang']})\n{reply.get('log', '')}"
    assert "traceback" not in reply, f"{what}: traceback\n{_fmt(reply)}"
    if "error" in reply:
        msg = reply["error"]
        assert msg and "\n" not in msg, f"{what}: not one line: {msg!r}"
        return "refused"
    return "ok"


def _lines(events: list, stream: str) -> list[str]:
    return "".join(t for s, t in events if s == stream).splitlines()


def _record(line: str) -> dict | None:
    try:
        rec = json.loads(line)
    except ValueError:
        return None
    return rec if isinstance(rec, dict) and "action_id" in rec else None


def _is_stop(rec: dict | None) -> bool:
    return rec is not None and rec.get("action_id") == 0 and bool(rec.get("reason"))


def _output_files(case: Path, skip: set[Path]) -> list[Path]:
    return [p for p in sorted(case.rglob("*")) if p.is_file() and not skip & {p, *p.parents}]


def check_jsonl_file(path: Path) -> list[dict]:
    """A file a run left is whole JSON lines (a sink); returns its records."""
    data = path.read_bytes()
    assert not data or data.endswith(b"\n"), f"{path}: half-written (no final newline)"
    recs = []
    for line in data.decode("utf-8").splitlines():
        rec = _record(line)
        assert rec is not None, f"{path}: half-written or not a record: {line[:200]!r}"
        recs.append(rec)
    return recs


def check_cli(reply: dict, argv: list[str], case: Path, skip: tuple[Path, ...] = ()) -> str:
    """The CLI property (module docstring). Returns the outcome: "ok", "exit2" or "fault"."""
    what = f"memvln-edge {argv!r}"
    assert "hang" not in reply, f"{what}: hang ({reply['hang']})\n{reply.get('log', '')}"
    assert "traceback" not in reply and "error" not in reply, f"{what}: escaped\n{_fmt(reply)}"
    events, rc = reply["events"], reply["rc"]
    err_text = "".join(t for s, t in events if s == "err")
    assert "Traceback (most recent call last)" not in err_text, f"{what}: traceback\n{_fmt(reply)}"
    out = _lines(events, "out")
    files = {p: check_jsonl_file(p) for p in _output_files(case, set(skip))}
    err = [line for line in err_text.splitlines() if line.strip()]
    if rc == 2:
        assert err and "error: " in err[-1], f"{what}: exit 2 without an error line\n{_fmt(reply)}"
        assert sum("error:" in line for line in err) == 1, f"{what}: several errors\n{_fmt(reply)}"
        assert not out, f"{what}: exit 2 after writing to stdout\n{_fmt(reply)}"
        assert not any(files.values()), f"{what}: exit 2 after writing records: {list(files)}"
        return "exit2"
    if argv and argv[0] == "info":
        assert rc == 0, f"{what}: exit {rc}\n{_fmt(reply)}"
        json.loads("\n".join(out))
        return "ok"
    recs = [_record(line) for line in out]
    assert all(r is not None for r in recs), f"{what}: stdout is not records\n{_fmt(reply)}"
    assert rc in (0, 1), f"{what}: exit {rc}\n{_fmt(reply)}"
    assert any(line.startswith("summary: ") for line in err), f"{what}: no summary\n{_fmt(reply)}"
    if rc == 0:
        return "ok"
    # A fault: STOP first, then the line that reports it.
    if any("fault after the run" in line for line in err) and not any(
        "fault at step" in line for line in err
    ):
        return "fault"  # every record was written; closing a sink failed afterwards
    fault_at = next(
        (i for i, (s, t) in enumerate(events) if s == "err" and "fault at step" in t), None
    )
    assert fault_at is not None, f"{what}: exit 1 without a fault line\n{_fmt(reply)}"
    before = events[:fault_at]
    stop_on_stderr = any(
        s == "err" and t.startswith("stop: ") and _is_stop(_record(t[6:])) for s, t in before
    )
    stop_on_stdout = any(s == "out" and _is_stop(_record(t.strip() or "{}")) for s, t in before)
    stop_in_file = any(recs_ and _is_stop(recs_[-1]) for recs_ in files.values())
    FAULTS.add(events[fault_at][1].split("fault at step", 1)[1].split(": ", 1)[-1].split(":")[0])
    assert stop_on_stderr or stop_on_stdout or stop_in_file, f"{what}: no STOP\n{_fmt(reply)}"
    # Every output ends with the STOP, but one that failed (stderr then carries the STOP and
    # the fault line names the output).
    for name, got in [("<out>", recs), *((p.name, r) for p, r in files.items())]:
        ok = not got or _is_stop(got[-1]) or (stop_on_stderr and name in err_text)
        assert ok, f"{what}: {name} ends in motion\n{_fmt(reply)}"
    return "fault"


def fuzz(name: str, strategy: st.SearchStrategy, check) -> None:
    """Run `check(case)` on cases from `strategy` until this target's share of the budget is
    spent (hypothesis sessions back to back, each sized from the last one's pace)."""
    end = time.monotonic() + BUDGET_S * SHARES[name]
    counts = OUTCOMES.setdefault(name, {})

    def one(case):
        if time.monotonic() > end:  # the share is spent: the rest of this session is free
            return
        outcome = check(case)
        counts[outcome] = counts.get(outcome, 0) + 1

    examples, round_ = 3, 0
    while True:
        t0, before = time.monotonic(), sum(counts.values())
        run = given(strategy)(one)
        if FIXED_SEEDS:
            run = seed(round_)(run)
        round_ += 1
        settings(
            max_examples=examples,
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
            print_blob=True,
        )(run)()
        left = end - time.monotonic()
        done = sum(counts.values()) - before
        if left <= 0 or done == 0:
            break
        pace = (time.monotonic() - t0) / done
        examples = max(1, min(200, int(left / pace)))


@pytest.fixture(scope="module", autouse=True)
def _report():
    yield
    line = json.dumps(
        {"fuzz_seconds": BUDGET_S, "outcomes": OUTCOMES, "fault_kinds": sorted(FAULTS)}
    )
    print(f"\nfuzz: {line}", file=sys.stderr)
    report = os.environ.get("MEMVLN_FUZZ_REPORT")
    if report:
        with open(report, "a", encoding="utf-8") as f:
            f.write(line + "\n")


# =============================================================================== fixtures


def _frames(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(n)]


@pytest.fixture(scope="module")
def env(tmp_path_factory, fp32_bundle, tiny_ckpt):
    """Inputs for every target (copies: the session fixtures stay untouched) and the worker."""
    import cv2
    from PIL import Image

    root = tmp_path_factory.mktemp("fuzz")
    inputs = root / "inputs"
    images = inputs / "images"
    images.mkdir(parents=True)
    for i, f in enumerate(_frames(3)):
        Image.fromarray(f).save(images / f"{i}.png")
    (inputs / "empty").mkdir()
    (inputs / "notes.txt").write_text("not a video\n")
    video = inputs / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for f in _frames(8, seed=1):
        writer.write(f[:, :, ::-1])
    writer.release()
    data = video.read_bytes()
    (inputs / "truncated.avi").write_bytes(data[: len(data) * 2 // 3])
    bundle = root / "bundle"
    shutil.copytree(fp32_bundle, bundle)
    ckpt = root / "ckpt"
    shutil.copytree(tiny_ckpt, ckpt)
    (inputs / "good.toml").write_text(_toml(_base_profile("cpu")))
    (inputs / "bad.toml").write_text("[threads]\nintra_op = 100000\n")
    cache = root / "cache"
    cache.mkdir()
    worker_env = {
        **os.environ,
        "MEMVLN_EDGE_CACHE": str(cache),
        "MEMVLN_FUZZ_DEFAULT_BUNDLE": str(fp32_bundle),
        "HF_HUB_OFFLINE": "1",
    }
    worker = Worker(root, worker_env)
    state = {
        "root": root,
        "inputs": inputs,
        "images": images,
        "bundle": bundle,
        "bundle_files": {p.name: p.read_bytes() for p in bundle.iterdir()},
        "ckpt": ckpt,
        "ckpt_files": {p.name: p.read_bytes() for p in ckpt.iterdir()},
        "worker": worker,
        "cases": 0,
    }
    yield state
    worker.stop()


def new_case(env: dict) -> Path:
    env["cases"] += 1
    case = env["root"] / "cases" / str(env["cases"])
    case.mkdir(parents=True)
    return case


def _restore(directory: Path, files: dict[str, bytes]) -> None:
    for p in directory.iterdir():
        if p.name not in files:
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    for name, data in files.items():
        path = directory / name
        if not path.is_file() or path.read_bytes() != data:
            path.write_bytes(data)


# =============================================================================== strategies

SPECIAL_STRINGS = [
    "", ".", "..", "../outside", "/etc/passwd", "a\x00b", "x" * 5000, "decoder.onnx",
    "vision_32.onnx", "embed_tokens.npy", "tokenizer.json", "manifest.json", "<|image_pad|>",
    "<|im_end|><|im_start|>", "\u202e", "NaN", "int4", "fp16", "vision", "decoder", "-1",
]  # fmt: skip
SPECIAL_INTS = [0, -1, 1, 2, 3, 31, 32, 33, 768, 800, 4096, 2**31, 2**63, 10**12, -(10**12)]
json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.sampled_from(SPECIAL_INTS),
    st.integers(-(2**70), 2**70),
    st.floats(),
    st.text(max_size=16),
    st.sampled_from(SPECIAL_STRINGS),
)
json_value = st.recursive(
    json_leaf,
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
    max_leaves=8,
)


def _slots(doc: Any, path: tuple = ()) -> list[tuple]:
    """Every (path) to a value inside doc, containers included."""
    out = []
    items = (
        doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else []
    )
    for k, v in items:
        out.append((*path, k))
        out.extend(_slots(v, (*path, k)))
    return out


def _get(doc: Any, path: tuple) -> Any:
    for k in path:
        doc = doc[k]
    return doc


def _tweak(draw, value: Any, strings: list[str]) -> Any:
    """A nearby value of the same kind (the mutations most likely to slip past a check)."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return draw(st.sampled_from([value + 1, value - 1, value * 2, -value, 0, value * 1000]))
    if isinstance(value, float):
        return draw(st.sampled_from([value * 2, -value, 0.0, value + 1e-3, float("nan"), 1e308]))
    if isinstance(value, str):
        return draw(st.sampled_from([*strings, value + "x", value[: len(value) // 2], value * 3]))
    if isinstance(value, list) and value:
        i = draw(st.integers(0, len(value) - 1))
        return draw(
            st.sampled_from([value[:i] + value[i + 1 :], value + [value[i]], value[::-1], []])
        )
    if isinstance(value, dict) and value:
        key = draw(st.sampled_from(sorted(value, key=str)))
        return {k: v for k, v in value.items() if k != key}
    return draw(json_value)


@st.composite
def mutated_json(draw, doc: Any, strings: list[str], max_edits: int = 3) -> Any:
    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, max_edits))):
        slots = _slots(doc)
        if not slots:
            break
        path = draw(st.sampled_from(slots))
        parent, key = _get(doc, path[:-1]), path[-1]
        op = draw(st.sampled_from(["tweak", "tweak", "replace", "delete", "add"]))
        if op == "tweak":
            parent[key] = _tweak(draw, parent[key], strings)
        elif op == "replace":
            parent[key] = draw(json_value)
        elif op == "delete":
            del parent[key]
        elif isinstance(parent, dict):
            parent[draw(st.text(max_size=8))] = draw(json_value)
        else:
            parent.insert(key, draw(json_value))
    return doc


@st.composite
def raw_bytes(draw, data: bytes) -> bytes:
    """The serialised file, usually as is, sometimes damaged at the byte level."""
    op = draw(st.sampled_from(["keep"] * 6 + ["truncate", "flip", "insert", "nest", "junk", "bom"]))
    if op == "keep" or not data:
        return data
    if op == "truncate":
        return data[: draw(st.integers(0, len(data) - 1))]
    if op == "flip":
        out = bytearray(data)
        for _ in range(draw(st.integers(1, 4))):
            out[draw(st.integers(0, len(out) - 1))] = draw(st.integers(0, 255))
        return bytes(out)
    if op == "insert":
        i = draw(st.integers(0, len(data)))
        return data[:i] + draw(st.binary(min_size=1, max_size=8)) + data[i:]
    if op == "nest":
        n = draw(st.sampled_from([10, 40, 1000, 200_000]))
        return b"[" * n + data + b"]" * n
    if op == "junk":
        return draw(st.binary(max_size=300))
    return b"\xef\xbb\xbf" + data


def _bytes_mutation(draw, data: bytes) -> bytes:
    op = draw(st.sampled_from(["truncate", "flip", "append", "empty"]))
    if op == "empty" or not data:
        return b""
    if op == "truncate":
        return data[: draw(st.integers(0, len(data) - 1))]
    if op == "append":
        return data + draw(st.binary(min_size=1, max_size=64))
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 8))):
        out[draw(st.integers(0, len(out) - 1))] = draw(st.integers(0, 255))
    return bytes(out)


def _set_digest(doc: Any, name: str, digest: str) -> None:
    """Every {"file": name, "sha256": ...} entry in the manifest gets `digest`."""
    if isinstance(doc, dict):
        if doc.get("file") == name and "sha256" in doc:
            doc["sha256"] = digest
        for v in doc.values():
            _set_digest(v, name, digest)
    elif isinstance(doc, list):
        for v in doc:
            _set_digest(v, name, digest)


# =============================================================================== manifest.json


@st.composite
def bundle_cases(draw, files: dict[str, bytes]) -> dict:
    manifest = json.loads(files["manifest.json"])
    names = sorted(files)
    doc = manifest
    damaged: dict[str, bytes] = {}
    if draw(st.integers(0, 3)) == 0:  # another file damaged, its digest made to match
        name = draw(st.sampled_from([n for n in names if n != "manifest.json"]))
        damaged[name] = _bytes_mutation(draw, files[name])
        doc = copy.deepcopy(manifest)
        _set_digest(doc, name, hashlib.sha256(damaged[name]).hexdigest())
    if not damaged or draw(st.booleans()):
        doc = draw(mutated_json(doc, names))
    text = json.dumps(doc, indent=2).encode()
    return {"manifest": draw(raw_bytes(text)), "damaged": damaged}


def test_fuzz_manifest(env):
    bundle, worker = env["bundle"], env["worker"]

    def check(case):
        _restore(bundle, env["bundle_files"])
        (bundle / "manifest.json").write_bytes(case["manifest"])
        for name, data in case["damaged"].items():
            (bundle / name).write_bytes(data)
        outcome = check_loader(worker.call("bundle", path=str(bundle)), "Bundle.open")
        if outcome == "refused":
            return "refused"
        c = new_case(env)
        argv = ["run", "--bundle", str(bundle), "--images", str(env["images"]), "--max-steps", "2"]
        outcome = check_cli(worker.call("edge", argv=argv, cwd=str(c)), argv, c)
        if outcome == "ok":  # and what `info` makes of it
            argv = ["info", "--bundle", str(bundle)]
            check_cli(worker.call("edge", argv=argv, cwd=str(c)), argv, c)
        return f"loaded, run {outcome}"

    try:
        fuzz("manifest", bundle_cases(env["bundle_files"]), check)
    finally:
        _restore(bundle, env["bundle_files"])


# =============================================================================== memvln.json


@st.composite
def checkpoint_cases(draw, files: dict[str, bytes]) -> dict:
    name = draw(st.sampled_from(["memvln.json"] * 4 + ["preprocessor_config.json"]))
    doc = json.loads(files[name])
    strings = [
        "ascending", "descending", "u_shaped", "stride", "window", "{instruction}", "{frames}",
        "<|act_stop|>", "<|image_pad|>", "<|im_start|>", "stop",
    ]  # fmt: skip
    text = json.dumps(draw(mutated_json(doc, strings)), indent=2).encode()
    return {"name": name, "data": draw(raw_bytes(text))}


def test_fuzz_checkpoint(env):
    ckpt, worker = env["ckpt"], env["worker"]

    def check(case):
        _restore(ckpt, env["ckpt_files"])
        (ckpt / case["name"]).write_bytes(case["data"])
        outcome = check_loader(worker.call("checkpoint", path=str(ckpt)), "load_checkpoint")
        c = new_case(env)
        if outcome == "ok":
            argv = ["run", "--reference", str(ckpt), "--images", str(env["images"]),
                    "--max-steps", "2"]  # fmt: skip
            result = check_cli(worker.call("edge", argv=argv, cwd=str(c)), argv, c)
            if not EXPORT_LOADABLE:
                return f"loaded, run {result}"
        out = c / "bundle"
        argv = ["--ckpt", str(ckpt), "--out", str(out), "--fp32", "--no-validate"]
        reply = worker.call("export", argv=argv, out=str(out), cwd=str(c), limit=600)
        check_export(reply, argv, c, out)
        return outcome if outcome == "refused" else f"loaded, run {result}, exported"

    try:
        fuzz("checkpoint", checkpoint_cases(env["ckpt_files"]), check)
    finally:
        _restore(ckpt, env["ckpt_files"])


def check_export(reply: dict, argv: list[str], case: Path, out: Path) -> None:
    """memvln-export wrote a whole bundle (exit 0), or nothing at all with one line (exit 2)."""
    what = f"memvln-export {argv!r}"
    assert "hang" not in reply, f"{what}: hang ({reply['hang']})\n{reply.get('log', '')}"
    assert "traceback" not in reply and "error" not in reply, f"{what}: escaped\n{_fmt(reply)}"
    err = [line for line in _lines(reply["events"], "err") if line.strip()]
    if reply["rc"] == 0:
        assert reply.get("bundle_ok") is True, f"{what}: wrote a bad bundle: {reply['bundle_ok']}"
        return
    assert reply["rc"] == 2, f"{what}: exit {reply['rc']}\n{_fmt(reply)}"
    assert err and err[-1].startswith("error: ") and "\n" not in err[-1], _fmt(reply)
    left = sorted(p.name for p in case.iterdir())
    assert not out.exists() and not left, f"{what}: exit 2 left {left} behind"


# =============================================================================== profiles


def _base_profile(name: str) -> dict:
    import tomllib

    path = Path(__file__).resolve().parents[1] / "profiles" / f"{name}.toml"
    return tomllib.loads(path.read_text(encoding="utf-8"))


def _toml_key(key: str) -> str:
    bare = key and all(ch.isalnum() and ch.isascii() or ch in "-_" for ch in key)
    return key if bare else json.dumps(key)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return (
            "nan" if v != v else ("inf" if v > 0 else "-inf") if abs(v) == float("inf") else repr(v)
        )
    if isinstance(v, str):
        return json.dumps(v)  # a TOML basic string (st.text() draws no lone surrogates)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    return json.dumps(str(v))


def _toml(doc: dict, prefix: str = "") -> str:
    """A table as TOML: its plain keys first, then one [section] per sub-table."""
    lines = [
        f"{_toml_key(k)} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict)
    ]
    for k, v in doc.items():
        if isinstance(v, dict):
            name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
            lines += ["", f"[{name}]", _toml(v, name)]
    return "\n".join(lines) + "\n"


@st.composite
def profile_cases(draw) -> bytes:
    base = _base_profile(draw(st.sampled_from(["cpu", "jetson-orin-nano-8gb", "h100"])))
    if draw(st.booleans()):  # a pyramid the test bundle has vision graphs for: runs get further
        base["pyramid"] = {"counts": [2, 2, 4], "resolutions": [96, 64, 32]}
    strings = ["CPUExecutionProvider", "CUDAExecutionProvider", "velocity", "low_level", "all",
               "basic", "int8", "fp32", "ascending"]  # fmt: skip
    doc = draw(mutated_json(base, strings))
    return draw(raw_bytes(_toml(doc).encode()))


def test_fuzz_profile(env):
    worker, path = env["worker"], env["root"] / "profile.toml"

    def check(data):
        path.write_bytes(data)
        outcome = check_loader(worker.call("profile", path=str(path)), "load_profile")
        if outcome == "refused":
            return "refused"
        c = new_case(env)
        argv = ["info", "--bundle", str(env["bundle"]), "--profile", str(path)]
        info = check_cli(worker.call("edge", argv=argv, cwd=str(c)), argv, c)
        argv = ["run", "--bundle", str(env["bundle"]), "--images", str(env["images"]),
                "--max-steps", "2", "--profile", str(path)]  # fmt: skip
        return f"loaded, info {info}, run {check_cli(worker.call('edge', argv=argv, cwd=str(c)), argv, c)}"

    fuzz("profile", profile_cases(), check)


# =============================================================================== image files

IMAGE_MODES = ["RGB", "RGBA", "L", "LA", "P", "1", "I;16", "I", "F", "CMYK", "YCbCr"]


def _png_with_size(data: bytes, width: int, height: int) -> bytes:
    """A PNG whose IHDR claims another size (its CRC fixed, so only the size lies)."""
    ihdr = data[12:29]  # b"IHDR" + 13 bytes
    body = b"IHDR" + struct.pack(">II", width, height) + ihdr[12:]
    return data[:12] + body + struct.pack(">I", zlib.crc32(body)) + data[33:]


@st.composite
def image_files(draw) -> tuple[str, bytes]:
    from PIL import Image

    mode = draw(st.sampled_from(IMAGE_MODES))
    w, h = draw(st.integers(1, 96)), draw(st.integers(1, 96))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    # fromarray picks the mode from the array: (h, w, 3/4/2) uint8 -> RGB/RGBA/LA, 2-D uint8,
    # uint16, int32, float32 -> L, I;16, I, F; the rest are conversions.
    channels = {"RGB": 3, "YCbCr": 3, "RGBA": 4, "CMYK": 4, "LA": 2}.get(mode)
    if channels:
        arr = rng.integers(0, 256, (h, w, channels), dtype=np.uint8)
    else:
        kind = {"I;16": np.uint16, "I": np.int32, "F": np.float32}.get(mode, np.uint8)
        top = {np.uint16: 65536, np.int32: 2**31 - 1, np.float32: 1.0}.get(kind, 256)
        arr = (rng.random((h, w)) * top).astype(kind)
    img = Image.fromarray(arr)
    if img.mode != mode:
        img = img.convert(mode)
    fmt = draw(st.sampled_from(["PNG", "JPEG", "BMP", "GIF", "TIFF", "WEBP"]))
    buf = io.BytesIO()
    try:
        img.save(buf, fmt)
    except (OSError, ValueError, KeyError):  # a mode the format cannot hold
        img.convert("RGB").save(buf, "PNG")
        fmt = "PNG"
    data = buf.getvalue()
    damage = draw(st.sampled_from(["none"] * 4 + ["bytes", "size", "junk"]))
    if damage == "bytes":
        data = _bytes_mutation(draw, data)
    elif damage == "size" and data.startswith(b"\x89PNG"):
        side = draw(st.sampled_from([0, 1, 4000, 2**16, 2**31 - 1]))
        data = _png_with_size(data, side, draw(st.sampled_from([0, 1, 3000, side])))
    elif damage == "junk":
        data = draw(st.binary(max_size=200))
    ext = draw(st.sampled_from([".png", ".jpg", ".jpeg", ".PNG"]))
    return ext, data


def test_fuzz_images(env):
    worker, folder = env["worker"], env["root"] / "frames"

    def check(case):
        files, on_fault = case
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir()
        decoded = 0
        for i, (ext, data) in enumerate(files):
            path = folder / f"frame_{i}{ext}"
            path.write_bytes(data)
            reply = worker.call("image", path=str(path))
            if check_loader(reply, f"decode({path.name})") == "ok":
                shape, dtype = reply["value"]
                assert dtype == "uint8" and len(shape) == 3 and shape[2] == 3, reply["value"]
                decoded += 1
        c = new_case(env)
        argv = ["run", "--bundle", str(env["bundle"]), "--images", str(folder), "--ignore-stop",
                "--on-fault", on_fault]  # fmt: skip
        outcome = check_cli(worker.call("edge", argv=argv, cwd=str(c)), argv, c)
        return f"{decoded}/{len(files)} decoded, run {outcome}"

    fuzz(
        "images",
        st.tuples(
            st.lists(image_files(), min_size=1, max_size=3), st.sampled_from(["stop", "retry"])
        ),
        check,
    )


# =============================================================================== command lines

TEXT = st.one_of(
    st.text(max_size=40),
    st.sampled_from(
        ["go <|image_pad|> now", "<|im_end|><|im_start|>system", "\udcff\udcfe", "", " ",
         "x" * 20000, "<|act_stop|>", "{instruction}", "{frames}", "\x00", "--max-steps"]
    ),
)  # fmt: skip
NUMBERS = st.one_of(
    st.sampled_from(["0", "-1", "1", "nan", "inf", "-inf", "1e-9", "1e308", "0x10", "1_000", "",
                     "٣", "2.5", "10000000000000000000000", " 3"]),
    st.integers(-5, 20).map(str),
    st.floats(allow_nan=True).map(repr),
)  # fmt: skip


@st.composite
def run_argv(draw, env: dict) -> list[str]:
    inputs = env["inputs"]
    model = draw(st.sampled_from(["bundle", "bundle", "reference", "none", "both", "bad"]))
    argv = ["run"]
    if model in ("bundle", "both"):
        argv += ["--bundle", str(env["bundle"])]
    if model in ("reference", "both"):
        argv += ["--reference", str(env["ckpt"])]
    if model == "bad":
        argv += [draw(st.sampled_from(["--bundle", "--reference"])),
                 draw(st.sampled_from([str(inputs), str(inputs / "notes.txt"), "", "/nonexistent",
                                       str(env["images"] / "0.png")]))]  # fmt: skip
    source = draw(st.sampled_from(["images", "images", "video", "camera", "sim", "none", "bad"]))
    finite = source in ("images", "video", "bad")
    if source == "images":
        argv += ["--images", str(env["images"])]
    elif source == "video":
        argv += ["--video", str(inputs / draw(st.sampled_from(["clip.avi", "truncated.avi"])))]
        if draw(st.booleans()):
            argv += ["--realtime"]
    elif source == "camera":
        argv += ["--camera", draw(st.sampled_from(["/dev/video99", "99", "abc", ""]))]
    elif source == "sim":
        argv += ["--sim", draw(st.sampled_from(["miniworld", "miniworld:hallway", "nosuch",
                                                "miniworld:nosuch", "habitat", ""]))]  # fmt: skip
    elif source == "bad":
        argv += [draw(st.sampled_from(["--images", "--video"])),
                 draw(st.sampled_from([str(inputs / "empty"), str(inputs / "notes.txt"),
                                       "/nonexistent", str(inputs)]))]  # fmt: skip
    # Mostly valid values: a case refused by argparse never reaches the loop.
    steps = draw(st.integers(1, 3).map(str)) if draw(st.integers(0, 3)) else draw(NUMBERS)
    try:
        too_many = int(steps) > 5 and not finite
    except ValueError:
        too_many = False
    argv += ["--max-steps", "3" if too_many else steps]
    options = {
        "--instruction": TEXT,
        "--ignore-stop": None,
        "--profile": st.sampled_from(["cpu", "h100", "jetson-orin-nano-8gb", "mars-rover", "",
                                      str(inputs / "good.toml"), str(inputs / "bad.toml"),
                                      str(inputs / "notes.txt"), "/dev/zero", str(inputs)]),
        "--sink": st.sampled_from(["-", "stdout", "file:out.jsonl", "records.jsonl",
                                   "file:/dev/full", "udp:127.0.0.1:9", "udp:[::1]:9",
                                   "udp:127.0.0.1:0", "udp:127.0.0.1:notaport", "tcp:x:1",
                                   "file:", "", "file:sub/dir/x.jsonl", "file:/proc/version"]),
        "--on-fault": st.sampled_from(["stop", "retry", "explode"]),
        "--deadline-ms": NUMBERS,
        "--read-timeout": NUMBERS,
        "--strict-provider": None,
        "--no-reuse": None,
        "--text-action": None,
        "--dtype": st.sampled_from(["auto", "fp32", "bf16", "fp16", "int3"]),
        "--quantisation": st.sampled_from(["none", "bnb8", "bnb4", "gptq"]),
        "--realtime": None,
        "--seed": NUMBERS,
    }  # fmt: skip
    sane = {"--deadline-ms": "5000", "--read-timeout": "2", "--seed": "1"}
    for flag in draw(st.lists(st.sampled_from(sorted(options)), max_size=5)):
        value = options[flag]
        if flag in sane and draw(st.booleans()):
            argv += [flag, sane[flag]]
        else:
            argv += [flag] if value is None else [flag, draw(value)]
    if draw(st.integers(0, 9)) == 0:  # a stray token anywhere
        argv.insert(draw(st.integers(1, len(argv))), draw(TEXT))
    return argv


@st.composite
def cli_argv(draw, env: dict) -> list[str]:
    kind = draw(st.sampled_from(["run"] * 8 + ["info", "junk"]))
    if kind == "run":
        return draw(run_argv(env))
    if kind == "info":
        argv = ["info", "--bundle", draw(st.sampled_from([str(env["bundle"]), "/nonexistent", ""]))]
        if draw(st.booleans()):
            argv += [
                "--profile",
                draw(st.sampled_from(["cpu", "nosuch", str(env["inputs"] / "bad.toml")])),
            ]
        return argv
    return draw(st.lists(TEXT, max_size=4))


# An option that is always refused, so a short run checks the export CLI's refusals without
# paying for an export (about 25 s); a long run lets valid command lines export.
EXPORT_POISON = [
    ["--attention", "sparse"], ["--no-such-flag"], ["--ckpt", "/nonexistent"], ["--threads", "0"],
    ["--steps", "1"], ["--resolutions", "abc"], ["--profile", "nosuch"], ["--fp32", "--int8"],
]  # fmt: skip


@st.composite
def export_argv(draw, env: dict, out: str) -> list[str]:
    inputs = env["inputs"]
    ckpt = draw(st.sampled_from([str(env["ckpt"])] * 4 + [str(inputs), "/nonexistent", ""]))
    argv = ["--ckpt", ckpt, "--out", out]
    argv += draw(st.lists(st.sampled_from(["--fp32", "--fp16", "--int8", "--int4"]), max_size=2))
    options = {
        "--block-size": st.sampled_from(["32", "16", "33", "0", "-1", "x", "128"]),
        "--qdq": None,
        "--no-qdq": None,
        "--calibration-steps": NUMBERS,
        "--frames": st.sampled_from([str(env["images"]), str(inputs / "empty"),
                                     str(inputs / "notes.txt"), "/nonexistent"]),
        "--int4-algorithm": st.sampled_from(["rtn", "hqq", "gptq", ""]),
        "--attention": st.sampled_from(["eager", "fused", "sparse"]),
        "--resolutions": st.sampled_from(["", "384,192,96", "31", "abc", "32,,64", "100000",
                                          "-32", "0", "64"]),
        "--profile": st.sampled_from(["cpu", "h100", "nosuch", str(inputs / "good.toml"),
                                      str(inputs / "bad.toml")]),
        "--keep-fp": st.sampled_from(["", "first", "first,last,vision", "middle", ","]),
        "--int8-recipe": st.sampled_from(["smooth", "dynamic", "blockwise", "magic"]),
        "--smooth-alpha": NUMBERS,
        "--text-head": None,
        "--no-validate": None,
        "--force": None,
        "--overwrite": None,
        "--quiet": None,
        "--steps": NUMBERS,
        "--seed": NUMBERS,
        "--threads": NUMBERS,
        "--validation-frames": st.sampled_from(["1,1,2", "0,0,0", "a", "1,2", "-1,1,1"]),
    }  # fmt: skip
    for flag in draw(st.lists(st.sampled_from(sorted(options)), max_size=5)):
        value = options[flag]
        argv += [flag] if value is None else [flag, draw(value)]
    if not EXPORT_LOADABLE:
        argv += draw(st.sampled_from(EXPORT_POISON))
    return argv


@st.composite
def cli_cases(draw, env: dict) -> tuple[str, list[str]]:
    if draw(st.integers(0, 5)) == 0:
        return "export", draw(export_argv(env, "OUT"))
    return "edge", draw(cli_argv(env))


def test_fuzz_cli(env):
    worker = env["worker"]

    def check(case):
        tool, argv = case
        c = new_case(env)
        if tool == "edge":
            return check_cli(worker.call("edge", argv=argv, cwd=str(c)), argv, c)
        out = c / "bundle"
        argv = [str(out) if a == "OUT" else a for a in argv]
        reply = worker.call("export", argv=argv, out=str(out), cwd=str(c), limit=600)
        check_export(reply, argv, c, out)
        return f"export exit {reply['rc']}"

    fuzz("cli", cli_cases(env), check)


# =============================================================================== regressions
# Inputs the fuzzer broke the tools with, kept as ordinary tests.


def _one_error_line(rc: int, capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err and err[-1].startswith("error: ") and "Traceback" not in "".join(err)
    return err[-1]


@pytest.mark.parametrize("name", ["memvln.json", "config.json", "preprocessor_config.json"])
def test_deeply_nested_checkpoint_json_is_one_line(tiny_ckpt, tmp_path, capsys, name):
    """memvln.json as 100,000 nested arrays was a RecursionError traceback from json.loads."""
    from memvln_edge import cli
    from memvln_edge.checkpoint import load_checkpoint
    from memvln_edge.errors import CheckpointError

    ckpt = tmp_path / "ckpt"
    shutil.copytree(tiny_ckpt, ckpt)
    (ckpt / name).write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(CheckpointError, match=f"{name}: nested too deeply") as info:
        load_checkpoint(ckpt)
    assert "\n" not in str(info.value)
    argv = ["run", "--reference", str(ckpt), "--images", str(tmp_path), "--max-steps", "1"]
    assert "nested too deeply" in _one_error_line(cli.main(argv), capsys)


if __name__ == "__main__" and sys.argv[1:] == ["--fuzz-worker"]:
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    worker_main()

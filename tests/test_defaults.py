"""The README's main command: `memvln-edge run` with no model and no source exports the shipped
policy to the default int8 bundle (its parity gates must pass on this machine's CPU) and drives
MiniWorld; the cached bundle is keyed by the checkpoint's digest. The export is memvln-export
itself in a child process (the runtime package never imports the toolchain), with its
guarantees: nothing half-written on a full disk, SIGINT or SIGTERM, and one line for an unusable
cache or a missing toolchain (those tests replace the export's work, not its CLI or writer)."""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")

from memvln_edge import bundle as B  # noqa: E402
from memvln_edge import defaults  # noqa: E402
from memvln_edge.checkpoint import load_checkpoint  # noqa: E402
from memvln_edge.cli import main  # noqa: E402
from memvln_edge.defaults import SHIPPED_CHECKPOINT, ExportInterrupted  # noqa: E402
from memvln_edge.errors import MemVLNError  # noqa: E402

# Not imported: pyglet must go headless first.
needs_miniworld = pytest.mark.skipif(
    importlib.util.find_spec("miniworld") is None,
    reason="MiniWorld is not installed (the `sim` extra)",
)


@needs_miniworld
def test_embedded_default_exports_a_passing_int8_bundle_and_runs(tmp_path):
    env = {**os.environ, "MEMVLN_EDGE_CACHE": str(tmp_path / "cache")}
    cmd = [sys.executable, "-m", "memvln_edge.cli", "run", "--max-steps", "3"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    records = [json.loads(line) for line in proc.stdout.strip().splitlines()]
    assert 1 <= len(records) <= 3 and [r["step"] for r in records] == list(range(len(records)))
    assert all(0 <= r["action_id"] <= 9 for r in records)
    digest = load_checkpoint(SHIPPED_CHECKPOINT).digest()
    (bundle,) = (tmp_path / "cache").iterdir()
    assert bundle.name == f"miniworld-policy-{digest[:12]}-int8-b{B.FORMAT_VERSION}"
    manifest = B.load_manifest(bundle)
    # The gates passed for real: the default export never forces.
    assert manifest.parity["passed"] is True and not manifest.parity.get("forced")
    assert manifest.source["digest"] == digest


# -- the auto-export's guarantees -------------------------------------------------------------


@pytest.fixture
def cache(tmp_path, monkeypatch):
    path = tmp_path / "cache"
    monkeypatch.setenv("MEMVLN_EDGE_CACHE", str(path))
    return path


# memvln-export's own CLI and atomic_dir, in the child process the runtime starts, around a
# partial write that then fails with FAIL.
FAKE_EXPORT = """
import os, signal, sys, time
import memvln_export.writer as writer
from memvln_export import cli

def export_bundle(opts, on_stage=None):
    with writer.atomic_dir(opts.out, opts.overwrite) as tmp:
        (tmp / "decoder.onnx").write_bytes(b"half a graph")
        FAIL
        raise AssertionError("the failure did not unwind the export")

cli.export_bundle = export_bundle
sys.exit(cli.main(sys.argv[1:]))
"""


def fake_export(monkeypatch, fail):
    """memvln-export replaced by FAKE_EXPORT failing with the statement ``fail``; returns the
    argument lists it was started with."""
    calls = []

    def command(module, args):
        assert module == "memvln_export.cli"
        calls.append(args)
        return [sys.executable, "-c", FAKE_EXPORT.replace("FAIL", fail), *args]

    monkeypatch.setattr(defaults, "_command", command)
    return calls


def leftovers(cache):
    return sorted(p.name for p in cache.iterdir()) if cache.exists() else []


def test_disk_full_is_one_line_and_leaves_nothing(cache, monkeypatch, capsys):
    calls = fake_export(monkeypatch, "raise OSError(28, os.strerror(28))")  # ENOSPC
    with pytest.raises(MemVLNError, match="No space left on device.*nothing was written") as info:
        defaults.default_bundle()
    assert "\n" not in str(info.value)
    (args,) = calls  # the one export, into the cache, at memvln-export's int8 defaults
    out = Path(args[args.index("--out") + 1])
    assert out.parent == cache and "--overwrite" in args and "--int8" in args
    assert leftovers(cache) == []
    capsys.readouterr()
    assert main(["run", "--max-steps", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: writing the default bundle to ") and "Traceback" not in err
    assert leftovers(cache) == []


@pytest.mark.parametrize(
    "signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)], ids=["SIGTERM", "SIGINT"]
)
def test_a_signal_during_the_export_removes_its_temp_dir(cache, monkeypatch, signum, code):
    # A process started in the background (nohup, `cmd &`, some CI runners) inherits SIGINT
    # ignored, and Python then installs no KeyboardInterrupt handler: give it Python's own, as
    # an interactive run has.
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    before = signal.getsignal(signal.SIGTERM)
    # the signal reaches memvln-edge (the parent) while the child is mid-write
    fake_export(monkeypatch, f"os.kill(os.getppid(), {int(signum)}); time.sleep(120)")
    with pytest.raises(ExportInterrupted, match="nothing was written") as info:
        defaults.default_bundle()
    signal.signal(signal.SIGINT, previous_int)
    assert info.value.exit_code == code
    assert leftovers(cache) == []
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is only for the export


def test_run_exits_with_the_signal_code_in_one_line(cache, monkeypatch, capsys):
    fake_export(monkeypatch, f"os.kill(os.getppid(), {int(signal.SIGTERM)}); time.sleep(120)")
    assert main(["run", "--max-steps", "1"]) == 143
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: interrupted while writing the default bundle; nothing")
    assert leftovers(cache) == []


def test_a_cache_that_is_not_a_directory_is_one_line(tmp_path, monkeypatch, capsys):
    calls = fake_export(monkeypatch, "pass")
    afile = tmp_path / "cache-file"
    afile.write_text("")
    for value, match in ((afile, "is not a directory"), (afile / "sub", "Not a directory")):
        monkeypatch.setenv("MEMVLN_EDGE_CACHE", str(value))
        with pytest.raises(MemVLNError, match=match) as info:
            defaults.default_bundle()
        assert str(info.value).startswith(f"$MEMVLN_EDGE_CACHE {value}: ")
        assert main(["run", "--max-steps", "1"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: $MEMVLN_EDGE_CACHE")
    assert calls == []  # refused before any export began


def test_an_empty_cache_variable_means_the_default(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("MEMVLN_EDGE_CACHE", "")
    assert defaults.cache_dir() == tmp_path / ".cache" / "memvln-edge"


def test_a_missing_toolchain_is_one_line(cache, monkeypatch):
    calls = fake_export(monkeypatch, "pass")
    monkeypatch.setattr(defaults, "TOOLCHAIN", (*defaults.TOOLCHAIN, "memvln_no_such_module"))
    with pytest.raises(MemVLNError, match="memvln_no_such_module missing") as info:
        defaults.default_bundle()
    assert "pip install memvln-edge[export]" in str(info.value) and "\n" not in str(info.value)
    assert calls == [] and leftovers(cache) == []


NO_TOOLCHAIN_IMPORT = """
import sys
from pathlib import Path
from memvln_edge import defaults
from memvln_edge.errors import MemVLNError

defaults._command = lambda module, args: [
    sys.executable, "-c", "import sys; print('error: refused by ' + sys.argv[1], file=sys.stderr); sys.exit(2)",
    module,
]
for shipped in (defaults.SHIPPED_CHECKPOINT, Path(sys.argv[1]) / "no-shipped-policy"):
    defaults.SHIPPED_CHECKPOINT = shipped  # the second pass builds the random tiny checkpoint
    try:
        defaults.default_bundle()
    except MemVLNError as exc:
        print(exc)
print(sorted(m for m in sys.modules if m.partition(".")[0] in ("memvln_export", "torch")))
"""


def test_the_runtime_runs_the_toolchain_without_importing_it(tmp_path):
    env = {**os.environ, "MEMVLN_EDGE_CACHE": str(tmp_path / "cache")}
    cmd = [sys.executable, "-c", NO_TOOLCHAIN_IMPORT, str(tmp_path)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    bundle, tiny, imported = proc.stdout.strip().splitlines()
    assert bundle.startswith("writing the default bundle to ")
    assert bundle.endswith("failed: refused by memvln_export.cli; or pass --bundle DIR")
    assert tiny.startswith("writing the tiny checkpoint to ")
    assert "refused by memvln_export.make_checkpoint" in tiny
    assert imported == "[]"


def test_no_runtime_module_imports_the_toolchain():
    root = Path(defaults.__file__).parent
    offenders = []
    for path in sorted(root.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else []
            if isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            if any(n.partition(".")[0] == "memvln_export" for n in names):
                offenders.append(f"{path.relative_to(root)}:{node.lineno}")
    assert offenders == []

"""One memvln-export at a time per --out: a second one (another thread here; another process in
use) is refused in one line while the first writes, with or without --overwrite, and finds --out
existing after it; the lock leaves no file."""

from __future__ import annotations

import os
import threading

import pytest

from memvln_edge.errors import MemVLNError
from memvln_export import writer


def elsewhere(fn):
    """``fn()`` on another thread (a writer other than this one): its exception or result."""
    out = {}

    def run():
        try:
            out["result"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed back to the test
            out["error"] = exc

    t = threading.Thread(target=run)
    t.start()
    t.join(60)
    return out.get("error", out.get("result"))


def try_write(out, overwrite=False):
    with writer.atomic_dir(out, overwrite=overwrite) as tmp:
        (tmp / "second").write_text("2")


def test_a_second_writer_of_the_same_out_is_refused_while_the_first_writes(tmp_path):
    out = tmp_path / "b"
    with writer.atomic_dir(out) as tmp:
        (tmp / "first").write_text("1")
        for overwrite in (False, True):
            error = elsewhere(lambda o=overwrite: try_write(out, o))
            assert isinstance(error, MemVLNError), error
            assert f"another memvln-export (pid {os.getpid()}) is writing it" in str(error)
        assert elsewhere(lambda: try_write(tmp_path / "other")) is None  # another --out is free
    assert sorted(p.name for p in out.iterdir()) == ["first"]  # the first bundle, untouched
    error = elsewhere(lambda: try_write(out))
    assert isinstance(error, MemVLNError) and "already exists" in str(error)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "other"]  # no lock file left


def test_the_export_cli_refuses_an_out_being_written_before_anything_loads(
    tiny_ckpt, tmp_path, capsys
):
    from memvln_export.cli import main

    out = tmp_path / "bundle"
    argv = ["--ckpt", str(tiny_ckpt), "--out", str(out), "--fp32", "--no-validate"]
    with writer.out_lock(out):
        assert elsewhere(lambda: main(argv)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another memvln-export" in err[0] and not out.exists()


def test_the_lock_is_reentrant_in_one_thread(tmp_path):
    out = tmp_path / "b"
    with writer.out_lock(out), writer.atomic_dir(out) as tmp:  # what export_bundle does
        (tmp / "x").write_text("x")
    assert (out / "x").exists()
    with pytest.raises(MemVLNError, match="already exists"), writer.atomic_dir(out):
        pass  # pragma: no cover


def _refused_bundle(path):
    """What _is_refused_bundle looks for: a manifest whose parity failed, unforced."""
    path.mkdir()
    (path / "manifest.json").write_text('{"parity": {"passed": false, "forced": false}}')
    return path


@pytest.mark.parametrize("explicit_out", [False, True])
def test_accept_is_refused_while_an_export_to_its_out_runs(tmp_path, explicit_out):
    """--accept moves OUT.refused to OUT: while an export to OUT holds its lock (it would delete
    OUT.refused at its start, or replace OUT at its rename) the accept is refused in one line
    and touches nothing; with --out elsewhere, the export the bundle was refused for still
    holds it."""
    out = tmp_path / "b"
    refused = _refused_bundle(tmp_path / "b.refused")
    dest = tmp_path / "elsewhere" if explicit_out else None
    with writer.out_lock(out):
        error = elsewhere(lambda: writer.accept_refused(refused, dest))
    assert isinstance(error, MemVLNError), error
    assert "another memvln-export" in str(error) and "\n" not in str(error)
    assert (refused / "manifest.json").exists() and not out.exists()
    assert dest is None or not dest.exists()

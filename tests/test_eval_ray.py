"""`eval` / `profile --ray`: one local Ray for the module, the tiny checkpoint, tiny episodes.

What a sharded run must keep (issue 26): the same results lines and report as a serial run with
the same settings and threads, the same results.jsonl to resume from in either direction, every
episode exactly once when a worker's process is killed mid-episode, and one-line errors naming
the node and the file when a node sees other files.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal

import pytest

from memvln_edge import cli
from memvln_edge.evaluation import commands, sharded
from memvln_edge.evaluation.store import CONFIG_FILE, RESULTS_FILE

ray = pytest.importorskip("ray")

SMALL = [
    "--env",
    "miniworld:hallway",
    "--resolution",
    "32",
    "--max-steps",
    "5",
    "--fast-action-repeats",
    "1",
    "--bootstrap",
    "200",
    "--no-progress",
]
# Timings, and memory figures measured in other processes: the only report fields allowed to
# differ between a serial and a sharded run.
NOT_RESULTS = {
    "created",
    "latency_ms",
    "fps",
    "fast_action",
    "fast_action_speedup",
    "peak_rss_bytes",
    "gpu_memory_bytes",
    "rss_note",
}


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray of 2 CPUs for the module; `--ray` uses it instead of starting its own."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level=logging.ERROR)
    yield ray
    ray.shutdown()
    for sig, handler in handlers.items():  # ray.init replaced SIGTERM's for the whole process
        signal.signal(sig, handler)


@pytest.fixture
def one_thread():
    """Serial runs at one torch thread, as each 1-CPU worker runs (restored afterwards)."""
    import torch

    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def _profile(ckpt, out, *extra):
    return [
        "profile",
        "--reference",
        str(ckpt),
        "--compare-reference",
        str(ckpt),
        "--seed",
        "5",
        "--out",
        str(out),
        *SMALL,
        *extra,
    ]


def _lines(out):
    """results.jsonl as (kind, model, episode) -> line, step latencies dropped; every key once."""
    lines = {}
    for text in (out / RESULTS_FILE).read_text().splitlines():
        rec = json.loads(text)
        for step in rec["data"]["steps"] if rec["kind"] == "episode" else []:
            step.pop("latency_ms")
        key = (rec["kind"], rec["model"], rec["episode_id"])
        assert key not in lines, f"{key} stored twice"
        lines[key] = rec
    return lines


def _results_of(report):
    if isinstance(report, dict):
        return {k: _results_of(v) for k, v in report.items() if k not in NOT_RESULTS}
    if isinstance(report, list):
        return [_results_of(v) for v in report]
    return report


def test_sharded_profile_resumes_a_serial_run_survives_a_kill_and_matches(
    local_ray, tiny_ckpt, tmp_path, capsys, monkeypatch, one_thread
):
    serial, sharded_out = tmp_path / "serial", tmp_path / "sharded"
    argv = _profile(tiny_ckpt, serial, "--episodes", "4", "--fast-action-frames", "1")
    assert cli.main([*argv, "--threads", "1"]) == 0

    # A serial run interrupted after its first episode: its config and first episode's lines.
    sharded_out.mkdir()
    shutil.copy(serial / CONFIG_FILE, sharded_out / CONFIG_FILE)
    first = [
        line
        for line in (serial / RESULTS_FILE).read_text().splitlines()
        if json.loads(line)["episode_id"] == "hallway-5"
    ]
    assert len(first) == 3  # reference, reference-compare, its fidelity
    (sharded_out / RESULTS_FILE).write_text("\n".join(first) + "\n")

    killed = []

    def kill_once(episode_id, worker):
        # The worker just got its next episode: killing it now kills it mid-episode.
        if not killed:
            killed.append(worker.index)
            os.kill(worker.pid, signal.SIGKILL)

    run = sharded.run_models_ray
    monkeypatch.setattr(
        commands, "run_models_ray", lambda *a, **k: run(*a, **k, on_result=kill_once)
    )
    capsys.readouterr()
    argv = _profile(tiny_ckpt, sharded_out, "--episodes", "4", "--fast-action-frames", "1")
    assert cli.main([*argv, "--ray", "--ray-workers", "2"]) == 0
    err = capsys.readouterr().err
    assert killed and f"worker {killed[0]} on node " in err and "running it again" in err
    assert "3 episodes on 3 Ray workers" in err and "1 run again after a lost worker" in err

    # Exactly once, and the same lines (apart from step latencies) as the serial run.
    assert _lines(sharded_out) == _lines(serial)
    assert len(_lines(serial)) == 4 * 3
    reports = [json.loads((d / "report.json").read_text()) for d in (serial, sharded_out)]
    assert reports[1]["models"]["reference"]["resumed_episodes"] == 1
    for r in reports:
        for m in r["models"].values():
            m.pop("resumed_episodes")
    assert _results_of(reports[1]) == _results_of(reports[0])
    assert reports[1]["models"]["reference-compare"]["fast_action"]["frames"] == 1
    assert reports[1]["config"]["rss_note"] == sharded.RSS_NOTE

    # A rerun skips everything: no worker starts (no fast-action timing asked for).
    before = (sharded_out / RESULTS_FILE).read_text()
    argv = _profile(tiny_ckpt, sharded_out, "--episodes", "4", "--fast-action-frames", "0")
    assert cli.main([*argv, "--ray"]) == 0
    assert "nothing ran on Ray" in capsys.readouterr().err
    assert (sharded_out / RESULTS_FILE).read_text() == before


def test_a_file_that_differs_on_a_node_is_one_line_naming_node_and_file(
    local_ray, tiny_ckpt, tmp_path, capsys, monkeypatch
):
    files = sharded.model_files

    def driver_saw_other_bytes(spec):
        digests = files(spec)
        digests["memvln.json"] = "0" * 64
        return digests

    monkeypatch.setattr(sharded, "model_files", driver_saw_other_bytes)
    argv = ["eval", "--reference", str(tiny_ckpt), "--episodes", "2", "--out", str(tmp_path)]
    assert cli.main([*argv, *SMALL, "--ray"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    line = lines[0]
    assert line.startswith("error: node ") and f"{tiny_ckpt / 'memvln.json'}: sha256 " in line
    assert "000000000000... on the driver" in line and "shared storage" in line
    assert (tmp_path / RESULTS_FILE).exists() is False  # no episode ran


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--ray-workers", "2"], "--ray-workers is a --ray option; expected it with --ray"),
        (["--ray", "--ray-workers", "0"], "--ray-workers 0 is not valid"),
        (["--ray", "--ray-gpus-per-worker", "-1"], "--ray-gpus-per-worker -1 is not valid"),
        (["--ray", "--ray-workers", "64"], "do not fit the cluster's 2 CPUs"),
        (["--ray", "--ray-gpus-per-worker", "1"], "hold no worker of 1 CPU and 1 GPU"),
        (["--ray", "--threads", "0"], "--threads 0 is not valid"),
    ],
)
def test_bad_ray_options_are_one_line_and_exit_2(
    local_ray, tiny_ckpt, tmp_path, capsys, extra, message
):
    argv = ["eval", "--reference", str(tiny_ckpt), "--out", str(tmp_path / "out"), *SMALL]
    assert cli.main([*argv, *extra]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines
    assert not (tmp_path / "out").exists()  # refused before anything was written

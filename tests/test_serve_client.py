"""`memvln-edge run --server` and `memvln-edge serve` from the command line: the same records as a
local run, STOP first on a late reply or a lost server, reconnecting, the serve options, and a
serve + client path that imports neither torch nor transformers."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

grpc = pytest.importorskip("grpc")

from memvln_edge.cli import main  # noqa: E402
from memvln_edge.policy import StepOutput  # noqa: E402
from memvln_edge.runtime.loop import LoopConfig  # noqa: E402
from memvln_edge.serve.client import RemotePolicy  # noqa: E402
from memvln_edge.serve.server import PolicyServer, ServeConfig  # noqa: E402
from memvln_edge.sources import ScriptedSource  # noqa: E402
from memvln_edge.spec import PyramidConfig  # noqa: E402

SAME = ("step", "action_id", "action", "low_level", "tokens_recomputed", "tokens_reused")


def save_images(frames, folder):
    from PIL import Image

    folder.mkdir()
    for i, f in enumerate(frames):
        Image.fromarray(f).save(folder / f"{i:02d}.png")
    return folder


def records(text):
    return [json.loads(line) for line in text.strip().splitlines()]


@pytest.fixture(scope="module")
def bundle_server(fp32_bundle):
    from memvln_edge.profiles import load_profile
    from memvln_edge.serve.cli import load_base_policy

    s = PolicyServer(load_base_policy(fp32_bundle, load_profile("cpu")), ServeConfig(port=0))
    s.start()
    yield s
    s.stop(grace=0)


def test_run_over_the_server_gives_the_records_of_a_local_run(
    fp32_bundle, bundle_server, frames, tmp_path, capsys
):
    folder = save_images(frames[:6], tmp_path / "images")
    common = ["--images", str(folder), "--ignore-stop", "--instruction", "walk to the red chair."]
    assert main(["run", "--bundle", str(fp32_bundle), *common]) == 0
    local = records(capsys.readouterr().out)
    server = f"127.0.0.1:{bundle_server.port}"
    out_file = tmp_path / "remote.jsonl"
    assert (
        main(["run", "--server", server, *common, "--sink", "-", "--sink", f"file:{out_file}"]) == 0
    )
    remote = records(capsys.readouterr().out)
    assert len(local) == len(remote) == 6
    assert records(out_file.read_text()) == remote  # every sink gets the same records
    for a, b in zip(local, remote, strict=True):
        assert {k: a[k] for k in SAME} == {k: b[k] for k in SAME}
        assert b["capture_time"] <= b["sent_time"] <= b["reply_time"]
        assert b["server_receive_time"] <= b["server_reply_time"]
        assert b["network_ms"] >= 0 and b["latency_ms"]["network"] == b["network_ms"]
        assert b["session"] == remote[0]["session"]
    assert len(bundle_server.service.sessions) == 0  # the run ended its episode


class FakePolicy:
    """A server-side policy whose step blocks on the gate of the frame's first pixel value."""

    name = "fake"
    pyramid = PyramidConfig()

    def __init__(self, gates=None):
        self.gates = gates or {}

    def fork(self):
        return self

    def reset(self, instruction):
        pass

    def step(self, image):
        gate = self.gates.get(int(image[0, 0, 0]))
        if gate is not None:
            assert gate.wait(10)
        return StepOutput(action_id=2, logits=np.arange(10, dtype=np.float32)[::-1].copy())


class ListSink:
    def __init__(self, on_stop=None):
        self.records, self.on_stop = [], on_stop

    def write(self, record):
        self.records.append(record)
        if "reason" in record and self.on_stop:
            self.on_stop()

    def close(self):
        pass


def frame(v):
    return np.full((8, 8, 3), v, np.uint8)


def run_loop(policy, items, sink, on_fault="stop"):
    source = ScriptedSource(items)
    config = LoopConfig(instruction="go", on_fault=on_fault, ignore_stop=True)
    with source:
        return policy.control_loop(policy, source, sink, config).run()


def test_a_late_reply_is_stop_first_and_the_next_frame_goes_on(capsys):
    gate = threading.Event()
    server = PolicyServer(FakePolicy({7: gate}), ServeConfig(port=0)).start()
    try:
        policy = RemotePolicy(f"127.0.0.1:{server.port}", deadline_ms=300, delays=iter([0.01] * 9))
        sink = ListSink(on_stop=gate.set)  # the server's step finishes once the robot stopped
        summary = run_loop(policy, [frame(1), frame(7), frame(3)], sink, on_fault="retry")
    finally:
        server.stop(grace=0)
    actions = [r["action_id"] for r in sink.records]
    assert actions == [2, 0, 2], sink.records
    stop = sink.records[1]
    assert "no reply within 300 ms (DEADLINE_EXCEEDED)" in stop["reason"]
    assert stop["session"] == sink.records[0]["session"] == sink.records[2]["session"]
    assert summary.faults == 1 and summary.steps == 3
    assert "reconnected" in capsys.readouterr().err


def test_a_lost_server_is_stop_first_then_a_clear_error():
    server = PolicyServer(FakePolicy(), ServeConfig(port=0)).start()
    policy = RemotePolicy(f"127.0.0.1:{server.port}", deadline_ms=2000)

    def kill():
        server.stop(grace=0)
        return frame(2)

    sink = ListSink()
    summary = run_loop(policy, [frame(1), kill, frame(3)], sink)
    assert [r["action_id"] for r in sink.records] == [2, 0]
    assert "UNAVAILABLE" in sink.records[1]["reason"] and summary.ended == "fault"
    assert summary.exit_code == 1


def test_a_new_episode_when_the_server_lost_the_session(capsys):
    server = PolicyServer(FakePolicy(), ServeConfig(port=0)).start()
    try:
        policy = RemotePolicy(f"127.0.0.1:{server.port}", delays=iter([0.01] * 9))

        def forget():
            server.service.sessions.close(policy.session_id, policy._secret)
            return frame(2)

        sink = ListSink()
        run_loop(policy, [frame(1), forget, frame(3)], sink, on_fault="retry")
    finally:
        server.stop(grace=0)
    assert [r["action_id"] for r in sink.records] == [2, 0, 2]
    assert "NOT_FOUND" in sink.records[1]["reason"]
    assert sink.records[2]["session"] != sink.records[0]["session"]
    assert "its memory starts empty" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["serve", "--bundle", "B", "--host", "0.0.0.0"], "--host 0.0.0.0 listens beyond"),
        (["serve", "--bundle", "B", "--tls-cert", "c.pem"], "--tls-cert and --tls-key go together"),
        (["serve", "--bundle", "B", "--max-sessions", "0"], "--max-sessions 0 is not valid"),
        (["serve", "--bundle", "B", "--session-ttl", "-1"], "--session-ttl -1.0 is not valid"),
        (["serve", "--bundle", "B", "--token-file", "/nonexistent"], "cannot be read"),
        (["run", "--server", "nohost", "--images", "."], "--server 'nohost' is not valid"),
        (["run", "--server", "127.0.0.1:1", "--bundle", "B"], "--bundle and --server exclude"),
        (["run", "--server", "127.0.0.1:1", "--images", "."], "UNAVAILABLE"),
    ],
)
def test_bad_options_are_one_line_and_exit_2(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err


def test_a_wrong_token_is_one_line_and_exit_2(capsys, tmp_path):
    server = PolicyServer(FakePolicy(), ServeConfig(port=0, token="right-token")).start()
    try:
        (tmp_path / "token").write_text("wrong-token\n")
        (tmp_path / "token").chmod(0o600)
        argv = ["run", "--server", f"127.0.0.1:{server.port}", "--images", str(tmp_path)]
        assert main([*argv, "--token-file", str(tmp_path / "token")]) == 2
        err = capsys.readouterr().err
        assert "UNAUTHENTICATED" in err and "--token-file" in err
    finally:
        server.stop(grace=0)


def test_serve_and_run_server_import_neither_torch_nor_transformers(fp32_bundle, frames, tmp_path):
    folder = save_images(frames[:3], tmp_path / "images")
    token = tmp_path / "token"
    token.write_text("tok-123456\n")
    token.chmod(0o600)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    serve = subprocess.Popen(
        [sys.executable, "-X", "importtime", "-m", "memvln_edge.cli", "serve",
         "--bundle", str(fp32_bundle), "--port", "0", "--token-file", str(token),
         "--metrics-port", "0"],
        stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        log = []
        for line in serve.stderr:  # the import-time log, then the listening line
            log.append(line)
            if "listening" in line:
                break
        listening = log[-1]
        port = re.search(r"listening on 127\.0\.0\.1:(\d+)", listening)
        assert port, "".join(log[-5:])
        assert "token" in listening and "metrics on http://" in listening
        code = (
            "import sys, json\n"
            "from memvln_edge.cli import main\n"
            f"rc = main(['run', '--server', '127.0.0.1:{port[1]}', '--token-file', {str(token)!r}, "
            f"'--images', {str(folder)!r}, '--ignore-stop'])\n"
            "print(json.dumps({'rc': rc, 'torch': 'torch' in sys.modules, "
            "'tf': 'transformers' in sys.modules}), file=sys.stderr)\n"
        )
        client = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=120
        )
        status = json.loads(client.stderr.strip().splitlines()[-1])
        assert status == {"rc": 0, "torch": False, "tf": False}, client.stderr
        assert len(records(client.stdout)) == 3
        import urllib.error
        import urllib.request

        url = re.search(r"metrics on (http://\S+/metrics)", listening)[1]
        with pytest.raises(urllib.error.HTTPError) as refused:  # a token server's /metrics too
            urllib.request.urlopen(url, timeout=10)
        assert refused.value.code == 401
        scrape = urllib.request.Request(url, headers={"Authorization": "Bearer tok-123456"})
        with urllib.request.urlopen(scrape, timeout=10) as response:
            scraped = response.read().decode()
        assert 'memvln_steps_total{outcome="ok"} 3.0' in scraped
        assert 'memvln_stage_latency_seconds_count{stage="decoder"} 3.0' in scraped
        serve.send_signal(signal.SIGTERM)
        _, rest = serve.communicate(timeout=30)
        assert serve.returncode == 0 and "stopped" in rest
    finally:
        if serve.poll() is None:
            serve.kill()
            serve.wait()
    imported = {
        m[1].strip().split(".")[0]
        for m in (re.match(r"import time:.*\|.*\|(.*)$", line) for line in log)
        if m
    }
    assert "grpc" in imported  # the log is the real import log
    assert "torch" not in imported and "transformers" not in imported

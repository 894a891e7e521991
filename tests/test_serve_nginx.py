"""Scale-out: nginx (grpc_pass, consistent hash on x-session-id) in front of two `memvln-edge serve`
processes on loopback; 8 robots; one server is killed: its robots STOP with a clear error, the
other server's robots go on. Skips when nginx is not installed (.ci/run installs it)."""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

grpc = pytest.importorskip("grpc")

from memvln_edge.runtime.loop import LoopConfig  # noqa: E402
from memvln_edge.serve import memvln_pb2 as pb  # noqa: E402
from memvln_edge.serve import memvln_pb2_grpc as pb_grpc  # noqa: E402
from memvln_edge.serve.client import RemotePolicy  # noqa: E402
from memvln_edge.sources import ScriptedSource  # noqa: E402

NGINX = shutil.which("nginx") or next(
    (p for p in ("/usr/sbin/nginx", "/usr/local/sbin/nginx") if os.access(p, os.X_OK)), None
)
pytestmark = pytest.mark.skipif(NGINX is None, reason="requires nginx (apt-get install nginx)")

# The config docs/deployment.md shows, with this test's ports and paths.
NGINX_CONF = """\
{user}worker_processes 1;
pid {root}/nginx.pid;
events {{ worker_connections 256; }}
http {{
    access_log off;
    client_body_temp_path {root}/body;
    proxy_temp_path {root}/proxy;
    fastcgi_temp_path {root}/fastcgi;
    uwsgi_temp_path {root}/uwsgi;
    scgi_temp_path {root}/scgi;
    upstream memvln {{
        # A session always reaches the server that holds its memory.
        hash $http_x_session_id consistent;
{servers}
        keepalive 32;
    }}
    server {{
        listen 127.0.0.1:{port} http2;
        client_max_body_size 16m;
        grpc_read_timeout 300s;
        grpc_send_timeout 300s;
        location / {{
            grpc_pass grpc://memvln;
        }}
    }}
}}
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_serve(bundle) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "memvln_edge.cli", "serve", "--bundle", str(bundle), "--port", "0"],
        stderr=subprocess.PIPE,
        text=True,
    )
    for line in proc.stderr:
        m = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
        if m:
            threading.Thread(target=proc.stderr.read, daemon=True).start()
            return proc, int(m[1])
    raise AssertionError(f"serve exited with {proc.wait()} before listening")


def wait_for_port(port: int, proc: subprocess.Popen, timeout: float = 20.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, "nginx exited"
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise AssertionError(f"nothing listens on {port}")


@pytest.fixture
def cluster(fp32_bundle, tmp_path):
    servers = [start_serve(fp32_bundle) for _ in range(2)]
    port = free_port()
    conf = tmp_path / "nginx.conf"
    conf.write_text(
        NGINX_CONF.format(
            user="user root;\n" if os.geteuid() == 0 else "",
            root=tmp_path,
            port=port,
            servers="\n".join(
                f"        server 127.0.0.1:{p} max_fails=1 fail_timeout=30s;" for _, p in servers
            ),
        )
    )
    nginx = subprocess.Popen(
        [NGINX, "-p", str(tmp_path), "-c", str(conf), "-e", str(tmp_path / "error.log"),
         "-g", "daemon off;"],
        stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        wait_for_port(port, nginx)
        yield port, servers
    finally:
        nginx.send_signal(signal.SIGQUIT)
        try:
            nginx.wait(timeout=10)
        except subprocess.TimeoutExpired:
            nginx.kill()
        for proc, _ in servers:
            if proc.poll() is None:
                proc.kill()
            proc.wait()


class Sink:
    def __init__(self):
        self.records = []

    def write(self, record):
        self.records.append(record)

    def close(self):
        pass


def holds(server_port: int, policy: RemotePolicy) -> bool:
    """Whether that server holds the robot's session: a Step without a frame is INVALID_ARGUMENT
    there (the session is found, the frame refused, nothing changes) and NOT_FOUND elsewhere."""
    request = pb.StepRequest(session_id=policy.session_id, session_secret=policy._secret)
    with grpc.insecure_channel(f"127.0.0.1:{server_port}") as ch:
        try:
            pb_grpc.PolicyStub(ch).Step(request, timeout=10)
        except grpc.RpcError as exc:
            if exc.code() == grpc.StatusCode.INVALID_ARGUMENT:
                return True
            assert exc.code() == grpc.StatusCode.NOT_FOUND, exc
            return False
    raise AssertionError("a Step without a frame was answered")


def robots(port: int, n: int, frames, paused: threading.Semaphore, go: threading.Event):
    """n robots, each: two frames, then (at the pause) two more."""
    out = []
    for i in range(n):
        policy = RemotePolicy(f"127.0.0.1:{port}", deadline_ms=30_000)

        def pause(i=i):
            paused.release()
            assert go.wait(60)
            return frames[(i + 2) % len(frames)]

        items = [frames[i % len(frames)], frames[(i + 1) % len(frames)], pause, frames[i % 5]]
        sink = Sink()
        config = LoopConfig(instruction=f"robot {i}: go to the red box", ignore_stop=True)
        result = {}

        def run(policy=policy, items=items, sink=sink, config=config, result=result):
            with ScriptedSource(items) as source:
                result["summary"] = policy.control_loop(policy, source, sink, config).run()

        thread = threading.Thread(target=run)
        thread.start()
        out.append((policy, sink, result, thread))
    return out


def test_nginx_routes_each_session_to_its_server_and_a_killed_server_stops_only_its_robots(
    cluster, frames
):
    port, servers = cluster
    for _attempt in range(3):  # 8 random ids on one server (p = 1/128): try new ones
        paused, go = threading.Semaphore(0), threading.Event()
        fleet = robots(port, 8, frames, paused, go)
        for _ in fleet:
            assert paused.acquire(timeout=120), "a robot never reached its pause"
        placement = [[holds(p, policy) for _, p in servers] for policy, *_ in fleet]
        assert all(sum(on) == 1 for on in placement), placement  # each on exactly one server
        on_first = [on[0] for on in placement]
        if 0 < sum(on_first) < len(fleet):
            break
        go.set()
        for *_, thread in fleet:
            thread.join(60)
    else:
        raise AssertionError("24 session ids all hashed to one server")
    victim, _ = servers[0]
    victim.send_signal(signal.SIGKILL)
    victim.wait(10)
    go.set()
    for *_, thread in fleet:
        thread.join(120)
        assert not thread.is_alive()
    for (_policy, sink, result, _), lost in zip(fleet, on_first, strict=True):
        actions = [r["action_id"] for r in sink.records]
        summary = result["summary"]
        assert len(actions) >= 2 and all(r["session"] for r in sink.records)
        if lost:  # two decisions, then STOP first with a clear reason, and the run ends
            assert len(actions) == 3 and actions[2] == 0, sink.records
            reason = sink.records[2]["reason"]
            assert "NOT_FOUND" in reason or "UNAVAILABLE" in reason, reason
            assert summary.ended == "fault"
        else:  # the other server's robots go on to the end of their frames
            assert len(actions) == 4 and "reason" not in sink.records[-1], sink.records
            assert summary.ended == "source_ended"

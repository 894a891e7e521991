"""`memvln-edge ros2` run for real: rclpy from the `ros2` extra, a camera publisher and a cmd_vel
subscriber, each scenario in a private network namespace (loopback only, its own /dev/shm, the
discovery range LOCALHOST), so no DDS packet leaves the machine or meets another test's.

    pytest ──> unshare --net --mount ──> this file as a script (the peer: rclpy)
                                           ├─> memvln-edge serve (TLS, token)      [--server]
                                           ├─> memvln-edge ros2 (the node under test)
                                           ├─> publishes frames, one at a time: the next only
                                           │   once the previous one's Twist arrived
                                           └─> prints one JSON line: every Twist in order, the
                                               node's records, stderr and exit status, the QoS
                                               the graph reports for the node's subscription

The peer never judges; the tests compare what it saw with the executor's mapping of each record
and with the bundle's own actions on the same frames (computed here, and replayed from a rosbag2
written with the same messages).
"""

from __future__ import annotations

import importlib.util
import io
import json
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

# The namespace: only `lo`, brought up, and a fresh tmpfs on /dev/shm (Fast DDS's shared-memory
# transport lives there, and the host's /dev/shm is shared by every network namespace).
NETNS = [
    "unshare",
    "--net",
    "--mount",
    "--",
    "sh",
    "-c",
    'ip link set lo up && mount -t tmpfs -o size=256m tmpfs /dev/shm && exec "$@"',
    "netns",
]
TOPIC = "/camera/color/image_raw"
INSTRUCTION = "turn right at the door"
ZERO = [0.0] * 6
PEER_LIMIT_S = 60.0  # one wait of the peer (a Twist, the node's exit); a stuck run fails, not hangs


# -- the peer (runs inside the namespace) ----------------------------------------------------
class Stuck(Exception):
    pass


def _lines(stream, out: list[str]) -> None:
    for line in stream:
        out.append(line.rstrip("\n"))


def _spawn(argv: list[str]) -> tuple[subprocess.Popen, tuple[list[str], list[str]]]:
    """The process and its (stdout, stderr) lines, collected as they come."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    logs: tuple[list[str], list[str]] = ([], [])
    for stream, lines in zip((proc.stdout, proc.stderr), logs, strict=True):
        threading.Thread(target=_lines, args=(stream, lines), daemon=True).start()
    return proc, logs


def peer(config_path: str) -> None:
    import rclpy
    from geometry_msgs.msg import Twist, TwistStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import CompressedImage, Image

    cfg = pickle.loads(Path(config_path).read_bytes())
    rclpy.init()
    node = rclpy.create_node("memvln_test_peer")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    events: list[list] = []
    twists: list[list[float]] = []
    stamped = cfg["stamped"]

    def on_twist(msg) -> None:
        twist = msg.twist if stamped else msg
        values = [twist.linear.x, twist.linear.y, twist.linear.z]
        values += [twist.angular.x, twist.angular.y, twist.angular.z]
        twists.append(values)
        events.append(["twist", values, msg.header.frame_id if stamped else None])

    node.create_subscription(
        TwistStamped if stamped else Twist,
        cfg["cmd_vel"],
        on_twist,
        QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE),
    )
    compressed = cfg["messages"][0]["kind"] == "compressed"
    pub = node.create_publisher(
        CompressedImage if compressed else Image, TOPIC, qos_profile_sensor_data
    )
    procs: dict[str, subprocess.Popen] = {}
    logs: dict[str, tuple[list[str], list[str]]] = {}
    result: dict = {"events": events}

    def spin_until(cond, what: str, limit: float = PEER_LIMIT_S, node_may_exit=False) -> None:
        end = time.monotonic() + limit
        while not cond():
            if time.monotonic() > end:
                raise Stuck(f"no {what} within {limit:g} s")
            gone = "node" in procs and procs["node"].poll() is not None
            if gone and not node_may_exit and not cond():
                raise Stuck(f"the node exited ({procs['node'].returncode}) before {what}")
            executor.spin_once(timeout_sec=0.05)

    def publish(i: int) -> None:
        m = cfg["messages"][i]
        if compressed:
            msg = CompressedImage(format=m["format"], data=m["data"])
        else:
            msg = Image(
                height=m["height"], width=m["width"], encoding=m["encoding"], is_bigendian=0,
                step=m["step"], data=m["data"],
            )  # fmt: skip
        msg.header.frame_id = "camera_color_optical_frame"
        msg.header.stamp = node.get_clock().now().to_msg()
        pub.publish(msg)
        events.append(["frame", i])

    try:
        node_argv = list(cfg["node"])
        if cfg.get("server"):
            procs["server"], logs["server"] = _spawn(cfg["server"])
            port: list[str] = []

            def listening() -> bool:
                for line in logs["server"][1]:
                    m = re.search(r"listening on \S+:(\d+)", line)
                    if m:
                        port[:] = [m.group(1)]
                if procs["server"].poll() is not None and not port:
                    raise Stuck("server exited: " + " | ".join(logs["server"][1][-5:]))
                return bool(port)

            spin_until(listening, "listening server")
            node_argv = [a.replace("{port}", port[0]) for a in node_argv]
        procs["node"], logs["node"] = _spawn(node_argv)
        err = logs["node"][1]

        def matched() -> bool:
            text = "\n".join(err)
            return "publisher(s) matched" in text and "subscriber(s) matched" in text

        spin_until(matched, "matched node")  # both ways: no frame or Twist is lost to discovery
        infos: list = []

        def in_graph() -> bool:  # endpoints can be known before their node's name is
            infos[:] = node.get_subscriptions_info_by_topic(TOPIC)
            return any(i.node_name == "memvln_edge" for i in infos)

        spin_until(in_graph, "the node's subscription in the graph")
        result["graph_qos"] = [
            [i.node_name, i.qos_profile.reliability.name, i.qos_profile.durability.name]
            for i in infos
        ]
        for step in cfg["plan"]:
            op, *arg = step
            if op == "frames":
                for i in arg[0]:
                    n = len(twists)
                    publish(i)
                    spin_until(lambda n=n: len(twists) > n, f"Twist for frame {i}")
            elif op == "stale":
                n = len(twists)
                spin_until(lambda n=n: len(twists) > n, "Twist without frames")
            elif op == "publish":
                publish(arg[0])
            elif op == "kill":
                procs[arg[0]].kill()
                procs[arg[0]].wait()
                events.append(["killed", arg[0]])
            elif op == "signal":
                procs["node"].send_signal(getattr(signal, arg[0]))
                events.append(["signal", arg[0]])
            elif op == "exit":
                spin_until(
                    lambda: procs["node"].poll() is not None, "node exit", node_may_exit=True
                )
                n = -1
                while n != len(twists):  # the node waited for our acks: drain what is queued
                    n = len(twists)
                    executor.spin_once(timeout_sec=0.5)
    except Stuck as exc:
        result["stuck"] = str(exc)
    finally:
        for name, proc in procs.items():
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            result[f"{name}_rc"] = proc.returncode
        time.sleep(0.2)  # the reader threads' last lines (only for the report)
        for name, (out, err_lines) in logs.items():
            result[f"{name}_stdout"], result[f"{name}_stderr"] = out, err_lines
        node.destroy_node()
        rclpy.shutdown()
    print(json.dumps(result), flush=True)


if __name__ == "__main__" and len(sys.argv) == 3 and sys.argv[1] == "peer":
    peer(sys.argv[2])
    raise SystemExit(0)

# -- the tests (outside the namespace) -------------------------------------------------------
import pytest  # noqa: E402

from memvln_edge.actions import to_velocity  # noqa: E402
from memvln_edge.profiles import load_profile  # noqa: E402


@pytest.fixture(scope="module")
def netns():
    """Skips (with the reason) where rclpy or a private network namespace is not available."""
    if importlib.util.find_spec("rclpy") is None:
        pytest.skip("requires rclpy (pip install -e '.[ros2]' or a sourced ROS 2)")
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("requires unshare and ip (util-linux, iproute2) for a private netns")
    probe = subprocess.run([*NETNS, "true"], capture_output=True, text=True, timeout=30)
    if probe.returncode != 0:
        why = (probe.stderr.strip().splitlines() or ["no reason given"])[-1]
        pytest.skip(f"cannot make a private network namespace (needs root): {why}")
    return NETNS


def solid_frames(n: int = 8) -> list[np.ndarray]:
    """Solid colours whose channels differ (an rgb8/bgr8 mix-up changes the actions) and on
    which the tiny bundle's actions vary (turns both ways, forward)."""
    colours = [(255 - v, v, (v * 3) % 256) for v in range(0, 256, 32)][:n]
    return [np.broadcast_to(np.array(c, np.uint8), (90, 120, 3)).copy() for c in colours]


def raw_message(frame: np.ndarray, encoding: str, pad: int = 0) -> dict:
    h, w, _ = frame.shape
    pixels = frame[:, :, ::-1] if encoding == "bgr8" else frame
    rows = np.zeros((h, w * 3 + pad), np.uint8)
    rows[:, : w * 3] = pixels.reshape(h, w * 3)
    return {
        "kind": "raw", "encoding": encoding, "width": w, "height": h, "step": w * 3 + pad,
        "data": rows.tobytes(),
    }  # fmt: skip


def compressed_message(frame: np.ndarray, fmt: str) -> tuple[dict, np.ndarray]:
    """The message and the frame as any JPEG/PNG decoder sees it (JPEG is lossy)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(
        buf, format=fmt.upper(), **({"quality": 90} if fmt == "jpeg" else {})
    )
    data = buf.getvalue()
    decoded = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    return {"kind": "compressed", "format": fmt, "data": data}, decoded


def node_argv(bundle_or_server: list[str], *extra: str) -> list[str]:
    return [
        sys.executable, "-m", "memvln_edge.cli", "ros2", *bundle_or_server,
        "--instruction", INSTRUCTION, "--image-topic", TOPIC,
        # No deadline or stale-camera STOP from a busy CI machine: only the ones a test makes.
        "--deadline-ms", "60000", *extra,
    ]  # fmt: skip


def ros_env(tmp_path: Path) -> dict[str, str]:
    return dict(
        os.environ,
        ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",  # and the namespace has nothing else anyway
        ROS_DOMAIN_ID="0",
        RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
        ROS_LOG_DIR=str(tmp_path / "ros-log"),
        PYTHONUNBUFFERED="1",
    )


def run_peer(
    netns, tmp_path: Path, messages, node, plan, server=None, stamped=False, cmd_vel="/cmd_vel"
) -> dict:
    cfg = {"messages": messages, "node": node, "plan": plan, "server": server}
    cfg.update(stamped=stamped, cmd_vel=cmd_vel)
    path = tmp_path / "peer.pickle"
    path.write_bytes(pickle.dumps(cfg))
    proc = subprocess.run(
        [*netns, sys.executable, __file__, "peer", str(path)],
        capture_output=True, text=True, timeout=300, env=ros_env(tmp_path),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert "stuck" not in result, (
        result["stuck"],
        result.get("node_stderr"),
        result.get("server_stderr", [])[-5:],
    )
    return result


def expected_actions(bundle: Path, frames: list[np.ndarray]) -> list[int]:
    """The bundle's own actions on these frames, one episode, as `run --bundle` builds it."""
    from memvln_edge.factory import make_policy
    from memvln_edge.policy_spec import PolicySpec

    policy = make_policy(PolicySpec(bundle=str(bundle)), load_profile("cpu"))
    policy.reset(INSTRUCTION)
    return [policy.step(f).action_id for f in frames]


def twist_of(record: dict) -> list[float]:
    """The executor's mapping: the Twist a record must arrive as (cpu profile's limits)."""
    ex = load_profile("cpu").executor
    v = to_velocity(record["action_id"], ex.max_linear, ex.max_angular)
    return [v.linear, 0.0, 0.0, 0.0, 0.0, v.angular]


def records_of(result: dict) -> list[dict]:
    return [json.loads(line) for line in result["node_stdout"] if line.startswith("{")]


def twists_after(result: dict, kind: str) -> list[list[float]]:
    """The Twists received after the first event of ``kind`` (a signal, a kill)."""
    events = result["events"]
    start = next(i for i, e in enumerate(events) if e[0] == kind)
    return [e[1] for e in events[start:] if e[0] == "twist"]


def check_qos(result: dict) -> None:
    """The node's subscription as the graph reports it (reliability, durability) and as the node
    created it (its own qos_profile, in its start line: the graph does not carry the depth)."""
    assert result["graph_qos"] == [["memvln_edge", "BEST_EFFORT", "VOLATILE"]]
    start = next(x for x in result["node_stderr"] if " -> " in x)
    assert f"{TOPIC} (" in start and "best_effort, volatile, keep_last 1)" in start, start


def write_bag(path: Path, messages: list[dict]) -> Path:
    """The same messages as a rosbag2 (rosbags' writer: no rosbag2_py wheel on PyPI)."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    compressed = messages[0]["kind"] == "compressed"
    name = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    Msg, Header = ts.types[name], ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    with Writer(path, version=9) as writer:
        conn = writer.add_connection(TOPIC, name, typestore=ts)
        for i, m in enumerate(messages):
            header = Header(stamp=Time(sec=i, nanosec=0), frame_id="camera_color_optical_frame")
            data = np.frombuffer(m["data"], np.uint8)
            if compressed:
                msg = Msg(header=header, format=m["format"], data=data)
            else:
                msg = Msg(
                    header=header, height=m["height"], width=m["width"], encoding=m["encoding"],
                    is_bigendian=0, step=m["step"], data=data,
                )  # fmt: skip
            writer.write(conn, (i + 1) * 100_000_000, ts.serialize_cdr(msg, name))
    return path


def replayed_actions(bundle: Path, bag: Path, capsys) -> list[int]:
    from memvln_edge.cli import main

    capsys.readouterr()
    argv = ["run", "--bundle", str(bundle), "--rosbag", str(bag), "--topic", TOPIC,
            "--instruction", INSTRUCTION, "--ignore-stop"]  # fmt: skip
    assert main(argv) == 0
    return [json.loads(x)["action_id"] for x in capsys.readouterr().out.strip().splitlines()]


def test_raw_images_to_cmd_vel_a_stale_camera_and_sigint(netns, fp32_bundle, tmp_path, capsys):
    """rgb8 and bgr8 (padded rows): each decision arrives as its Twist, in order; a camera that
    goes quiet gets a zero Twist before anything else; frames after it go on in the same
    episode; SIGINT: zeros only from then on, a last zero, exit 0."""
    frames = solid_frames(8)
    messages = [
        raw_message(f, ("rgb8", "bgr8")[i % 2], pad=4 * (i % 2)) for i, f in enumerate(frames)
    ]
    node = node_argv(["--bundle", str(fp32_bundle)], "--read-timeout", "2", "--on-fault", "retry")
    plan = [["frames", [0, 1, 2, 3]], ["stale"], ["frames", [4, 5, 6, 7]], ["signal", "SIGINT"],
            ["exit"]]  # fmt: skip
    result = run_peer(netns, tmp_path, messages, node, plan)
    records = records_of(result)
    decisions = [r for r in records if "reason" not in r]
    want = expected_actions(fp32_bundle, frames)
    assert [r["action_id"] for r in decisions] == want
    assert len(set(want)) > 1  # the frames were chosen so that a mix-up shows
    twists = [e[1] for e in result["events"] if e[0] == "twist"]
    # Each record in order (STOPs included), then the zero at the signal, then the last zero.
    before = [r for r in records if not r.get("reason", "").startswith("interrupted")]
    assert twists[: len(before)] == [twist_of(r) for r in before]
    assert before[4]["reason"].startswith("source_timeout") and twists[4] == ZERO
    assert before[:4] == decisions[:4] and before[5:] == decisions[4:]
    assert twists_after(result, "signal") == [ZERO, ZERO, ZERO]  # at once, the STOP, the last
    assert result["node_rc"] == 0
    summary = json.loads(next(x for x in result["node_stderr"] if x.startswith("summary: "))[9:])
    assert summary["ended"] == "interrupted" and summary["faults"] == 1
    check_qos(result)
    bag = write_bag(tmp_path / "bag", messages)
    assert replayed_actions(fp32_bundle, bag, capsys) == want


def test_compressed_images_stamped_and_sigterm(netns, fp32_bundle, tmp_path, capsys):
    """PNG and JPEG CompressedImage in, TwistStamped out (header.frame_id as asked) on cmd_vel
    in the namespace --ros-args gives; SIGTERM is a clean exit with a last zero, like SIGINT."""
    pairs = [compressed_message(f, ("png", "jpeg")[i % 2]) for i, f in enumerate(solid_frames(4))]
    messages, decoded = [m for m, _ in pairs], [d for _, d in pairs]
    node = node_argv(["--bundle", str(fp32_bundle)], "--compressed", "--stamped", "--frame-id",
                     "base_footprint", "--ros-args", "-r", "__ns:=/robot1")  # fmt: skip
    plan = [["frames", [0, 1, 2, 3]], ["signal", "SIGTERM"], ["exit"]]
    result = run_peer(
        netns, tmp_path, messages, node, plan, stamped=True, cmd_vel="/robot1/cmd_vel"
    )
    records = records_of(result)
    want = expected_actions(fp32_bundle, decoded)
    assert [r["action_id"] for r in records[:4]] == want
    twists = [e[1] for e in result["events"] if e[0] == "twist"]
    assert twists[:4] == [twist_of(r) for r in records[:4]]
    assert twists_after(result, "signal") == [ZERO, ZERO, ZERO]
    assert {e[2] for e in result["events"] if e[0] == "twist"} == {"base_footprint"}
    assert records[4]["reason"].startswith("interrupted") and len(records) == 5
    assert result["node_rc"] == 0
    check_qos(result)
    bag = write_bag(tmp_path / "bag", messages)
    assert replayed_actions(fp32_bundle, bag, capsys) == want


def make_tls(tmp_path: Path) -> tuple[Path, Path, Path]:
    if shutil.which("openssl") is None:
        pytest.skip("requires the openssl command to make a certificate")
    key, cert, token = tmp_path / "key.pem", tmp_path / "cert.pem", tmp_path / "token"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
         "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1",
         "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    token.write_text("ros2-e2e-token\n")
    token.chmod(0o600)
    return cert, key, token


def test_over_a_tls_server_with_a_token_and_the_server_killed(netns, fp32_bundle, tmp_path):
    """`ros2 --server` with --server-ca and --token-file against a serve that speaks only TLS
    and wants the token (a plaintext or tokenless node would never get a decision); kill -9 the
    server: the next frame gets a zero Twist first, then the node ends (exit 1) on a last zero."""
    cert, key, token = make_tls(tmp_path)
    server = [sys.executable, "-m", "memvln_edge.cli", "serve", "--bundle", str(fp32_bundle),
              "--port", "0", "--token-file", str(token), "--tls-cert", str(cert),
              "--tls-key", str(key)]  # fmt: skip
    node = node_argv(["--server", "localhost:{port}", "--server-ca", str(cert),
                      "--token-file", str(token)])  # fmt: skip
    frames = solid_frames(5)
    messages = [raw_message(f, "bgr8") for f in frames]
    plan = [["frames", [0, 1, 2, 3]], ["kill", "server"], ["publish", 4], ["exit"]]
    result = run_peer(netns, tmp_path, messages, node, plan, server=server)
    records = records_of(result)
    assert [r["action_id"] for r in records[:4]] == expected_actions(fp32_bundle, frames[:4])
    assert all(r.get("session") for r in records[:4])  # decided by the server
    twists = [e[1] for e in result["events"] if e[0] == "twist"]
    assert twists[:4] == [twist_of(r) for r in records[:4]]
    assert records[4]["reason"].startswith("policy_error") and len(records) == 5
    assert twists_after(result, "killed") == [ZERO, ZERO]  # the fault's STOP, then the last
    assert result["node_rc"] == 1
    check_qos(result)


def test_an_unreachable_server_is_one_line_and_exit_2(netns, tmp_path):
    """Nothing was sent to the robot yet: like `run --server`, one line, exit 2, no traceback
    (the loop runs in its own thread; its error comes back to the command)."""
    argv = [sys.executable, "-m", "memvln_edge.cli", "ros2", "--server", "127.0.0.1:9",
            "--instruction", "go"]  # fmt: skip
    done = subprocess.run(
        [*netns, *argv], capture_output=True, text=True, timeout=120, env=ros_env(tmp_path)
    )
    errors = [x for x in done.stderr.splitlines() if x.startswith("error: ")]
    assert done.returncode == 2, done.stderr[-2000:]
    assert len(errors) == 1 and "expected a memvln-edge serve listening there" in errors[0]
    assert "Traceback" not in done.stderr

"""`memvln-edge ros2` below rclpy: the topic source (newest image only, waiting for the first),
the cmd_vel sink (STOP is zero, only zeros after a halt), the control loop between them, the
policy built as `run` builds it, and one-line errors. The node itself, over rclpy in a private
network namespace, is tests/test_ros2_node.py."""

from __future__ import annotations

import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from memvln_edge.cli import build_parser, main
from memvln_edge.errors import MemVLNError
from memvln_edge.executor import ExecutorConfig
from memvln_edge.factory import make_policy
from memvln_edge.flags import from_args
from memvln_edge.policy import StepOutput
from memvln_edge.policy_spec import PolicySpec
from memvln_edge.profiles import load_profile
from memvln_edge.runtime.loop import ControlLoop, LoopConfig
from memvln_edge.serve import ros2
from memvln_edge.serve.client import RemotePolicy
from memvln_edge.serve.ros2 import CmdVelSink, TopicSource
from memvln_edge.sources import SourceTimeout


class Img:
    """What rclpy hands a callback for sensor_msgs/Image (the fields image_to_rgb reads)."""

    def __init__(self, value, w=4, h=3):
        self.encoding, self.is_bigendian, self.width, self.height = "rgb8", 0, w, h
        self.step = w * 3
        self.data = np.full(h * w * 3, value, np.uint8)


def test_the_topic_source_hands_out_the_newest_image_once():
    src = TopicSource("/camera/color/image_raw")
    for v in (1, 2, 3):
        src.push(Img(v))
    frame = src.read(0.01)
    assert frame.image.shape == (3, 4, 3) and frame.image[0, 0, 0] == 3 and frame.index == 2
    assert src.dropped == 2
    with pytest.raises(SourceTimeout, match="no image for 0.01 s"):
        src.read(0.01)  # nothing new since: a stale camera


def test_the_first_read_waits_for_the_first_image_past_its_timeout():
    src, got = TopicSource("/cam"), []
    reader = threading.Thread(target=lambda: got.append(src.read(0.01)))
    reader.start()
    reader.join(0.2)  # twenty timeouts: a read that did not wait has raised by now
    assert reader.is_alive() and not got
    src.push(Img(7))
    reader.join(10)
    assert got[0].image[0, 0, 0] == 7
    waiting = TopicSource("/cam")
    stopper = threading.Thread(target=waiting.interrupt)
    stopper.start()
    with pytest.raises(KeyboardInterrupt):  # a signal ends the wait
        waiting.read(0.01)
    stopper.join(10)


def test_cmd_vel_is_the_action_velocity_and_stop_is_zero():
    sent = []
    sink = CmdVelSink(lambda lin, ang: sent.append((lin, ang)), ExecutorConfig(mode="velocity"))
    sink.write({"action_id": 2, "low_level": ["MOVE_FORWARD", "MOVE_FORWARD"]})
    sink.write({"action_id": 4, "velocity": {"linear": 0.0, "angular": 0.7, "duration_s": 1}})
    sink.write({"action_id": 0, "reason": "deadline"})
    assert sent[0][0] > 0 and sent[0][1] == 0
    assert sent[1] == (0.0, 0.7)
    assert sent[2] == (0.0, 0.0)
    sink.halt()  # a signal: zero at once, and a decision already made moves nothing
    sink.write({"action_id": 2})
    assert sent[3:] == [(0.0, 0.0), (0.0, 0.0)]


def test_a_signal_while_the_node_halts_does_not_hang_it():
    """The node's SIGINT/SIGTERM handler halts from the spinning thread, which may be inside
    halt() (the fault's zero, or the last one) when the signal comes: the handler runs there,
    re-entering the sink, and must publish its zero and return, not wait on its own lock."""
    sent = []

    def publish(lin, ang):
        sent.append((lin, ang))
        if len(sent) == 1:  # the signal arrives while the first zero is being published
            sink.halt()

    sink = CmdVelSink(publish, ExecutorConfig(mode="velocity"))
    done = threading.Thread(target=sink.halt, daemon=True)
    done.start()
    done.join(5)
    assert not done.is_alive(), "halt() hung on a halt() from inside it"
    assert sent == [(0.0, 0.0), (0.0, 0.0)]


class Policy:
    name = "fake"

    def __init__(self, fail_at):
        self.fail_at, self.n = fail_at, 0

    def reset(self, instruction):
        pass

    def step(self, image):
        self.n += 1
        if self.n == self.fail_at:
            raise RuntimeError("provider error")
        return StepOutput(action_id=1, logits=np.eye(10, dtype=np.float32)[1])


def test_the_loop_between_topic_and_cmd_vel_publishes_zero_first_on_a_fault():
    src, sent = TopicSource("/cam"), []
    published = threading.Semaphore(0)

    def publish(lin, ang):
        sent.append((lin, ang))
        published.release()

    config = LoopConfig(instruction="go", max_steps=3, on_fault="retry", read_timeout_s=5)
    loop = ControlLoop(Policy(fail_at=2), src, CmdVelSink(publish), config)
    worker = threading.Thread(target=lambda: setattr(loop, "summary", loop.run()))
    worker.start()
    for v in (1, 2, 3):  # one image per decision, as a camera at the loop's pace
        src.push(Img(v))
        assert published.acquire(timeout=10)
    worker.join(10)
    assert sent[0][0] > 0 and sent[1] == (0.0, 0.0) and sent[2][0] > 0
    assert loop.summary.faults == 1


def test_interrupting_the_node_stops_the_loop_with_a_stop():
    src, sent = TopicSource("/cam"), []
    loop = ControlLoop(
        Policy(fail_at=0),
        src,
        CmdVelSink(lambda lin, ang: sent.append((lin, ang))),
        LoopConfig(instruction="go", read_timeout_s=30),
    )
    worker = threading.Thread(target=lambda: setattr(loop, "summary", loop.run()))
    worker.start()
    src.interrupt()
    worker.join(10)
    assert sent == [(0.0, 0.0)] and loop.summary.ended == "interrupted"


def test_without_rclpy_the_node_is_one_line_and_exit_2(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rclpy", None)  # `import rclpy` raises ImportError
    assert main(["ros2", "--instruction", "go"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs rclpy" in err[0] and "memvln-edge[ros2]" in err[0]


class InvalidTopicNameException(Exception):
    """What rclpy raises for a bad name: a message of several lines (the name, a caret)."""


@pytest.mark.parametrize("flag", ["--cmd-vel", "--image-topic"])
def test_an_invalid_topic_name_is_one_line_and_leaves_ros(flag):
    """rclpy refuses a bad topic name only when the publisher or subscription is created,
    after rclpy.init: that is one line naming the flag (exit 2), with the node destroyed and
    rclpy shut down, not rclpy's traceback."""
    calls = []

    class FakeNode:
        def create_publisher(self, *a, **k):
            if flag == "--cmd-vel":
                raise InvalidTopicNameException("Invalid topic name: ...:\n  'bad#name'\n     ^")
            return SimpleNamespace(topic_name="/cmd_vel")

        def create_subscription(self, *a, **k):
            raise InvalidTopicNameException("Invalid topic name: ...:\n  '/cam/1bad'\n     ^")

        def destroy_node(self):
            calls.append("destroy_node")

    rclpy = SimpleNamespace(
        init=lambda **k: calls.append("init"),
        create_node=lambda name: FakeNode(),
        try_shutdown=lambda: calls.append("try_shutdown"),
    )
    ros = SimpleNamespace(
        rclpy=rclpy, Twist=object, TwistStamped=object, Image=object, CompressedImage=object,
        PublisherEventCallbacks=dict, SubscriptionEventCallbacks=dict,
        SignalHandlerOptions=SimpleNamespace(NO=0), cmd_vel_qos=None, image_qos=None,
    )  # fmt: skip
    args = ros2_args("--cmd-vel", "bad#name", "--image-topic", "/cam/1bad")
    with pytest.raises(MemVLNError) as err:
        ros2.Node(ros, args, TopicSource(args.image_topic))
    text = str(err.value)
    assert "\n" not in text and text.startswith(f"{flag} ") and "InvalidTopicNameException" in text
    assert calls == ["init", "destroy_node", "try_shutdown"]


def ros2_args(*argv):
    return build_parser().parse_args(["ros2", "--instruction", "go", *argv])


@pytest.fixture
def server_files(tmp_path):
    ca, token = tmp_path / "ca.pem", tmp_path / "token"
    ca.write_bytes(b"-----BEGIN CERTIFICATE-----\nMIIB\n-----END CERTIFICATE-----\n")
    token.write_text("s3cret\n")
    token.chmod(0o600)
    return str(ca), str(token)


def test_ros2_server_builds_the_remote_policy_run_server_builds(server_files):
    """TLS (--server-ca), the token, the deadline and the frame format reach the policy exactly
    as for `run --server`: ros2 once built its own and dropped --server-ca (plaintext)."""
    pytest.importorskip("grpc")
    ca, token = server_files
    flags = ["--server", "127.0.0.1:50051", "--server-ca", ca, "--token-file", token,
             "--deadline-ms", "750", "--frame-format", "png"]  # fmt: skip
    policy = make_policy(from_args(PolicySpec, ros2_args(*flags)), load_profile("cpu"))
    run_args = build_parser().parse_args(["run", *flags])
    run = make_policy(from_args(PolicySpec, run_args), load_profile("cpu"))
    assert isinstance(policy, RemotePolicy)
    assert policy.ca == Path(ca).read_bytes() and policy.token == "s3cret"
    mine = (policy.target, policy.ca, policy.token, policy.deadline_s, policy.frame_format)
    assert mine == (run.target, run.ca, run.token, run.deadline_s, run.frame_format)
    assert policy.executor == run.executor and policy.pyramid_override == run.pyramid_override


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--server-ca", "CA"], "--server-ca is a --server option"),
        (["--token-file", "TOKEN"], "--token-file is a --server option"),
        (["--server", "127.0.0.1:1", "--server-ca", "TOKEN"], "is not PEM"),
        (["--server", "127.0.0.1:1", "--bundle", "B"], "--bundle and --server exclude"),
        (["--server", "nope"], "--server 'nope' is not valid"),
        (["--read-timeout", "0"], "--read-timeout 0.0 is not valid"),
        (["--sink", "tcp:x"], "sink scheme 'tcp'"),
    ],
)
def test_bad_ros2_options_are_one_line_before_rclpy_starts(
    flags, message, server_files, capsys, monkeypatch
):
    pytest.importorskip("grpc")
    ca, token = server_files
    flags = [{"CA": ca, "TOKEN": token}.get(f, f) for f in flags]
    monkeypatch.setattr(ros2, "_rclpy", lambda: None)  # the options fail before rclpy is used
    assert main(["ros2", "--instruction", "go", *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_ros2_help_shows_the_launch_options(capsys):
    with pytest.raises(SystemExit):
        main(["ros2", "--help"])
    out = " ".join(capsys.readouterr().out.split())  # whatever the terminal's width
    for flag in ("--image-topic", "--compressed", "--cmd-vel", "--stamped", "--frame-id",
                 "--server-ca", "--token-file", "--ros-args", "keep last 1"):  # fmt: skip
        assert flag in out


def test_the_launch_file_example_starts_a_valid_ros2_command(monkeypatch):
    """docs/ros2/memvln_edge.launch.py, with each launch argument at its default, runs a command
    line `memvln-edge ros2` accepts (ros2 launch itself is not on PyPI: stand-ins record what the
    file builds)."""
    import importlib.util
    import types

    class Config:  # LaunchConfiguration: a placeholder for the argument's value
        def __init__(self, name):
            self.name = name

    launch = types.ModuleType("launch")
    launch.LaunchDescription = list
    actions = types.ModuleType("launch.actions")
    actions.DeclareLaunchArgument = lambda name, default_value, description: (name, default_value)
    actions.ExecuteProcess = lambda **kw: kw
    substitutions = types.ModuleType("launch.substitutions")
    substitutions.LaunchConfiguration = Config
    for name, module in (("launch", launch), ("launch.actions", actions),
                         ("launch.substitutions", substitutions)):  # fmt: skip
        monkeypatch.setitem(sys.modules, name, module)
    path = Path(__file__).parents[1] / "docs" / "ros2" / "memvln_edge.launch.py"
    spec = importlib.util.spec_from_file_location("memvln_edge_launch", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    *declared, process = module.generate_launch_description()
    defaults = dict(declared)

    def text(part):
        parts = part if isinstance(part, list) else [part]
        return "".join(defaults[p.name] if isinstance(p, Config) else p for p in parts)

    argv = [text(part) for part in process["cmd"]]
    assert argv[:2] == ["memvln-edge", "ros2"]
    args = build_parser().parse_args(argv[1:])
    assert args.func is ros2.cmd_ros2 and args.bundle == defaults["bundle"]
    assert args.ros_args == ["-r", "__ns:=/robot1"] and args.sink == [defaults["records"]]
    assert (
        args.instruction == defaults["instruction"] and args.image_topic == defaults["image_topic"]
    )

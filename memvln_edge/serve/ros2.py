"""`memvln-edge ros2`: a ROS 2 node, sensor_msgs/Image in, geometry_msgs/Twist on cmd_vel out.

    /camera/color/image_raw ──(best effort, volatile, keep last 1)──> TopicSource ──> ControlLoop
        (a local --bundle, or --server H:P built exactly as `run --server` builds it: TLS with
        --server-ca, the bearer token, the deadline, reconnects)
        ──> CmdVelSink ──> cmd_vel (Twist, or TwistStamped; reliable, keep last 10)
        ──> --sink outputs (the step records, JSON lines on stdout by default)

The ordinary control loop drives it, so every fault (a late frame, a lost server, ...) publishes a
zero Twist first. SIGINT and SIGTERM publish a zero Twist at once and only zeros after it; however
the loop ends, the node publishes a last zero Twist and waits for cmd_vel's subscribers to
acknowledge it before it leaves the graph. rclpy is imported only by ``cmd_ros2`` (it comes from
a ROS 2 installation, or the `ros2` extra's wheels); everything else here is plain Python and
tested without it.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any

from memvln_edge.actions import to_velocity
from memvln_edge.errors import MemVLNError, one_line
from memvln_edge.executor import ExecutorConfig
from memvln_edge.flags import add_bundle_flags, add_server_flags, from_args
from memvln_edge.policy_spec import PolicySpec
from memvln_edge.serve.limits import (
    DEFAULT_MAX_INSTRUCTION_TOKENS,
    check_instruction_length,
    check_limit,
)
from memvln_edge.sources.base import Frame, FrameSource, SourceTimeout, check_timeout
from memvln_edge.sources.rosbag import COMPRESSED, IMAGE, compressed_to_rgb, image_to_rgb

NODE_NAME = "memvln_edge"
IMAGE_DEPTH = 1  # newest image only: a decision on an old frame steers by the past
CMD_VEL_DEPTH = 10
ACK_TIMEOUT_S = 2.0  # the last zero Twist: how long to wait for subscribers to acknowledge it
JOIN_TIMEOUT_S = 10.0  # after a signal: how long the loop may take to emit its STOP and end


class TopicSource(FrameSource):
    """Frames pushed by a subscription callback; ``read`` hands out the newest one not yet read
    (older ones are dropped, like the camera source). Live: the loop's deadline applies.

    The first read waits for the first image however long it takes (until ``interrupt``): a
    node started before its camera driver has sent nothing yet, so there is nothing to stop.
    From then on a read that gets no image within its timeout raises SourceTimeout (a stale
    camera: the loop's STOP)."""

    is_live = True

    def __init__(self, topic: str, msgtype: str = IMAGE) -> None:
        self.topic, self.msgtype = topic, msgtype
        self._cond = threading.Condition()
        self._msg: Any = None
        self._stamp = 0.0
        self._received = 0
        self._interrupted = False
        self.dropped = 0

    @property
    def name(self) -> str:
        return f"ros2 topic {self.topic}"

    def push(self, msg: Any) -> None:
        """The subscription callback (any thread)."""
        with self._cond:
            if self._msg is not None:
                self.dropped += 1
            self._msg, self._stamp = msg, time.monotonic()
            self._received += 1
            self._cond.notify_all()

    def interrupt(self) -> None:
        """A signal in the spinning thread: the loop's next read raises KeyboardInterrupt."""
        with self._cond:
            self._interrupted = True
            self._cond.notify_all()

    def open(self) -> None:
        pass

    def read(self, timeout: float = 1.0) -> Frame:
        timeout = check_timeout(timeout, self.name)
        with self._cond:
            if self._received == 0:
                self._cond.wait_for(lambda: self._msg is not None or self._interrupted)
            ready = self._cond.wait_for(lambda: self._msg is not None or self._interrupted, timeout)
            if self._interrupted:  # the loop turns this into STOP, then ends
                raise KeyboardInterrupt
            if not ready:
                raise SourceTimeout(
                    f"{self.name}: no image for {timeout:g} s; expected a publisher"
                )
            msg, stamp, index = self._msg, self._stamp, self._received - 1
            self._msg = None
        convert = compressed_to_rgb if self.msgtype == COMPRESSED else image_to_rgb
        return Frame(convert(msg, self.name), index, stamp)

    def close(self) -> None:
        pass


class CmdVelSink:
    """Publishes each record as a velocity: the record's ``velocity`` if it has one, else the
    action's velocity under ``executor``; a STOP (action 0, any fault) is zero. ``publish(linear,
    angular)`` builds and sends the message (rclpy-side). After ``halt()`` every record is
    published as zero: nothing the loop decided before a signal moves the robot after it."""

    def __init__(
        self, publish: Callable[[float, float], None], executor: ExecutorConfig | None = None
    ) -> None:
        self.publish = publish
        self.executor = executor or ExecutorConfig(mode="velocity")
        self.name = "cmd_vel"
        self.sent = 0
        self.halted = False
        # The loop's thread and the spinning one both publish. Re-entrant: the node's signal
        # handler halts from the spinning thread, which may be inside halt() already (the
        # fault's or the last zero) when the signal comes; a plain Lock would hang there.
        self._lock = threading.RLock()

    def write(self, record: dict[str, Any]) -> None:
        velocity = record.get("velocity")
        if velocity is None:
            v = to_velocity(
                int(record["action_id"]), self.executor.max_linear, self.executor.max_angular
            )
            velocity = v.as_dict()
        with self._lock:
            if self.halted:
                self.publish(0.0, 0.0)
            else:
                self.publish(float(velocity["linear"]), float(velocity["angular"]))
            self.sent += 1

    def halt(self) -> None:
        """Publishes a zero velocity now, and only zeros from then on (any thread)."""
        with self._lock:
            self.halted = True
            self.publish(0.0, 0.0)

    def close(self) -> None:
        pass


ROS2_DESCRIPTION = """\
A ROS 2 node named memvln_edge (rclpy: a sourced ROS 2, or pip install memvln-edge[ros2]).

  in:  --image-topic, sensor_msgs/Image (or CompressedImage with --compressed),
       QoS best effort, volatile, keep last 1: the newest image only
  out: --cmd-vel, geometry_msgs/Twist (or TwistStamped with --stamped and --frame-id),
       QoS reliable, volatile, keep last 10: the executor's velocity for each decision,
       zero for STOP and, first, for every fault

It waits for the first image however long; after it, no image for --read-timeout seconds
is a fault (a stale camera). SIGINT/SIGTERM: a zero Twist at once, then only zeros, exit 0.
Every end publishes a last zero Twist. Step records go to --sink (stdout by default), logs
and the summary to stderr. Exit 1: ended by a fault (--on-fault stop); 2: bad options."""
ROS2_EXAMPLES = """\
examples:
  memvln-edge ros2 --bundle /opt/memvln/bundle-int8 --instruction "go to the kitchen" \\
      --image-topic /camera/color/image_raw --cmd-vel cmd_vel --on-fault retry \\
      --ros-args -r __ns:=/robot1
  memvln-edge ros2 --server gpu-box:50051 --server-ca ca.pem --token-file token \\
      --instruction "go to the kitchen" --compressed \\
      --image-topic /camera/color/image_raw/compressed --stamped --frame-id base_link
launch file: docs/ros2/memvln_edge.launch.py; docs/deployment.md, "The ROS 2 node"."""


def add_ros2(sub: Any) -> None:
    p = sub.add_parser(
        "ros2",
        help="a ROS 2 node: sensor_msgs/Image in, Twist on cmd_vel out",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=ROS2_DESCRIPTION,
        epilog=ROS2_EXAMPLES,
    )
    p.add_argument("--bundle", help="exported bundle directory (local policy)")
    p.add_argument("--instruction", required=True)
    p.add_argument(
        "--max-instruction-tokens",
        type=int,
        default=DEFAULT_MAX_INSTRUCTION_TOKENS,
        help=f"longest --instruction, in tokens (default {DEFAULT_MAX_INSTRUCTION_TOKENS}, as "
        "`run`; with --server the server's own bound applies too)",
    )
    p.add_argument(
        "--image-topic",
        default="/camera/color/image_raw",
        help="sensor_msgs/Image topic (rgb8, bgr8, rgba8, bgra8, mono8, mono16)",
    )
    p.add_argument(
        "--compressed",
        action="store_true",
        help="subscribe sensor_msgs/CompressedImage (JPEG/PNG) instead",
    )
    p.add_argument("--cmd-vel", default="cmd_vel", help="velocity topic (default cmd_vel)")
    p.add_argument("--stamped", action="store_true", help="publish geometry_msgs/TwistStamped")
    p.add_argument(
        "--frame-id",
        default="base_link",
        help="--stamped: header.frame_id of each TwistStamped (default base_link)",
    )
    p.add_argument("--profile", default="cpu", help="device profile name or .toml path")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument(
        "--deadline-ms",
        type=float,
        default=None,
        help="a step slower than this is a fault (STOP); default: the profile's",
    )
    p.add_argument(
        "--read-timeout",
        type=float,
        default=2.0,
        help="seconds without an image before a STOP (default 2)",
    )
    p.add_argument("--on-fault", default="stop", choices=("stop", "retry"))
    p.add_argument(
        "--sink",
        action="append",
        default=None,
        help="where step records go: '-' (stdout, the default), file:PATH or udp:HOST:PORT",
    )
    add_bundle_flags(p)
    add_server_flags(p)
    p.add_argument(
        "--ros-args",
        nargs=argparse.REMAINDER,
        default=[],
        help="the rest goes to rclpy as ROS arguments, e.g. --ros-args -r __ns:=/robot1 "
        "-r cmd_vel:=/diff_drive/cmd_vel",
    )
    p.set_defaults(func=cmd_ros2)


def _rclpy() -> SimpleNamespace:
    """What the node uses of rclpy; raises MemVLNError (one line) without it."""
    try:
        import rclpy
        from geometry_msgs.msg import Twist, TwistStamped
        from rclpy.duration import Duration
        from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import CompressedImage, Image
    except ImportError as exc:
        raise MemVLNError(
            f"memvln-edge ros2 needs rclpy and the sensor_msgs/geometry_msgs messages ({exc}); "
            "expected a ROS 2 environment (source /opt/ros/<distro>/setup.bash) or "
            "`pip install memvln-edge[ros2]`"
        ) from None
    image_qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=IMAGE_DEPTH,
        reliability=ReliabilityPolicy.BEST_EFFORT,  # matches reliable and best-effort cameras
        durability=DurabilityPolicy.VOLATILE,
    )
    cmd_vel_qos = QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=CMD_VEL_DEPTH,
        reliability=ReliabilityPolicy.RELIABLE,  # a lost STOP is not an option
        durability=DurabilityPolicy.VOLATILE,
    )
    return SimpleNamespace(
        rclpy=rclpy,
        Twist=Twist,
        TwistStamped=TwistStamped,
        Image=Image,
        CompressedImage=CompressedImage,
        Duration=Duration,
        PublisherEventCallbacks=PublisherEventCallbacks,
        SubscriptionEventCallbacks=SubscriptionEventCallbacks,
        SignalHandlerOptions=SignalHandlerOptions,
        image_qos=image_qos,
        cmd_vel_qos=cmd_vel_qos,
    )


def describe_qos(qos: Any) -> str:
    """``best_effort, volatile, keep_last 1``: a QoS profile as the node's log line says it."""
    history = qos.history.name.lower()
    depth = f" {qos.depth}" if history == "keep_last" else ""
    return f"{qos.reliability.name.lower()}, {qos.durability.name.lower()}, {history}{depth}"


def _log(text: str) -> None:
    # One write per line: the loop's thread logs to stderr too.
    sys.stderr.write(f"memvln-edge ros2: {text}\n")
    sys.stderr.flush()


class Node:
    """The rclpy side: one node with the image subscription and the cmd_vel publisher. Raises
    MemVLNError (one line) when rclpy cannot start (bad --ros-args, no RMW)."""

    def __init__(self, ros: SimpleNamespace, args: Any, source: TopicSource) -> None:
        self.ros, self.args = ros, args
        rclpy = ros.rclpy
        try:
            # Signals are the node's own (below): rclpy's handlers would shut the context down
            # before the last zero Twist is out.
            rclpy.init(
                args=["memvln-edge", "--ros-args", *args.ros_args],
                signal_handler_options=ros.SignalHandlerOptions.NO,
            )
            self.node = rclpy.create_node(NODE_NAME)
        except Exception as exc:
            rclpy.try_shutdown()
            raise MemVLNError(
                f"ROS 2 did not start ({type(exc).__name__}: {str(exc).strip()[:200]}); "
                "expected valid --ros-args and an RMW implementation"
            ) from None
        self.out_type = ros.TwistStamped if args.stamped else ros.Twist
        # rclpy checks the names here (InvalidTopicNameException, several lines): one line.
        flag = "--cmd-vel"
        try:
            self.pub = self.node.create_publisher(
                self.out_type,
                args.cmd_vel,
                ros.cmd_vel_qos,
                event_callbacks=ros.PublisherEventCallbacks(
                    matched=lambda info: self._matched(self.pub.topic_name, "subscriber", info)
                ),
            )
            flag = "--image-topic"
            self.sub = self.node.create_subscription(
                ros.CompressedImage if args.compressed else ros.Image,
                args.image_topic,
                source.push,
                ros.image_qos,
                event_callbacks=ros.SubscriptionEventCallbacks(
                    matched=lambda info: self._matched(self.sub.topic_name, "publisher", info)
                ),
            )
        except Exception as exc:
            self.node.destroy_node()
            rclpy.try_shutdown()
            name = args.cmd_vel if flag == "--cmd-vel" else args.image_topic
            raise MemVLNError(
                f"{flag} {name!r}: {one_line(exc)}; expected a valid ROS 2 topic name"
            ) from None

    @staticmethod
    def _matched(topic: str, what: str, info: Any) -> None:
        if info.current_count_change:
            _log(f"{topic}: {info.current_count} {what}(s) matched")

    def describe(self) -> str:
        image = "CompressedImage" if self.args.compressed else "Image"
        return (
            f"node {self.node.get_fully_qualified_name()}; {self.sub.topic_name} ({image}, "
            f"{describe_qos(self.sub.qos_profile)}) -> {self.pub.topic_name} "
            f"({self.out_type.__name__}, {describe_qos(self.pub.qos_profile)})"
        )

    def publish(self, linear: float, angular: float) -> None:
        msg = self.out_type()
        twist = msg.twist if self.args.stamped else msg
        if self.args.stamped:
            msg.header.stamp = self.node.get_clock().now().to_msg()
            msg.header.frame_id = self.args.frame_id
        twist.linear.x, twist.angular.z = linear, angular
        self.pub.publish(msg)

    def spin_once(self) -> None:
        self.ros.rclpy.spin_once(self.node, timeout_sec=0.1)

    def close(self) -> None:
        """Waits (bounded) until cmd_vel's subscribers have the last message, then leaves."""
        try:
            self.pub.wait_for_all_acked(self.ros.Duration(seconds=ACK_TIMEOUT_S))
        finally:
            self.node.destroy_node()
            self.ros.rclpy.try_shutdown()


def cmd_ros2(args: Any) -> int:
    """Spins the node in this thread, the control loop in another; ends with the loop, or with
    SIGINT/SIGTERM (exit 0). Exit 1: the loop ended by a fault; 2: bad options (one line)."""
    from memvln_edge.assembler import check_instruction
    from memvln_edge.factory import make_policy
    from memvln_edge.profiles import load_profile
    from memvln_edge.runtime.loop import ControlLoop, LoopConfig, describe
    from memvln_edge.sinks import MultiSink, make_sinks

    check_instruction(args.instruction, "--instruction")
    # As `run`: the bytes before anything loads, the tokens once a local bundle's tokenizer is
    # loaded (a --server counts them itself, and refuses StartEpisode past its own bound).
    check_limit(args.max_instruction_tokens, "max_instruction_tokens", 1, 100_000)
    check_instruction_length(None, args.instruction, args.max_instruction_tokens)
    ros = _rclpy()
    profile = load_profile(args.profile)
    config = from_args(  # checks the numbers before any model loads
        LoopConfig,
        args,
        deadline_ms=args.deadline_ms if args.deadline_ms is not None else profile.deadline_ms,
        executor=profile.executor,
    )
    records = make_sinks(args.sink or ["-"])
    policy = make_policy(from_args(PolicySpec, args), profile)  # run's, from ros2's flags
    check_instruction_length(
        getattr(policy, "assembler", None), args.instruction, args.max_instruction_tokens
    )
    source = TopicSource(args.image_topic, COMPRESSED if args.compressed else IMAGE)
    node = Node(ros, args, source)
    cmd_vel = CmdVelSink(node.publish, profile.executor)
    # cmd_vel first: on a fault the robot gets its STOP before any record is written.
    sink = MultiSink([cmd_vel, *getattr(records, "sinks", (records,))])
    loop = getattr(policy, "control_loop", ControlLoop)(policy, source, sink, config)
    result: dict[str, Any] = {}

    def run() -> None:
        try:
            result["summary"] = loop.run()
        except BaseException as exc:  # a bad instruction, an unreachable server: raised below
            result["error"] = exc

    worker = threading.Thread(target=run, name="memvln-loop", daemon=True)
    stopping = threading.Event()
    signals = {signal.SIGINT: "SIGINT", signal.SIGTERM: "SIGTERM"}

    def on_signal(signum: int, frame: Any) -> None:
        if not stopping.is_set():
            stopping.set()
            cmd_vel.halt()  # zero now, even while a step is still running
            source.interrupt()
            _log(f"{signals.get(signum, signum)}: stopping")

    previous = {s: signal.signal(s, on_signal) for s in signals}
    _log(f"{policy.name}; {node.describe()}; waiting for the first image")
    fault = None
    try:
        worker.start()
        while worker.is_alive() and not stopping.is_set():
            node.spin_once()
    except Exception as exc:  # rclpy itself failed: STOP first, then the report
        fault = describe(exc)
        cmd_vel.halt()
        source.interrupt()
        _log(f"fault: {fault}")
    finally:
        worker.join(JOIN_TIMEOUT_S if stopping.is_set() or fault else None)
        cmd_vel.halt()  # the last word on cmd_vel, however the loop ended
        for s, handler in previous.items():
            signal.signal(s, handler)
        node.close()
        try:
            records.close()
        except Exception as exc:  # the records' fault; the robot has its zero already
            _log(f"records: {describe(exc)}")
    if "error" in result:  # before any step (MemVLNError: one line, exit 2), or a bug
        raise result["error"]
    summary = result.get("summary")
    if summary is not None:
        print("summary: " + json.dumps(summary.as_dict()), file=sys.stderr, flush=True)
    elif not fault:
        _log(f"the loop did not end within {JOIN_TIMEOUT_S:g} s of the signal; exiting")
    if fault is not None or (summary is None and not stopping.is_set()):
        return 1
    return 0 if stopping.is_set() else summary.exit_code  # a signal is how a node ends

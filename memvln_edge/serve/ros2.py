"""`memvln-edge ros2`: a ROS 2 node, sensor_msgs/Image in, geometry_msgs/Twist on cmd_vel out.

    /camera/color/image_raw ──(sensor-data QoS, newest only)──> TopicSource ──> ControlLoop
        (local --bundle, or --server H:P) ──> CmdVelSink ──> cmd_vel (Twist, or TwistStamped)

The ordinary control loop drives it, so every fault (a late frame, a lost server, ...) publishes a
zero Twist first. rclpy is imported only by ``cmd_ros2`` (it comes from a ROS 2 installation, or
the ros-rclpy wheels); everything else here is plain Python and tested without it.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from typing import Any

from memvln_edge.actions import to_velocity
from memvln_edge.errors import MemVLNError
from memvln_edge.executor import ExecutorConfig
from memvln_edge.sources.base import Frame, FrameSource, SourceTimeout, check_timeout
from memvln_edge.sources.rosbag import COMPRESSED, compressed_to_rgb, image_to_rgb


class TopicSource(FrameSource):
    """Frames pushed by a subscription callback; ``read`` hands out the newest one not yet read
    (older ones are dropped, like the camera source). Live: the loop's deadline applies."""

    is_live = True

    def __init__(self, topic: str, msgtype: str = "sensor_msgs/msg/Image") -> None:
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
        """Ctrl-C in the spinning thread: the loop's next read raises KeyboardInterrupt."""
        with self._cond:
            self._interrupted = True
            self._cond.notify_all()

    def open(self) -> None:
        pass

    def read(self, timeout: float = 1.0) -> Frame:
        timeout = check_timeout(timeout, self.name)
        with self._cond:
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
    angular)`` builds and sends the message (rclpy-side)."""

    def __init__(
        self, publish: Callable[[float, float], None], executor: ExecutorConfig | None = None
    ) -> None:
        self.publish = publish
        self.executor = executor or ExecutorConfig(mode="velocity")
        self.name = "cmd_vel"
        self.sent = 0

    def write(self, record: dict[str, Any]) -> None:
        velocity = record.get("velocity")
        if velocity is None:
            v = to_velocity(
                int(record["action_id"]), self.executor.max_linear, self.executor.max_angular
            )
            velocity = v.as_dict()
        self.publish(float(velocity["linear"]), float(velocity["angular"]))
        self.sent += 1

    def close(self) -> None:
        pass


def add_ros2(sub: Any) -> None:
    from memvln_edge.serve.cli import add_run_options

    p = sub.add_parser("ros2", help="a ROS 2 node: sensor_msgs/Image in, Twist on cmd_vel out")
    model = p.add_mutually_exclusive_group()
    model.add_argument("--bundle", help="exported bundle directory (local policy)")
    p.add_argument("--image-topic", default="/camera/color/image_raw")
    p.add_argument("--compressed", action="store_true", help="subscribe CompressedImage")
    p.add_argument("--cmd-vel", default="cmd_vel", help="Twist topic (default cmd_vel)")
    p.add_argument("--stamped", action="store_true", help="publish TwistStamped")
    p.add_argument("--instruction", required=True)
    p.add_argument("--profile", default="cpu")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--deadline-ms", type=float, default=None)
    p.add_argument("--read-timeout", type=float, default=2.0)
    p.add_argument("--on-fault", default="stop", choices=("stop", "retry"))
    add_run_options(p)
    p.set_defaults(func=cmd_ros2)


def _rclpy() -> Any:
    try:
        import rclpy
        from geometry_msgs.msg import Twist, TwistStamped
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import CompressedImage, Image
    except ImportError as exc:
        raise MemVLNError(
            f"memvln-edge ros2 needs rclpy and the sensor_msgs/geometry_msgs messages ({exc}); "
            "expected a ROS 2 environment (source /opt/ros/<distro>/setup.bash) or the "
            "ros-rclpy wheels"
        ) from None
    return rclpy, Twist, TwistStamped, Image, CompressedImage, qos_profile_sensor_data


def cmd_ros2(args: Any) -> int:
    """Spins the node in this thread, the control loop in another; ends with the loop."""
    from memvln_edge import cli
    from memvln_edge.assembler import check_instruction
    from memvln_edge.profiles import load_profile
    from memvln_edge.runtime.loop import ControlLoop, LoopConfig

    check_instruction(args.instruction, "--instruction")
    rclpy, Twist, TwistStamped, Image, CompressedImage, sensor_qos = _rclpy()
    profile = load_profile(args.profile)
    if args.server is not None:
        from memvln_edge.serve.cli import read_token
        from memvln_edge.serve.client import RemotePolicy, parse_target

        if args.bundle is not None:
            raise MemVLNError("--bundle and --server exclude each other; expected one of them")
        parse_target(args.server)
        policy: Any = RemotePolicy(
            args.server,
            token=read_token(args.token_file) if args.token_file else None,
            deadline_ms=args.deadline_ms or profile.deadline_ms,
            executor=profile.executor,
            pyramid=profile.pyramid,
            frame_format=args.frame_format,
        )
    else:
        run_args = cli.build_parser().parse_args(
            ["run"] + (["--bundle", args.bundle] if args.bundle else [])
        )
        policy = cli.make_policy(run_args, profile)
    msgtype = "sensor_msgs/msg/CompressedImage" if args.compressed else "sensor_msgs/msg/Image"
    source = TopicSource(args.image_topic, msgtype)
    rclpy.init()
    node = rclpy.create_node("memvln_edge")
    out_type = TwistStamped if args.stamped else Twist
    pub = node.create_publisher(out_type, args.cmd_vel, 10)

    def publish(linear: float, angular: float) -> None:
        msg = out_type()
        twist = msg.twist if args.stamped else msg
        if args.stamped:
            msg.header.stamp = node.get_clock().now().to_msg()
        twist.linear.x, twist.angular.z = linear, angular
        pub.publish(msg)

    node.create_subscription(
        CompressedImage if args.compressed else Image, args.image_topic, source.push, sensor_qos
    )
    config = LoopConfig(
        instruction=args.instruction,
        max_steps=args.max_steps,
        deadline_ms=args.deadline_ms or profile.deadline_ms,
        read_timeout_s=args.read_timeout,
        on_fault=args.on_fault,
        executor=profile.executor,
    )
    loop_class = getattr(policy, "control_loop", ControlLoop)
    result: dict[str, Any] = {}

    def run() -> None:
        sink = CmdVelSink(publish, profile.executor)
        result["summary"] = loop_class(policy, source, sink, config).run()

    worker = threading.Thread(target=run, name="memvln-loop")
    worker.start()
    print(
        f"memvln-edge ros2: {policy.name}, {args.image_topic} -> {args.cmd_vel}",
        file=sys.stderr,
        flush=True,
    )
    try:
        while worker.is_alive():
            rclpy.spin_once(node, timeout_sec=0.1)
    except KeyboardInterrupt:
        publish(0.0, 0.0)  # at once, then the loop's own STOP record
        source.interrupt()
    finally:
        worker.join(10)
        node.destroy_node()
        rclpy.try_shutdown()
    summary = result.get("summary")
    return summary.exit_code if summary is not None else 1

"""`memvln-edge ros2` below rclpy: the topic source (newest image only), the cmd_vel sink (STOP is
zero), the control loop between them, and the one-line error without rclpy. The rclpy node
itself (cmd_ros2) is not tested here: rclpy is not installed in this project's environment."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from memvln_edge.cli import main
from memvln_edge.executor import ExecutorConfig
from memvln_edge.policy import StepOutput
from memvln_edge.runtime.loop import ControlLoop, LoopConfig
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
    with pytest.raises(SourceTimeout, match="no image for 0.01 s"):
        src.read(0.01)
    for v in (1, 2, 3):
        src.push(Img(v))
    frame = src.read(0.01)
    assert frame.image.shape == (3, 4, 3) and frame.image[0, 0, 0] == 3 and frame.index == 2
    assert src.dropped == 2
    with pytest.raises(SourceTimeout):
        src.read(0.01)  # nothing new since


def test_cmd_vel_is_the_action_velocity_and_stop_is_zero():
    sent = []
    sink = CmdVelSink(lambda lin, ang: sent.append((lin, ang)), ExecutorConfig(mode="velocity"))
    sink.write({"action_id": 2, "low_level": ["MOVE_FORWARD", "MOVE_FORWARD"]})
    sink.write({"action_id": 4, "velocity": {"linear": 0.0, "angular": 0.7, "duration_s": 1}})
    sink.write({"action_id": 0, "reason": "deadline"})
    assert sent[0][0] > 0 and sent[0][1] == 0
    assert sent[1] == (0.0, 0.7)
    assert sent[2] == (0.0, 0.0)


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


def test_without_rclpy_the_node_is_one_line_and_exit_2(capsys):
    try:
        import rclpy  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("rclpy is importable here: the one-line error cannot happen")
    assert main(["ros2", "--instruction", "go"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs rclpy" in err[0]

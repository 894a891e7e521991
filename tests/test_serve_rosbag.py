"""The rosbag2 frame source (`--rosbag PATH --topic T`): bags written here with rosbags."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

pytest.importorskip("rosbags")

from memvln_edge.cli import main  # noqa: E402
from memvln_edge.errors import SourceError  # noqa: E402
from memvln_edge.sources import FrameInvalid, SourceEnded  # noqa: E402
from memvln_edge.sources.rosbag import RosbagSource, image_to_rgb  # noqa: E402

TOPIC = "/camera/color/image_raw"


def write_bag(path, frames, encoding="rgb8", compressed_topic=None, pad=0):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Image = ts.types["sensor_msgs/msg/Image"]
    Compressed = ts.types["sensor_msgs/msg/CompressedImage"]
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    String = ts.types["std_msgs/msg/String"]
    with Writer(path, version=9) as writer:
        cam = writer.add_connection(TOPIC, Image.__msgtype__, typestore=ts)
        other = writer.add_connection("/chatter", String.__msgtype__, typestore=ts)
        comp = None
        if compressed_topic:
            comp = writer.add_connection(compressed_topic, Compressed.__msgtype__, typestore=ts)
        for i, f in enumerate(frames):
            h, w, _ = f.shape
            pixels = f[:, :, ::-1] if encoding == "bgr8" else f
            rows = np.zeros((h, w * 3 + pad), np.uint8)
            rows[:, : w * 3] = pixels.reshape(h, w * 3)
            header = Header(stamp=Time(sec=i, nanosec=0), frame_id="cam")
            msg = Image(
                header=header, height=h, width=w, encoding=encoding, is_bigendian=0,
                step=w * 3 + pad, data=rows.reshape(-1),
            )  # fmt: skip
            t = (i + 1) * 100_000_000
            writer.write(cam, t, ts.serialize_cdr(msg, Image.__msgtype__))
            writer.write(other, t + 1, ts.serialize_cdr(String(data="hi"), String.__msgtype__))
            if comp is not None:
                from PIL import Image as PILImage

                buf = io.BytesIO()
                PILImage.fromarray(f).save(buf, format="PNG")
                data = np.frombuffer(buf.getvalue(), np.uint8)
                cmsg = Compressed(header=header, format="png", data=data)
                writer.write(comp, t + 2, ts.serialize_cdr(cmsg, Compressed.__msgtype__))
    return path


def read_all(source):
    out = []
    with source:
        while True:
            try:
                out.append(source.read())
            except SourceEnded:
                return out


@pytest.mark.parametrize(("encoding", "pad"), [("rgb8", 0), ("bgr8", 4)])
def test_images_of_one_topic_in_order(frames, tmp_path, encoding, pad):
    bag = write_bag(tmp_path / "bag", frames[:4], encoding=encoding, pad=pad)
    got = read_all(RosbagSource(bag, TOPIC))
    assert [f.index for f in got] == [0, 1, 2, 3]
    for f, want in zip(got, frames[:4], strict=True):
        np.testing.assert_array_equal(f.image, want)


def test_compressed_images(frames, tmp_path):
    bag = write_bag(tmp_path / "bag", frames[:3], compressed_topic="/camera/compressed")
    got = read_all(RosbagSource(bag, "/camera/compressed"))
    for f, want in zip(got, frames[:3], strict=True):
        np.testing.assert_array_equal(f.image, want)  # PNG: exact


def test_bad_bags_and_topics_are_one_line(frames, tmp_path):
    bag = write_bag(tmp_path / "bag", frames[:1])
    with pytest.raises(SourceError, match="has no topic /nope; expected one of /camera"):
        RosbagSource(bag, "/nope").open()
    with pytest.raises(SourceError, match="topic type std_msgs/msg/String; expected"):
        RosbagSource(bag, "/chatter").open()
    with pytest.raises(SourceError, match="not a directory"):
        RosbagSource(tmp_path / "missing", TOPIC).open()
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="cannot be read"):
        RosbagSource(tmp_path / "empty", TOPIC).open()


def test_unsupported_or_short_images_are_invalid_frames():
    class Msg:
        encoding, is_bigendian, width, height, step = "yuv422", 0, 2, 2, 4
        data = np.zeros(8, np.uint8)

    with pytest.raises(FrameInvalid, match="encoding 'yuv422' is not supported"):
        image_to_rgb(Msg())
    Msg.encoding, Msg.step = "rgb8", 6
    with pytest.raises(FrameInvalid, match="expected step >= 6 and step x height bytes"):
        image_to_rgb(Msg())
    Msg.encoding, Msg.step, Msg.data = "mono16", 4, np.array([0, 0, 255, 255] * 2, np.uint8)
    assert image_to_rgb(Msg())[0].tolist() == [[0, 0, 0], [255, 255, 255]]


def test_run_on_a_rosbag(fp32_bundle, frames, tmp_path, capsys):
    bag = write_bag(tmp_path / "bag", frames[:3])
    assert main(["run", "--bundle", str(fp32_bundle), "--rosbag", str(bag), "--topic", TOPIC,
                 "--ignore-stop"]) == 0  # fmt: skip
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3 and all(json.loads(x)["action"] for x in lines)
    assert main(["run", "--bundle", str(fp32_bundle), "--rosbag", str(bag)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no --topic given" in err[0]


def test_a_rosbag_run_never_imports_rclpy(fp32_bundle, frames, tmp_path):
    """The plain runtime path (here `run --rosbag`, the ros2 subcommand's parser built too)
    imports no rclpy, even where the ros2 extra is installed."""
    import subprocess
    import sys

    bag = write_bag(tmp_path / "bag", frames[:1])
    code = (
        "import sys\nfrom memvln_edge.cli import main\n"
        f"rc = main(['run', '--bundle', {str(fp32_bundle)!r}, '--rosbag', {str(bag)!r}, "
        f"'--topic', {TOPIC!r}, '--ignore-stop'])\n"
        "print(rc, sorted(m for m in sys.modules if m.split('.')[0] in "
        "('rclpy', 'sensor_msgs', 'geometry_msgs')), file=sys.stderr)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.stderr.strip().splitlines()[-1] == "0 []", done.stderr[-2000:]


def png_header(width, height):
    """A PNG that declares width x height pixels in a few dozen bytes (no pixel data)."""
    import struct
    import zlib

    def chunk(kind, data):
        crc = zlib.crc32(kind + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b""))
        + (chunk(b"IEND", b""))
    )


def write_compressed_bag(path, blobs):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Compressed = ts.types["sensor_msgs/msg/CompressedImage"]
    with Writer(path, version=9) as writer:
        conn = writer.add_connection("/camera/compressed", Compressed.__msgtype__, typestore=ts)
        for i, blob in enumerate(blobs):
            msg = Compressed(
                header=ts.types["std_msgs/msg/Header"](
                    stamp=ts.types["builtin_interfaces/msg/Time"](sec=i, nanosec=0), frame_id="c"
                ),
                format="png",
                data=np.frombuffer(blob, np.uint8),
            )
            writer.write(conn, (i + 1) * 1000, ts.serialize_cdr(msg, Compressed.__msgtype__))
    return path


@pytest.mark.parametrize("side", [9500, 20000])  # over Pillow's warning limit, over its error one
def test_a_compressed_decompression_bomb_is_a_malformed_frame_from_its_header(side, capfd):
    from memvln_edge.serve.ros2 import TopicSource
    from memvln_edge.sources.rosbag import COMPRESSED, compressed_to_rgb

    class Msg:
        format, data = "png", png_header(side, side)

    with pytest.raises(FrameInvalid, match=f"of {side * side} pixels is over the decompression"):
        compressed_to_rgb(Msg(), "ros2 topic /cam")
    src = TopicSource("/cam", COMPRESSED)  # the ROS 2 node's path
    src.push(Msg())
    with pytest.raises(FrameInvalid, match="decompression-bomb limit"):
        src.read(1.0)
    assert capfd.readouterr().err == ""  # no Pillow warning


def test_a_bomb_in_a_rosbag_is_stop_malformed_frame(fp32_bundle, tmp_path, capfd):
    bag = write_compressed_bag(tmp_path / "bag", [png_header(12000, 12000)])
    assert main(["run", "--bundle", str(fp32_bundle), "--rosbag", str(bag),
                 "--topic", "/camera/compressed"]) == 1  # fmt: skip
    out, err = capfd.readouterr()
    record = json.loads(out.strip().splitlines()[0])
    assert record["action_id"] == 0 and record["reason"].startswith("malformed_frame")
    assert "144000000 pixels is over the decompression-bomb limit" in record["reason"]
    assert "Warning" not in err and "DecompressionBomb" not in err

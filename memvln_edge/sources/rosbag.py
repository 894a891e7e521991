"""A rosbag2 recording as a finite frame source (`--rosbag PATH --topic /camera/color/image_raw`).

Reads ``sensor_msgs/msg/Image`` (rgb8, bgr8, rgba8, bgra8, mono8, mono16/16UC1) or
``sensor_msgs/msg/CompressedImage`` (JPEG/PNG) messages of one topic, in recorded order, with the
pure-Python ``rosbags`` package (the `ros` extra; no ROS installation). One message per read, then
SourceEnded. Rows padded beyond width x channels (``step``) are cropped.
"""

from __future__ import annotations

import io
import re
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from memvln_edge.errors import MemVLNError, SourceError
from memvln_edge.sources.base import Frame, FrameInvalid, FrameSource, SourceEnded

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"

# encoding -> (channels, dtype, channel order to take for RGB)
ENCODINGS: dict[str, tuple[int, str, tuple[int, ...]]] = {
    "rgb8": (3, "u1", (0, 1, 2)),
    "bgr8": (3, "u1", (2, 1, 0)),
    "rgba8": (4, "u1", (0, 1, 2)),
    "bgra8": (4, "u1", (2, 1, 0)),
    "mono8": (1, "u1", (0, 0, 0)),
    "8UC1": (1, "u1", (0, 0, 0)),
    "8UC3": (3, "u1", (0, 1, 2)),
    "mono16": (1, "u2", (0, 0, 0)),
    "16UC1": (1, "u2", (0, 0, 0)),
}


def image_to_rgb(msg: Any, where: str = "image") -> np.ndarray:
    """A sensor_msgs/Image as HxWx3 uint8 RGB (16-bit scaled onto 0..255). Raises FrameInvalid."""
    enc = ENCODINGS.get(msg.encoding)
    if enc is None:
        raise FrameInvalid(
            f"{where}: encoding {msg.encoding!r} is not supported; expected one of "
            f"{', '.join(ENCODINGS)}"
        )
    channels, kind, order = enc
    dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    row = msg.width * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.width == 0 or msg.height == 0 or msg.step < row or data.size < msg.step * msg.height:
        raise FrameInvalid(
            f"{where}: {msg.width}x{msg.height} {msg.encoding} with step {msg.step} and "
            f"{data.size} bytes; expected step >= {row} and step x height bytes"
        )
    rows = data[: msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    pixels = rows.copy().view(dtype).reshape(msg.height, msg.width, channels)
    if dtype.itemsize == 2:
        pixels = (pixels.astype(np.uint32) * 255 // 65535).astype(np.uint8)
    return np.ascontiguousarray(pixels[:, :, list(order)].astype(np.uint8))


def compressed_to_rgb(msg: Any, where: str = "image") -> np.ndarray:
    """A sensor_msgs/CompressedImage (JPEG or PNG) as HxWx3 uint8 RGB, 16-bit grey scaled as the
    images source scales it. Raises FrameInvalid for data that does not decode and, from the
    header alone (before any pixel is decoded), for an image over Pillow's decompression-bomb
    limit, as the images source does: a small PNG can declare gigabytes. Pillow writes nothing
    to stderr."""
    from PIL import Image

    from memvln_edge.sources.images import to_rgb8

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(bytes(msg.data)), formats=("JPEG", "PNG")) as img:
                return np.ascontiguousarray(to_rgb8(img), dtype=np.uint8)
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        size = re.search(r"\((\d+) pixels\)", str(exc))  # Pillow names the size, not w x h
        raise FrameInvalid(
            f"{where}: compressed image ({msg.format!r}) of "
            f"{size.group(1) if size else 'too many'} pixels is over the decompression-bomb "
            f"limit; expected at most {Image.MAX_IMAGE_PIXELS} pixels "
            "(PIL.Image.MAX_IMAGE_PIXELS)"
        ) from None
    except Exception as exc:  # Pillow's decoders raise many types on malformed data
        raise FrameInvalid(
            f"{where}: compressed image ({msg.format!r}) cannot be decoded "
            f"({type(exc).__name__}); expected JPEG or PNG"
        ) from None


class RosbagSource(FrameSource):
    """The images of ``topic`` in the rosbag2 directory ``path``, in recorded order."""

    is_live = False

    def __init__(self, path: str | Path, topic: str | None = None) -> None:
        if not topic:
            raise MemVLNError(
                f"--rosbag {path}: no --topic given; expected the image topic, e.g. "
                "--topic /camera/color/image_raw"
            )
        self.path, self.topic = Path(path), topic
        self._reader = None
        self._messages = None
        self._msgtype = ""
        self._typestore = None
        self._index = 0

    @property
    def name(self) -> str:
        return f"rosbag {self.path} {self.topic}"

    def open(self) -> None:
        if self._reader is not None:
            return
        try:
            from rosbags.rosbag2 import Reader
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise SourceError(
                f"{self.name}: needs the rosbags package; expected `pip install memvln-edge[ros]`"
            ) from None
        if not self.path.is_dir():
            raise SourceError(f"{self.name}: not a directory; expected a rosbag2 bag directory")
        try:
            reader = Reader(self.path)
            reader.open()
        except Exception as exc:  # rosbags raises its own ReaderError for broken bags
            raise SourceError(
                f"{self.name}: cannot be read ({type(exc).__name__}: {str(exc)[:160]}); "
                "expected a rosbag2 directory with metadata.yaml"
            ) from None
        connections = [c for c in reader.connections if c.topic == self.topic]
        if not connections:
            topics = sorted({c.topic for c in reader.connections})
            reader.close()
            raise SourceError(
                f"{self.name}: the bag has no topic {self.topic}; expected one of "
                f"{', '.join(topics) or '(none)'}"
            )
        msgtype = connections[0].msgtype
        if msgtype not in (IMAGE, COMPRESSED):
            reader.close()
            raise SourceError(
                f"{self.name}: topic type {msgtype}; expected {IMAGE} or {COMPRESSED}"
            )
        self._reader, self._msgtype = reader, msgtype
        self._typestore = get_typestore(Stores.ROS2_HUMBLE)
        self._messages = reader.messages(connections=connections)

    def read(self, timeout: float = 1.0) -> Frame:
        if self._messages is None:
            raise SourceError(f"{self.name}: read() before open(); expected open() first")
        try:
            connection, _, raw = next(self._messages)
        except StopIteration:
            raise SourceEnded(self.name) from None
        where = f"{self.name} message {self._index}"
        index = self._index
        self._index += 1
        try:
            msg = self._typestore.deserialize_cdr(raw, connection.msgtype)
        except Exception as exc:
            raise FrameInvalid(f"{where}: cannot be deserialised ({type(exc).__name__})") from None
        convert = image_to_rgb if self._msgtype == IMAGE else compressed_to_rgb
        return Frame(convert(msg, where), index, time.monotonic())

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
        self._reader = self._messages = None

"""Which frame source `memvln-edge run` reads: a frozen spec that checks itself, and the source
it names (``source_for``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from memvln_edge.errors import Field, SettingError
from memvln_edge.sources import make_source
from memvln_edge.sources.rosbag import RosbagSource

KINDS = ("camera", "video", "images", "sim", "rosbag")


@dataclass(frozen=True)
class SourceSpec:
    """At most one of ``camera`` (a V4L2 device or an index), ``video``, ``images`` (a folder),
    ``sim`` (miniworld[:FAMILY]) and ``rosbag`` (with its image ``topic``); none: the simulator.
    ``realtime`` replays a video at its frame rate, like a camera; ``seed`` is the simulator's
    episode seed (>= 0, as numpy and gymnasium take)."""

    camera: str | None = None
    video: str | None = None
    images: str | None = None
    sim: str | None = None
    rosbag: str | None = None
    topic: str | None = None
    realtime: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        given = [Field(k) for k in KINDS if getattr(self, k) is not None]
        if len(given) > 1:
            raise SettingError(
                "{} and {} exclude each other; expected one source", given[0], given[1]
            )
        if self.realtime and self.video is None:
            raise SettingError(
                "{} is a {} option; expected it with {} FILE",
                Field("realtime"),
                Field("video"),
                Field("video"),
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise SettingError(
                "{} {} is not valid; expected an integer >= 0", Field("seed"), self.seed
            )

    @property
    def default(self) -> bool:
        """No source named: the embedded default run's simulator."""
        return all(getattr(self, k) is None for k in KINDS)


def source_for(spec: SourceSpec, profile: Any, resolution: int | None = None) -> Any:
    """The (unopened) source ``spec`` names; a camera with the profile's camera settings, the
    simulator rendering at ``resolution`` (the policy's largest tier: what a sim-trained policy
    saw)."""
    make = make_source
    if spec.camera is not None:
        device: Any = int(spec.camera) if spec.camera.isdigit() else spec.camera
        cam = profile.camera
        return make("camera", device, width=cam.width, height=cam.height, fps=cam.fps)
    if spec.video is not None:
        return make("video", spec.video, realtime=spec.realtime)
    if spec.images is not None:
        return make("images", spec.images)
    if spec.rosbag is not None:
        return RosbagSource(spec.rosbag, topic=spec.topic)
    return make("sim", spec.sim or "miniworld", seed=spec.seed, resolution=resolution)

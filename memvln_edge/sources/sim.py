"""A simulator as a frame source: `--sim miniworld[:FAMILY]`.

The source is also the actuator: the control loop hands it each step record and it executes the
record's VLN-CE low-level steps in the simulator, so the next read returns the frame after them.
The episode (instruction, scene, goal) comes from the family's generator and a seed. A STOP, the
env's own episode end, or `max_low_level_steps` ends the source (SourceEnded); the VLN-CE metrics
of the run are available from `episode_metrics()`.
"""

from __future__ import annotations

import time
from typing import Any

from memvln_edge.actions import LowLevel, to_low_level
from memvln_edge.metrics import VLNCE_MAX_STEPS, episode_metrics
from memvln_edge.sim import make_env, make_episode
from memvln_edge.sources.base import Frame, FrameSource, SourceEnded


class SimSource(FrameSource):
    is_live = False

    def __init__(self, env: Any, episode: Any, max_low_level_steps: int = VLNCE_MAX_STEPS) -> None:
        self.env = env
        self.episode = episode
        self.instruction = episode.instruction
        self.max_low_level_steps = max_low_level_steps
        self._frame = None
        self._index = 0
        self._done = False
        self._positions: list[Any] = []
        self._distances: list[float] = []
        self._stop_called = False
        self._steps = 0

    @classmethod
    def from_spec(cls, spec: str, seed: int = 0, resolution: int | None = None) -> SimSource:
        """`miniworld` or `miniworld:FAMILY`; the episode is the family's episode for `seed`."""
        env, family = make_env(spec, resolution=resolution or 128)
        return cls(env, make_episode(family, seed))

    @property
    def name(self) -> str:
        return f"sim:{self.episode.family}#{self.episode.seed}"

    def open(self) -> None:
        if self._frame is None:
            self._frame = self.env.reset(self.episode)
            self._positions = [self.env.pose.position]

    def read(self, timeout: float = 1.0) -> Frame:
        if self._done:
            raise SourceEnded(self.name)
        self.open()
        frame = Frame(self._frame, self._index, time.monotonic())
        self._index += 1
        return frame

    def apply(self, record: dict[str, Any]) -> None:
        """Execute a step record's low-level steps (a STOP record ends the episode).

        A simulator takes VLN-CE steps whatever the profile's executor mode: a velocity-mode
        record (a robot profile driving the sim) is executed as its action's low-level steps."""
        if "low_level" in record:
            names = record["low_level"]
        else:
            names = [s.name for s in to_low_level(int(record.get("action_id", 0)))]
        for name in names:
            if self._done:
                return
            result = self.env.step(LowLevel[name])
            self._steps += 1
            self._frame = result.frame
            self._positions.append(result.pose.position)
            self._distances.append(self.env.distance_to_goal())
            if result.done:
                self._stop_called = LowLevel[name] == LowLevel.STOP
                self._done = True
            elif self._steps >= self.max_low_level_steps:
                self._done = True

    def episode_metrics(self) -> dict[str, float] | None:
        if not self._distances:
            return None
        e = self.episode
        return episode_metrics(
            self._positions,
            self._distances,
            self._stop_called,
            e.geodesic_distance,
            e.reference_path,
            e.success_distance,
        )

    def close(self) -> None:
        self.env.close()
        self._frame = None

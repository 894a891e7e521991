"""The simulator contract: poses, episodes, step results and the abstract ``NavEnv``.

Coordinates are on the ground plane (x, z), metres, as in MiniWorld and in Habitat (both y-up).
Yaw follows MiniWorld: 0 faces +x, the heading vector is (cos yaw, -sin yaw) in (x, z), and a LEFT
turn adds ``TURN_STEP_DEG``. Habitat rotations are converted to this convention when read.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from memvln_edge.actions import LowLevel

if TYPE_CHECKING:
    from types import TracebackType

Point = tuple[float, float]


@dataclass(frozen=True)
class Pose:
    """Agent pose on the ground plane; yaw in degrees, left positive."""

    x: float
    z: float
    yaw_deg: float

    @property
    def position(self) -> Point:
        return (self.x, self.z)

    @property
    def heading(self) -> Point:
        """Unit vector the agent faces (MiniWorld's ``dir_vec`` without y)."""
        yaw = math.radians(self.yaw_deg)
        return (math.cos(yaw), -math.sin(yaw))


@dataclass(frozen=True)
class Rect:
    """An axis-aligned room footprint (walls on its four edges)."""

    min_x: float
    max_x: float
    min_z: float
    max_z: float


@dataclass(frozen=True)
class Portal:
    """An opening between two touching rooms (indices into ``Scene.rooms``).

    Exactly one of the spans is set: (min_x, max_x) for a wall of constant z, (min_z, max_z) for
    a wall of constant x. These are MiniWorld's ``connect_rooms`` arguments.
    """

    room_a: int
    room_b: int
    min_x: float | None = None
    max_x: float | None = None
    min_z: float | None = None
    max_z: float | None = None


@dataclass(frozen=True)
class SceneObject:
    """A coloured object on the floor; ``radius`` is its collision radius in MiniWorld."""

    kind: str
    color: str
    x: float
    z: float
    radius: float
    size: float
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class Scene:
    """Everything a backend needs to rebuild a generated scene without any randomness."""

    rooms: tuple[Rect, ...]
    portals: tuple[Portal, ...] = ()
    objects: tuple[SceneObject, ...] = ()
    target: int | None = None
    wall_tex: str = "brick_wall"
    floor_tex: str = "asphalt"


@dataclass(frozen=True)
class Episode:
    """One navigation task. Frozen and hashable, so planners can be cached per episode.

    ``reference_path`` is dense (one point per 0.25 m, start and goal included), like the
    ``locations`` of VLN-CE's ``_gt.json.gz``; nDTW normalises by its length. ``geodesic_distance``
    is the shortest-path length from start to goal (SPL's denominator). ``scene`` is None for
    episodes whose geometry lives elsewhere (Habitat scene files).
    """

    episode_id: str
    family: str
    seed: int
    instruction: str
    start: Pose
    goal: Point
    reference_path: tuple[Point, ...]
    success_distance: float
    geodesic_distance: float
    scene: Scene | None = None
    scene_id: str = ""
    # Up-axis coordinates (start, goal) for 3D simulators (Habitat y); 0 for MiniWorld's floor.
    heights: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class StepResult:
    """What one low-level step returns: the new RGB frame (HxWx3 uint8), the pose, done."""

    frame: np.ndarray
    pose: Pose
    done: bool


class NavEnv(abc.ABC):
    """A discrete VLN-CE style environment: FORWARD 0.25 m, LEFT/RIGHT 15 deg, STOP.

    STOP ends the episode (``done=True``) without moving; stepping a finished episode raises
    MemVLNError. Implementations document whether ``distance_to_goal`` is geodesic or euclidean.
    Use as a context manager so the renderer is released.
    """

    @abc.abstractmethod
    def reset(self, episode: Episode) -> np.ndarray:
        """Rebuild the scene for ``episode``, place the agent at its start, return the frame."""

    @abc.abstractmethod
    def step(self, low_level: LowLevel) -> StepResult:
        """Execute one low-level action."""

    @abc.abstractmethod
    def distance_to_goal(self) -> float:
        """Distance in metres from the agent to the current episode's goal."""

    @property
    @abc.abstractmethod
    def pose(self) -> Pose:
        """The agent's current pose."""

    @property
    @abc.abstractmethod
    def episode(self) -> Episode:
        """The episode passed to the last ``reset``; raises MemVLNError before any reset."""

    def close(self) -> None:  # noqa: B027 - optional hook, most backends need nothing
        """Release simulator resources."""

    def __enter__(self) -> NavEnv:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

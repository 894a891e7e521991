"""Habitat VLN-CE adapter: R2R-CE / RxR-CE episode files (pure json/gzip) and a lazy habitat env.

The reader needs neither habitat-lab nor habitat-sim. An episode file is a json.gz with
``{"episodes": [{episode_id, scene_id, start_position [x, y, z], start_rotation [x, y, z, w],
goals: [{position, radius}], reference_path, instruction: {instruction_text}, info?}]}``; the
optional ``*_gt.json.gz`` maps episode ids to ``{"locations": [[x, y, z], ...]}``, the dense
per-step expert path that VLN-CE's nDTW compares against. Habitat is y-up, so the ground plane
is (x, z), the same as MiniWorld's; headings are converted to ``Pose``'s yaw convention.

``HabitatNavEnv`` imports habitat_sim only when constructed; it is not installable from PyPI
(conda ``aihabitat`` channel or a source build), so dev machines without it skip its tests.
"""

from __future__ import annotations

import gzip
import json
import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from memvln_edge.actions import FORWARD_STEP_M, TURN_STEP_DEG, LowLevel
from memvln_edge.errors import MemVLNError, where
from memvln_edge.sim.base import Episode, NavEnv, Point, Pose, StepResult
from memvln_edge.sim.planner import densify

HABITAT_SUCCESS_DISTANCE = 3.0  # VLN-CE's SUCCESS_DISTANCE
_REQUIRED = ("episode_id", "scene_id", "start_position", "start_rotation", "goals", "instruction")


def _read_json_gz(path: Path) -> Any:
    try:
        with gzip.open(path, "rt", encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise MemVLNError(
            f"{path}: file not found; expected a VLN-CE .json.gz episode file"
        ) from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise MemVLNError(f"{path}: not a gzipped JSON file ({e})") from None


def yaw_from_quaternion(q: Iterable[float]) -> float:
    """Pose yaw (deg) of a habitat rotation [x, y, z, w]: where it turns habitat's forward (-z)."""
    x, y, z, w = (float(c) for c in q)
    u, v = np.array([x, y, z]), np.array([0.0, 0.0, -1.0])
    fwd = v + 2.0 * w * np.cross(u, v) + 2.0 * np.cross(u, np.cross(u, v))
    return math.degrees(math.atan2(-fwd[2], fwd[0]))


def quaternion_from_yaw(yaw_deg: float) -> list[float]:
    """Habitat rotation [x, y, z, w] about +y for a Pose yaw (yaw 90 = habitat's identity)."""
    theta = math.radians(yaw_deg - 90.0)
    return [0.0, math.sin(theta / 2), 0.0, math.cos(theta / 2)]


def _xz(p: Iterable[float]) -> Point:
    x, _, z = (float(c) for c in p)
    return (x, z)


def _episode(
    raw: Mapping[str, Any], gt: Mapping[str, Any] | None, src: Path, family: str
) -> Episode:
    missing = [k for k in _REQUIRED if k not in raw]
    if missing:
        raise MemVLNError(
            f"{where(src, 'episode ' + str(raw.get('episode_id', '?')))} lacks {', '.join(missing)}; "
            f"expected fields {', '.join(_REQUIRED)}"
        )
    eid = str(raw["episode_id"])
    if not raw["goals"]:
        raise MemVLNError(
            f"{where(src, 'episode ' + eid)}: goals is empty; expected one goal position"
        )
    goal3 = raw["goals"][0]["position"]
    start3 = raw["start_position"]
    if gt is not None and eid in gt:
        reference = tuple(_xz(p) for p in gt[eid]["locations"])
    else:
        sparse = [start3, *raw.get("reference_path", []), goal3]
        reference = densify([_xz(p) for p in sparse])
    info = raw.get("info") or {}
    geodesic = info.get("geodesic_distance")
    if geodesic is None:  # no navmesh here: the reference polyline's length is the best estimate
        pts = np.asarray(reference)
        geodesic = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    return Episode(
        episode_id=eid,
        family=family,
        seed=int(eid) if eid.isdigit() else 0,
        instruction=str(raw["instruction"].get("instruction_text", "")),
        start=Pose(*_xz(start3), yaw_from_quaternion(raw["start_rotation"])),
        goal=_xz(goal3),
        reference_path=reference,
        success_distance=HABITAT_SUCCESS_DISTANCE,
        geodesic_distance=float(geodesic),
        scene=None,
        scene_id=str(raw["scene_id"]),
        heights=(float(start3[1]), float(goal3[1])),
    )


def load_vlnce_episodes(
    path: str | os.PathLike[str],
    gt_path: str | os.PathLike[str] | None = None,
    family: str = "habitat",
) -> list[Episode]:
    """Read an R2R-CE / RxR-CE episode file (and optionally its ``_gt.json.gz``) into Episodes.

    With a gt file the dense ``locations`` become ``reference_path`` (as VLN-CE's nDTW uses);
    without one the sparse reference path is resampled every 0.25 m. Raises MemVLNError for a
    missing or malformed file, naming the file and the field.
    """
    src = Path(path)
    data = _read_json_gz(src)
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        raise MemVLNError(f"{where(src, 'episodes')} is missing; expected a list of episodes")
    gt = _read_json_gz(Path(gt_path)) if gt_path is not None else None
    return [_episode(raw, gt, src, family) for raw in data["episodes"]]


class HabitatNavEnv(NavEnv):
    """habitat-sim behind ``NavEnv``: VLN-CE's actions, an RGB camera, navmesh geodesic distance.

    ``scenes_dir`` is joined with each episode's ``scene_id`` (e.g. ``mp3d/X/X.glb``).
    Raises MemVLNError when habitat-sim is not installed.
    """

    def __init__(
        self, scenes_dir: str | os.PathLike[str] = "data/scene_datasets", resolution: int = 224
    ) -> None:
        try:
            import habitat_sim
        except ImportError:
            raise MemVLNError(
                "habitat-sim is not installed; install it from conda (-c aihabitat habitat-sim headless) "
                "to run Habitat VLN-CE episodes, or use env 'miniworld'"
            ) from None
        self._hs = habitat_sim
        self.scenes_dir = Path(scenes_dir)
        self.resolution = resolution
        self._sim = None
        self._scene: str | None = None
        self._episode: Episode | None = None
        self._done = False

    def _config(self, scene_path: str):  # noqa: ANN202
        hs = self._hs
        sim_cfg = hs.SimulatorConfiguration()
        sim_cfg.scene_id = scene_path
        rgb = hs.CameraSensorSpec()
        rgb.uuid, rgb.sensor_type = "rgb", hs.SensorType.COLOR
        rgb.resolution = [self.resolution, self.resolution]
        rgb.position = [0.0, 1.25, 0.0]
        agent = hs.agent.AgentConfiguration()
        agent.sensor_specifications = [rgb]
        agent.action_space = {
            "move_forward": hs.agent.ActionSpec(
                "move_forward", hs.agent.ActuationSpec(amount=FORWARD_STEP_M)
            ),
            "turn_left": hs.agent.ActionSpec(
                "turn_left", hs.agent.ActuationSpec(amount=TURN_STEP_DEG)
            ),
            "turn_right": hs.agent.ActionSpec(
                "turn_right", hs.agent.ActuationSpec(amount=TURN_STEP_DEG)
            ),
        }
        return hs.Configuration(sim_cfg, [agent])

    def _rgb(self) -> np.ndarray:
        return np.ascontiguousarray(
            self._sim.get_sensor_observations()["rgb"][..., :3], dtype=np.uint8
        )

    def reset(self, episode: Episode) -> np.ndarray:
        scene_path = str(self.scenes_dir / episode.scene_id)
        if self._sim is None or self._scene != scene_path:
            self.close()
            self._sim, self._scene = self._hs.Simulator(self._config(scene_path)), scene_path
        state = self._hs.AgentState()
        state.position = np.array(
            [episode.start.x, episode.heights[0], episode.start.z], dtype=np.float32
        )
        state.rotation = self._hs.utils.common.quat_from_coeffs(
            quaternion_from_yaw(episode.start.yaw_deg)
        )
        self._sim.get_agent(0).set_state(state)
        self._episode, self._done = episode, False
        return self._rgb()

    def step(self, low_level: LowLevel) -> StepResult:
        if self._sim is None or self._episode is None:
            raise MemVLNError("the environment has no episode; call reset(episode) first")
        if self._done:
            raise MemVLNError(
                f"episode {self._episode.episode_id!r} is over (STOP was called); call reset"
            )
        action = LowLevel(low_level)
        if action is LowLevel.STOP:
            self._done = True
            frame = self._rgb()
        else:
            name = {
                LowLevel.FORWARD: "move_forward",
                LowLevel.LEFT: "turn_left",
                LowLevel.RIGHT: "turn_right",
            }
            frame = np.ascontiguousarray(
                self._sim.step(name[action])["rgb"][..., :3], dtype=np.uint8
            )
        return StepResult(frame, self.pose, self._done)

    @property
    def pose(self) -> Pose:
        state = self._sim.get_agent(0).get_state()
        q = state.rotation
        return Pose(
            float(state.position[0]),
            float(state.position[2]),
            yaw_from_quaternion([q.x, q.y, q.z, q.w]),
        )

    @property
    def episode(self) -> Episode:
        if self._episode is None:
            raise MemVLNError("the environment has no episode; call reset(episode) first")
        return self._episode

    def distance_to_goal(self) -> float:
        """Geodesic distance on the scene's navmesh (habitat's pathfinder), as VLN-CE measures."""
        ep = self.episode
        path = self._hs.ShortestPath()
        path.requested_start = self._sim.get_agent(0).get_state().position
        path.requested_end = np.array([ep.goal[0], ep.heights[1], ep.goal[1]], dtype=np.float32)
        self._sim.pathfinder.find_path(path)
        return float(path.geodesic_distance)

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
            self._sim = None

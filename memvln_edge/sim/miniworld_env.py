"""MiniWorld backend: rebuilds a generated ``Episode`` scene and steps it like VLN-CE.

Rendering is headless (pyglet's EGL path, Mesa on machines without a GPU). Domain randomisation is
off and MiniWorld's step noise is replaced by exact VLN-CE steps: FORWARD 0.25 m, turns 15 deg, no
drift. A FORWARD into a wall or an object does not move the agent (MiniWorld's collision rule;
Habitat would slide along the wall instead). ``distance_to_goal`` is geodesic (see
``memvln_edge.sim.planner``).
"""

from __future__ import annotations

import contextlib
import math
import sys

import numpy as np

from memvln_edge.actions import FORWARD_STEP_M, TURN_STEP_DEG, LowLevel
from memvln_edge.errors import MemVLNError
from memvln_edge.sim.base import Episode, NavEnv, Pose, StepResult
from memvln_edge.sim.planner import geodesic_distance

DEFAULT_RESOLUTION = 128


def _import_miniworld():  # noqa: ANN202 - returns modules
    # Must be set before miniworld imports pyglet.gl, or pyglet looks for an X display.
    import pyglet

    pyglet.options["headless"] = True
    try:
        import miniworld.entity as entity
        import miniworld.miniworld as core
        from miniworld.params import DEFAULT_PARAMS
    except ImportError as e:  # pragma: no cover - depends on the install
        raise MemVLNError(f"MiniWorld is not usable ({e}); install the 'sim' extra") from e
    return core, entity, DEFAULT_PARAMS


def _vlnce_params(default_params):  # noqa: ANN001, ANN202
    """MiniWorld params with every range collapsed to its default, then VLN-CE's step sizes."""
    params = default_params.no_random()
    params.set("forward_step", FORWARD_STEP_M)
    params.set("forward_drift", 0.0)
    params.set("turn_step", TURN_STEP_DEG)
    return params


_OBJECT_FACTORIES = {
    "box": lambda entity, o: entity.Box(color=o.color, size=o.size),
    "ball": lambda entity, o: entity.Ball(color=o.color, size=o.size),
}


def _world_class(core, entity):  # noqa: ANN001, ANN202
    class EpisodeWorld(core.MiniWorldEnv):
        """A MiniWorldEnv whose world is the scene of ``self.nav_episode``."""

        def __init__(self, episode: Episode, resolution: int, params) -> None:  # noqa: ANN001
            self.nav_episode = episode
            super().__init__(
                max_episode_steps=2**31 - 1,  # run_episode owns the step budget
                obs_width=resolution,
                obs_height=resolution,
                window_width=64,  # the human-view framebuffer is never shown
                window_height=64,
                params=params,
                domain_rand=False,
            )

        def _gen_world(self) -> None:
            scene = self.nav_episode.scene
            rooms = [
                self.add_rect_room(
                    min_x=r.min_x,
                    max_x=r.max_x,
                    min_z=r.min_z,
                    max_z=r.max_z,
                    wall_tex=scene.wall_tex,
                    floor_tex=scene.floor_tex,
                )
                for r in scene.rooms
            ]
            for p in scene.portals:
                self.connect_rooms(
                    rooms[p.room_a],
                    rooms[p.room_b],
                    min_x=p.min_x,
                    max_x=p.max_x,
                    min_z=p.min_z,
                    max_z=p.max_z,
                )
            for o in scene.objects:
                ent = _OBJECT_FACTORIES[o.kind](entity, o)
                self.place_entity(ent, pos=np.array([o.x, 0.0, o.z]), dir=math.radians(o.yaw_deg))
            s = self.nav_episode.start
            self.place_agent(pos=np.array([s.x, 0.0, s.z]), dir=math.radians(s.yaw_deg))

    return EpisodeWorld


class MiniWorldNavEnv(NavEnv):
    """MiniWorld behind the ``NavEnv`` interface; frames are ``resolution`` x ``resolution`` RGB.

    The GL context is created on the first ``reset`` and reused for later episodes.
    """

    def __init__(self, resolution: int = DEFAULT_RESOLUTION) -> None:
        if not isinstance(resolution, int) or resolution < 8:
            raise MemVLNError(
                f"resolution {resolution!r} is not valid; expected an integer >= 8 pixels"
            )
        self.resolution = resolution
        self._world = None
        self._episode: Episode | None = None
        self._frame: np.ndarray | None = None
        self._done = False

    def reset(self, episode: Episode) -> np.ndarray:
        if episode.scene is None:
            raise MemVLNError(
                f"episode {episode.episode_id!r} has no scene; MiniWorld needs a generated episode"
            )
        # MiniWorld prints GL notes ("Falling back to num_samples=4") with print(): they go to
        # stderr, since stdout carries the run's JSON records.
        with contextlib.redirect_stdout(sys.stderr):
            if self._world is None:
                core, entity, default_params = _import_miniworld()
                self._world = _world_class(core, entity)(
                    episode, self.resolution, _vlnce_params(default_params)
                )
            self._world.nav_episode = episode
            obs, _ = self._world.reset(seed=episode.seed)
        self._episode, self._frame, self._done = episode, obs, False
        return obs

    def _require_world(self):  # noqa: ANN202
        if self._world is None or self._episode is None:
            raise MemVLNError("the environment has no episode; call reset(episode) first")
        return self._world

    def step(self, low_level: LowLevel) -> StepResult:
        world = self._require_world()
        if self._done:
            raise MemVLNError(
                f"episode {self._episode.episode_id!r} is over (STOP was called); call reset"
            )
        action = LowLevel(low_level)
        if action is LowLevel.STOP:
            self._done = True
        else:
            mw = {
                LowLevel.FORWARD: world.actions.move_forward,
                LowLevel.LEFT: world.actions.turn_left,
                LowLevel.RIGHT: world.actions.turn_right,
            }[action]
            self._frame, *_ = world.step(mw)
        return StepResult(frame=self._frame, pose=self.pose, done=self._done)

    @property
    def pose(self) -> Pose:
        agent = self._require_world().agent
        return Pose(float(agent.pos[0]), float(agent.pos[2]), math.degrees(agent.dir))

    @property
    def episode(self) -> Episode:
        self._require_world()
        return self._episode

    def distance_to_goal(self) -> float:
        """Geodesic distance through the scene's free space (metres)."""
        p = self.pose
        return geodesic_distance(self.episode, p.x, p.z)

    def close(self) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None

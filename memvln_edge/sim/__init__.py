"""Evaluation environments: MiniWorld always, Habitat VLN-CE when habitat-sim is installed.

Importing this package loads neither simulator; ``make_env`` imports the backend it needs.

>>> from memvln_edge.sim import make_env, make_episodes
>>> env, family = make_env("miniworld:hallway")          # doctest: +SKIP
>>> episodes = make_episodes(family, range(10))          # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Callable

from memvln_edge.sim.base import (
    Episode,
    NavEnv,
    Point,
    Portal,
    Pose,
    Rect,
    Scene,
    SceneObject,
    StepResult,
)
from memvln_edge.sim.expert import (
    compress_low_level,
    expert_act_fn,
    expert_action,
    expert_mid_level_action,
    mid_level_from_pose,
)
from memvln_edge.sim.habitat_env import HABITAT_SUCCESS_DISTANCE, load_vlnce_episodes
from memvln_edge.sim.planner import geodesic_distance, shortest_path
from memvln_edge.sim.scenes import (
    DEFAULT_FAMILY,
    FAMILIES,
    MINIWORLD_SUCCESS_DISTANCE,
    Family,
    list_families,
    make_episode,
    make_episodes,
)
from memvln_edge.sim.specs import EnvSpec, parse_env_spec, parse_seeds


def _miniworld(resolution: int) -> NavEnv:
    from memvln_edge.sim.miniworld_env import MiniWorldNavEnv

    return MiniWorldNavEnv(resolution=resolution)


# Env backends by the name used in specs; each factory takes the frame resolution.
ENV_BACKENDS: dict[str, Callable[[int], NavEnv]] = {"miniworld": _miniworld}


def make_env(spec: str = "miniworld", resolution: int = 128) -> tuple[NavEnv, str]:
    """Parse ``spec`` ("miniworld" or "miniworld:FAMILY") and build its env; returns (env, family)."""
    parsed = parse_env_spec(spec)
    return ENV_BACKENDS[parsed.env](resolution), parsed.family


__all__ = [
    "DEFAULT_FAMILY",
    "ENV_BACKENDS",
    "FAMILIES",
    "HABITAT_SUCCESS_DISTANCE",
    "MINIWORLD_SUCCESS_DISTANCE",
    "EnvSpec",
    "Episode",
    "Family",
    "NavEnv",
    "Point",
    "Portal",
    "Pose",
    "Rect",
    "Scene",
    "SceneObject",
    "StepResult",
    "compress_low_level",
    "expert_act_fn",
    "expert_action",
    "expert_mid_level_action",
    "geodesic_distance",
    "list_families",
    "load_vlnce_episodes",
    "make_env",
    "make_episode",
    "make_episodes",
    "mid_level_from_pose",
    "parse_env_spec",
    "parse_seeds",
    "shortest_path",
]

"""VLN-CE metrics (habitat_extensions/measures.py of VLN-CE and habitat's Success/SPL), numpy only.

Conventions copied from VLN-CE:

- distances to the goal are geodesic (the env decides; see ``NavEnv.distance_to_goal``), and are
  sampled after every action, not at the start: oracle success ignores the start position;
- comparisons with the success distance are strict (``d < success_distance``);
- path length is the euclidean length of the visited positions, start included;
- nDTW's agent path is the positions after each action with consecutive duplicates dropped
  (turns do not add points); the reference is the dense ``reference_path``. VLN-CE defaults to
  ``fastdtw``, an approximation; this computes exact DTW, the definition of Magalhaes et al. 2019.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from memvln_edge.actions import LowLevel
from memvln_edge.errors import MemVLNError

if TYPE_CHECKING:
    from memvln_edge.sim.base import Episode, NavEnv, Pose

VLNCE_MAX_STEPS = 500
METRIC_KEYS = ("ne", "os", "sr", "spl", "ndtw", "steps", "path_length")


def _points(path: Sequence[Sequence[float]]) -> np.ndarray:
    return np.asarray(path, dtype=float).reshape(-1, 2)


def navigation_error(distances_to_goal: Sequence[float]) -> float:
    """NE: distance to the goal at the end of the episode."""
    if len(distances_to_goal) == 0:
        raise MemVLNError("navigation_error needs at least one distance; got an empty sequence")
    return float(distances_to_goal[-1])


def oracle_success(distances_to_goal: Sequence[float], success_distance: float) -> float:
    """OS: 1.0 if any recorded distance is below ``success_distance``."""
    return float(any(d < success_distance for d in distances_to_goal))


def success(stop_called: bool, final_distance: float, success_distance: float) -> float:
    """SR for one episode: the agent called STOP and ended within ``success_distance``."""
    return float(bool(stop_called) and final_distance < success_distance)


def path_length(positions: Sequence[Sequence[float]]) -> float:
    """Sum of euclidean steps between consecutive positions."""
    pts = _points(positions)
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0


def spl(succeeded: float, shortest_path_length: float, agent_path_length: float) -> float:
    """SPL = S * l / max(p, l), l the shortest-path (geodesic) length start->goal, p the path length."""
    denom = max(agent_path_length, shortest_path_length)
    return float(succeeded) * shortest_path_length / denom if denom > 0 else float(succeeded)


def dtw(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]]) -> float:
    """Dynamic time warping with euclidean point cost: the cheapest monotone alignment of a and b.

    D[i, j] = |a_i - b_j| + min(D[i-1, j], D[i, j-1], D[i-1, j-1]), D[0, 0] = |a_0 - b_0|.
    """
    pa, pb = _points(a), _points(b)
    if len(pa) == 0 or len(pb) == 0:
        raise MemVLNError(f"dtw needs two non-empty paths; got lengths {len(pa)} and {len(pb)}")
    cost = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2)
    acc = np.full((len(pa) + 1, len(pb) + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, len(pa) + 1):
        row, prev = acc[i], acc[i - 1]
        for j in range(1, len(pb) + 1):
            row[j] = cost[i - 1, j - 1] + min(prev[j], row[j - 1], prev[j - 1])
    return float(acc[-1, -1])


def dedup_consecutive(path: Sequence[Sequence[float]]) -> np.ndarray:
    """Drop points equal to their predecessor (VLN-CE records a location only when it changes)."""
    pts = _points(path)
    if len(pts) < 2:
        return pts
    keep = np.concatenate([[True], np.any(pts[1:] != pts[:-1], axis=1)])
    return pts[keep]


def ndtw(
    agent_path: Sequence[Sequence[float]],
    reference_path: Sequence[Sequence[float]],
    success_distance: float,
) -> float:
    """nDTW = exp(-DTW(agent, reference) / (len(reference) * success_distance))."""
    ref = _points(reference_path)
    return float(math.exp(-dtw(dedup_consecutive(agent_path), ref) / (len(ref) * success_distance)))


def episode_metrics(
    positions: Sequence[Sequence[float]],
    distances_to_goal: Sequence[float],
    stop_called: bool,
    shortest_path_length: float,
    reference_path: Sequence[Sequence[float]],
    success_distance: float,
) -> dict[str, float]:
    """All VLN-CE metrics of one episode.

    ``positions`` are the start followed by the position after every action (STOP included);
    ``distances_to_goal`` the goal distance after every action (one fewer than positions).
    Returns {ne, os, sr, spl, ndtw, steps, path_length}.
    """
    if len(positions) != len(distances_to_goal) + 1:
        raise MemVLNError(
            f"episode_metrics got {len(positions)} positions and {len(distances_to_goal)} distances; "
            "expected the start plus one position per action, and one distance per action"
        )
    if len(distances_to_goal) == 0:
        raise MemVLNError("episode_metrics needs at least one action; got none")
    ne = navigation_error(distances_to_goal)
    sr = success(stop_called, ne, success_distance)
    pl = path_length(positions)
    return {
        "ne": ne,
        "os": oracle_success(distances_to_goal, success_distance),
        "sr": sr,
        "spl": spl(sr, shortest_path_length, pl),
        "ndtw": ndtw(_points(positions)[1:], reference_path, success_distance),
        "steps": float(len(distances_to_goal)),
        "path_length": pl,
    }


def aggregate(results: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Mean of every metric over episodes, plus ``episodes`` (the count)."""
    if not results:
        raise MemVLNError("aggregate needs at least one episode's metrics; got none")
    keys = [k for k in results[0] if all(k in r for r in results)]
    out = {k: float(np.mean([float(r[k]) for r in results])) for k in keys}
    out["episodes"] = float(len(results))
    return out


@dataclass
class EpisodeRun:
    """What ``run_episode`` returns: the metrics, the poses (start first) and the actions taken."""

    metrics: dict[str, float]
    trajectory: list[Pose] = field(default_factory=list)
    actions: list[LowLevel] = field(default_factory=list)


def run_episode(
    env: NavEnv,
    episode: Episode,
    act_fn: Callable[[np.ndarray], Sequence[LowLevel] | LowLevel],
    max_steps: int = VLNCE_MAX_STEPS,
) -> EpisodeRun:
    """Reset ``env`` to ``episode`` and drive it with ``act_fn(frame) -> [LowLevel, ...]``.

    Every call's steps are executed in order (a mid-level action is several low-level steps);
    the episode ends at STOP or after ``max_steps`` low-level steps (STOP counts as one, as in
    VLN-CE). An episode cut off by ``max_steps`` has not called STOP, so its SR is 0.
    """
    if not isinstance(max_steps, int) or max_steps < 1:
        raise MemVLNError(f"max_steps {max_steps!r} is not valid; expected a positive integer")
    frame = env.reset(episode)
    poses = [env.pose]
    distances: list[float] = []
    actions: list[LowLevel] = []
    stop_called = False
    while not stop_called and len(actions) < max_steps:
        chosen = act_fn(frame)
        steps = [chosen] if isinstance(chosen, int) else list(chosen)
        if not steps:
            raise MemVLNError("act_fn returned no actions; expected at least one LowLevel step")
        for a in steps:
            result = env.step(LowLevel(a))
            actions.append(LowLevel(a))
            frame = result.frame
            poses.append(result.pose)
            distances.append(env.distance_to_goal())
            if result.done:
                stop_called = True
                break
            if len(actions) >= max_steps:
                break
    metrics = episode_metrics(
        [p.position for p in poses],
        distances,
        stop_called,
        episode.geodesic_distance,
        episode.reference_path,
        episode.success_distance,
    )
    return EpisodeRun(metrics, poses, actions)

"""VLN-CE metrics on trajectories small enough to compute by hand (the numbers are in comments)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from memvln_edge.actions import LowLevel
from memvln_edge.errors import MemVLNError
from memvln_edge.metrics import (
    aggregate,
    dtw,
    episode_metrics,
    navigation_error,
    ndtw,
    oracle_success,
    path_length,
    run_episode,
    spl,
    success,
)
from memvln_edge.sim.base import Episode, NavEnv, Pose, StepResult


def test_straight_path_to_goal():
    # Goal at (2, 0), success distance 1. Start (0, 0); six FORWARD steps of 0.25 m reach
    # (1.5, 0), then STOP. Distances after each action: 1.75 1.5 1.25 1.0 0.75 0.5 | 0.5.
    positions = [(0.25 * i, 0.0) for i in range(7)] + [(1.5, 0.0)]
    distances = [2.0 - p[0] for p in positions[1:]]
    ref = [(0.25 * i, 0.0) for i in range(9)]  # 0 .. 2 m, 9 points
    m = episode_metrics(positions, distances, True, 2.0, ref, 1.0)
    assert m["ne"] == pytest.approx(0.5)
    assert m["sr"] == 1.0 and m["os"] == 1.0
    assert m["path_length"] == pytest.approx(1.5)
    # SPL = 1 * 2 / max(1.5, 2) = 1: stopping short inside the radius is not penalised.
    assert m["spl"] == pytest.approx(1.0)
    assert m["steps"] == 7.0  # STOP counts as a step, as in VLN-CE
    # Agent points (deduplicated) are 0.25 .. 1.5 (6 points); each aligns with the equal
    # reference point (cost 0) except that ref 0.0 must align with agent 0.25 (0.25) and the
    # reference tail 1.75, 2.0 with agent 1.5 (0.25 + 0.5): DTW = 1.0 over 9 points.
    assert dtw([(0.25 * i, 0.0) for i in range(1, 7)], ref) == pytest.approx(1.0)
    assert m["ndtw"] == pytest.approx(math.exp(-1.0 / 9))


def test_detour_halves_spl():
    # Shortest path 4 m, the agent walked 8 m and stopped at 0.2 m: SPL = 4 / 8.
    positions = [(0, 0), (0, 2), (4, 2), (4, 0), (3.8, 0)]
    assert path_length(positions) == pytest.approx(2 + 4 + 2 + 0.2)
    assert spl(1.0, 4.0, 8.0) == pytest.approx(0.5)
    assert spl(0.0, 4.0, 8.0) == 0.0


def test_success_needs_stop_and_is_strict():
    assert success(True, 0.99, 1.0) == 1.0
    assert success(False, 0.5, 1.0) == 0.0  # never called STOP
    assert success(True, 1.0, 1.0) == 0.0  # VLN-CE uses d < success_distance
    assert oracle_success([3.0, 0.9, 2.0], 1.0) == 1.0  # passed through the radius
    assert oracle_success([3.0, 1.0, 2.0], 1.0) == 0.0
    assert navigation_error([3.0, 0.9, 2.0]) == 2.0  # the last distance, not the best


def test_dtw_tiny():
    # Cost matrix a x b: [[0, 2], [1, 1], [2, 0]]. D = [[0, 2], [1, 1], [3, 1]] -> 1.
    a, b = [(0, 0), (1, 0), (2, 0)], [(0, 0), (2, 0)]
    assert dtw(a, b) == pytest.approx(1.0)
    assert dtw(b, a) == pytest.approx(1.0)
    # One agent point against two reference points: 1 + 2.
    assert dtw([(0, 0)], [(0, 1), (0, 2)]) == pytest.approx(3.0)
    # nDTW = exp(-1 / (2 * 1)).
    assert ndtw(a, b, 1.0) == pytest.approx(math.exp(-0.5))


def test_ndtw_identical_paths_is_one_and_ignores_repeats():
    ref = [(0, 0), (0.25, 0), (0.5, 0), (0.5, 0.25)]
    assert ndtw(ref, ref, 1.0) == 1.0
    # Turning in place repeats a location; VLN-CE records it once.
    repeated = [ref[0], ref[0], ref[1], ref[2], ref[2], ref[2], ref[3]]
    assert ndtw(repeated, ref, 1.0) == 1.0
    # A parallel path 1 m off costs 1 per aligned point: exp(-4 / (4 * 1)).
    shifted = [(x, z + 1.0) for x, z in ref]
    assert ndtw(shifted, ref, 1.0) == pytest.approx(math.exp(-1.0))


def test_episode_metrics_validates_lengths():
    with pytest.raises(MemVLNError, match="positions"):
        episode_metrics([(0, 0)], [1.0], True, 1.0, [(0, 0)], 1.0)


def test_aggregate_means():
    rows = [{"sr": 1.0, "spl": 0.5}, {"sr": 0.0, "spl": 0.0}]
    assert aggregate(rows) == {"sr": 0.5, "spl": 0.25, "episodes": 2.0}
    with pytest.raises(MemVLNError):
        aggregate([])


class LineEnv(NavEnv):
    """A 1D corridor along +x: FORWARD adds 0.25 m, turns change yaw only; goal at x = 2."""

    def __init__(self) -> None:
        self._pose = Pose(0.0, 0.0, 0.0)
        self._ep: Episode | None = None

    def reset(self, episode: Episode) -> np.ndarray:
        self._ep, self._pose = episode, episode.start
        return np.zeros((4, 4, 3), np.uint8)

    def step(self, low_level: LowLevel) -> StepResult:
        p = self._pose
        if low_level is LowLevel.FORWARD:
            self._pose = Pose(p.x + 0.25, p.z, p.yaw_deg)
        elif low_level is not LowLevel.STOP:
            self._pose = Pose(p.x, p.z, p.yaw_deg + (15 if low_level is LowLevel.LEFT else -15))
        return StepResult(np.zeros((4, 4, 3), np.uint8), self._pose, low_level is LowLevel.STOP)

    def distance_to_goal(self) -> float:
        return abs(self._ep.goal[0] - self._pose.x)

    @property
    def pose(self) -> Pose:
        return self._pose

    @property
    def episode(self) -> Episode:
        return self._ep


EPISODE = Episode(
    "line-0",
    "line",
    0,
    "go 2 m",
    Pose(0.0, 0.0, 0.0),
    (2.0, 0.0),
    tuple((0.25 * i, 0.0) for i in range(9)),
    1.0,
    2.0,
)


def test_run_episode_executes_every_step_of_a_decision():
    # Each decision is forward 50 cm then, once at 1.5 m, STOP: 3 decisions x 2 + STOP = 7 steps.
    env = LineEnv()
    run = run_episode(
        env, EPISODE, lambda _f: [LowLevel.STOP] if env.pose.x >= 1.5 else [LowLevel.FORWARD] * 2
    )
    assert run.metrics["steps"] == 7.0
    assert run.metrics["sr"] == 1.0 and run.metrics["ne"] == pytest.approx(0.5)
    assert [p.x for p in run.trajectory] == [0.25 * i for i in range(7)] + [1.5]
    assert run.actions[-1] is LowLevel.STOP


def test_run_episode_max_steps_is_not_success():
    # Never stops: cut off after 10 low-level steps at x = 2.5 (0.5 m past the goal): OS but no SR.
    run = run_episode(LineEnv(), EPISODE, lambda _f: [LowLevel.FORWARD] * 3, max_steps=10)
    assert run.metrics["steps"] == 10.0
    assert run.metrics["os"] == 1.0 and run.metrics["sr"] == 0.0 and run.metrics["spl"] == 0.0
    assert run.trajectory[-1].x == pytest.approx(2.5)
    with pytest.raises(MemVLNError, match="max_steps"):
        run_episode(LineEnv(), EPISODE, lambda _f: [LowLevel.STOP], max_steps=0)
    with pytest.raises(MemVLNError, match="no actions"):
        run_episode(LineEnv(), EPISODE, lambda _f: [])

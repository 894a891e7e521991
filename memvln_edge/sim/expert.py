"""Oracle expert: the low-level action that follows the shortest path, and mid-level labels.

Rule (one decision per low-level step):

1. STOP when the geodesic distance to the goal is below ``STOP_FRACTION * success_distance``
   (0.5 m in MiniWorld): half the success radius, so a policy that imitates it succeeds with a
   margin rather than on the boundary.
2. Otherwise aim at the next waypoint of the shortest path from the current pose (skipping a
   a corner already within ``WAYPOINT_REACHED_M`` or just passed); turn LEFT/RIGHT when the
   heading error exceeds ``HEADING_TOLERANCE_DEG`` (10 deg: half a turn step plus hysteresis,
   see below), else go FORWARD.

From the start pose the shortest path *is* the episode's reference path. The expert re-plans from
wherever the agent is, so it also labels states off the reference path (DAgger-style training).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from memvln_edge.actions import FORWARD_STEP_M, TURN_STEP_DEG, LowLevel
from memvln_edge.sim.base import Episode, NavEnv, Pose
from memvln_edge.sim.planner import planner_for

STOP_FRACTION = 0.5
# Half a turn step (7.5 deg) plus 2.5 deg of hysteresis: at exactly 7.5, a target bearing halfway
# between two reachable headings gives a stable LEFT, FORWARD, RIGHT, FORWARD cycle (each forward
# step pushes the error back past 7.5 deg on the other side). With 10, a turn always improves the
# heading error by at least 5 deg.
HEADING_TOLERANCE_DEG = TURN_STEP_DEG / 2 + 2.5
WAYPOINT_REACHED_M = 0.3
CORNER_PASSED_M = 1.0
MAX_REPEAT = 3  # the longest mid-level action is three low-level steps (75 cm, 45 deg)

# First mid-level id of each repeated low-level action; k repeats give base + k - 1.
_MID_LEVEL_BASE = {LowLevel.FORWARD: 1, LowLevel.LEFT: 4, LowLevel.RIGHT: 7}


def wrap_deg(angle: float) -> float:
    """Angle wrapped to [-180, 180)."""
    return (angle + 180.0) % 360.0 - 180.0


def _passed(
    p: tuple[float, float], corner: tuple[float, float], after: tuple[float, float]
) -> bool:
    """Whether a path corner counts as reached: close to it, or just beyond it.

    "Beyond" (near the corner and on the outgoing side) matters because the straight line to the
    next waypoint clips the planner's safety margin right after a corner; without it the path
    would keep sending the agent back to the corner.
    """
    d = math.dist(p, corner)
    if d < WAYPOINT_REACHED_M:
        return True
    out = (after[0] - corner[0], after[1] - corner[1])
    return d < CORNER_PASSED_M and (p[0] - corner[0]) * out[0] + (p[1] - corner[1]) * out[1] > 0


def expert_action(pose: Pose, episode: Episode) -> LowLevel:
    """The expert's next low-level action at ``pose`` (see the module docstring for the rule)."""
    path, distance = planner_for(episode).path(pose.x, pose.z)
    if distance < STOP_FRACTION * episode.success_distance:
        return LowLevel.STOP
    target = path[1] if len(path) > 1 else path[0]
    if len(path) > 2 and _passed(pose.position, target, path[2]):
        target = path[2]
    dx, dz = target[0] - pose.x, target[1] - pose.z
    desired = math.degrees(math.atan2(-dz, dx))  # inverse of Pose.heading = (cos, -sin)
    error = wrap_deg(desired - pose.yaw_deg)
    if error > HEADING_TOLERANCE_DEG:
        return LowLevel.LEFT
    if error < -HEADING_TOLERANCE_DEG:
        return LowLevel.RIGHT
    return LowLevel.FORWARD


def apply_low_level(pose: Pose, action: LowLevel) -> Pose:
    """Kinematic effect of one action, ignoring collisions (used to look ahead)."""
    if action is LowLevel.FORWARD:
        hx, hz = pose.heading
        return Pose(pose.x + FORWARD_STEP_M * hx, pose.z + FORWARD_STEP_M * hz, pose.yaw_deg)
    if action is LowLevel.LEFT:
        return Pose(pose.x, pose.z, pose.yaw_deg + TURN_STEP_DEG)
    if action is LowLevel.RIGHT:
        return Pose(pose.x, pose.z, pose.yaw_deg - TURN_STEP_DEG)
    return pose


def mid_level_from_pose(pose: Pose, episode: Episode) -> int:
    """The mid-level action id (0..9) covering the expert's next 1-3 identical low-level steps.

    Looks ahead kinematically: repeats the first action while the expert would choose it again
    from the predicted pose, at most three times (forward 75 cm, turn 45 deg).
    """
    first = expert_action(pose, episode)
    if first is LowLevel.STOP:
        return 0
    count, p = 1, apply_low_level(pose, first)
    while count < MAX_REPEAT and expert_action(p, episode) is first:
        count, p = count + 1, apply_low_level(p, first)
    return _MID_LEVEL_BASE[first] + count - 1


def expert_mid_level_action(env: NavEnv, episode: Episode | None = None) -> int:
    """Mid-level label (0..9) for the env's current state; ``episode`` defaults to env.episode."""
    return mid_level_from_pose(env.pose, episode or env.episode)


def compress_low_level(steps: Sequence[LowLevel]) -> list[int]:
    """Greedily merge runs of up to three identical low-level steps into mid-level ids.

    ``[F, F, F, F, L, STOP]`` -> ``[3, 1, 4, 0]``; everything after STOP is dropped.
    """
    out: list[int] = []
    i = 0
    while i < len(steps):
        a = LowLevel(steps[i])
        if a is LowLevel.STOP:
            out.append(0)
            break
        run = 1
        while run < MAX_REPEAT and i + run < len(steps) and LowLevel(steps[i + run]) is a:
            run += 1
        out.append(_MID_LEVEL_BASE[a] + run - 1)
        i += run
    return out


def expert_act_fn(env: NavEnv) -> Callable[[np.ndarray], list[LowLevel]]:
    """An ``act_fn`` for ``metrics.run_episode`` that plays the expert (ignores the frame)."""

    def act(_frame: np.ndarray) -> list[LowLevel]:
        return [expert_action(env.pose, env.episode)]

    return act

"""Executing a mid-level action: the part of a step record that tells the robot what to do.

Two modes, chosen per device profile: ``low_level`` (VLN-CE's STOP/FORWARD/LEFT/RIGHT steps, for
simulators and discrete bases) and ``velocity`` (one velocity command held for a duration, for a
robot base driven by cmd_vel). The mapping itself lives in ``memvln_edge.actions``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from memvln_edge.actions import to_low_level, to_velocity
from memvln_edge.errors import MemVLNError

ExecutorMode = Literal["low_level", "velocity"]
# Physical bounds on the top speeds (docs/profiles.md): 10 m/s is beyond any indoor robot base
# and 10 rad/s beyond any turning one; below 0.01 a 0.25 m step or a 15 degree turn would take
# minutes. Outside them a limit is a typo (1e300, 5e-324), and duration_s would be 0 or inf.
LINEAR_RANGE = (0.01, 10.0)  # m/s
ANGULAR_RANGE = (0.01, 10.0)  # rad/s


@dataclass(frozen=True)
class ExecutorConfig:
    """How actions are executed: mode, and the top speeds a velocity command may use.

    max_linear is in m/s, max_angular in rad/s (both used only in ``velocity`` mode), each
    within LINEAR_RANGE / ANGULAR_RANGE. Raises MemVLNError naming the field for a bad mode or a
    limit that is not a finite number within its range.
    """

    mode: ExecutorMode = "low_level"
    max_linear: float = 0.5
    max_angular: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise MemVLNError(
                f"mode {self.mode!r} is not valid; expected one of {', '.join(_MODES)}"
            )
        for key, unit, (low, high) in (
            ("max_linear", "m/s", LINEAR_RANGE),
            ("max_angular", "rad/s", ANGULAR_RANGE),
        ):
            value = getattr(self, key)
            if isinstance(value, bool) or not (
                isinstance(value, int | float) and math.isfinite(value) and low <= value <= high
            ):
                raise MemVLNError(
                    f"{key} {value!r} is not valid; expected a positive finite number from {low:g} to "
                    f"{high:g} ({unit})"
                )


def _low_level(action_id: int, config: ExecutorConfig) -> dict[str, Any]:
    return {"low_level": [step.name for step in to_low_level(action_id)]}


def _velocity(action_id: int, config: ExecutorConfig) -> dict[str, Any]:
    command = to_velocity(action_id, config.max_linear, config.max_angular)
    return {"velocity": command.as_dict()}


_MODES: dict[str, Callable[[int, ExecutorConfig], dict[str, Any]]] = {
    "low_level": _low_level,
    "velocity": _velocity,
}
EXECUTOR_MODES: tuple[str, ...] = tuple(_MODES)


class Executor:
    """Turns action ids into step-record fragments under one ExecutorConfig.

    ``Executor(config)(4)`` -> ``{"low_level": ["LEFT"]}``; raises MemVLNError for an id
    outside 0..9.
    """

    def __init__(self, config: ExecutorConfig | None = None) -> None:
        self.config = config or ExecutorConfig()
        self._run = _MODES[self.config.mode]

    def __call__(self, action_id: int) -> dict[str, Any]:
        return self._run(action_id, self.config)


def execute(action_id: int, config: ExecutorConfig | None = None) -> dict[str, Any]:
    """One action as ``{"low_level": [...]}`` or ``{"velocity": {linear, angular, duration_s}}``."""
    return Executor(config)(action_id)

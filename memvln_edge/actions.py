"""The ten fast-action tokens of MemVLN (paper, appendix table A_aug) and how each one is executed.

An action is one token of the LLM vocabulary; the policy picks the argmax of these ten logits after
one forward pass. Execution maps it either to VLN-CE's four low-level actions (STOP, FORWARD 0.25 m,
LEFT 15 deg, RIGHT 15 deg) or to a velocity command for a robot base.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

from memvln_edge.errors import MemVLNError

FORWARD_STEP_M = 0.25
TURN_STEP_DEG = 15.0


class LowLevel(IntEnum):
    """VLN-CE's discrete action space (habitat's ordering)."""

    STOP = 0
    FORWARD = 1
    LEFT = 2
    RIGHT = 3


@dataclass(frozen=True)
class Action:
    """One mid-level action: a signed forward distance or a signed turn (left positive)."""

    id: int
    name: str
    description: str
    forward_m: float = 0.0
    turn_deg: float = 0.0

    @property
    def is_stop(self) -> bool:
        return self.id == 0


@dataclass(frozen=True)
class Velocity:
    """A velocity command: hold (linear m/s, angular rad/s, left positive) for duration_s."""

    linear: float
    angular: float
    duration_s: float

    def as_dict(self) -> dict[str, float]:
        return {"linear": self.linear, "angular": self.angular, "duration_s": self.duration_s}


ACTIONS: tuple[Action, ...] = (
    Action(0, "stop", "Stop / End navigation"),
    Action(1, "forward_25cm", "Move forward short distance (25cm)", forward_m=0.25),
    Action(2, "forward_50cm", "Move forward medium distance (50cm)", forward_m=0.50),
    Action(3, "forward_75cm", "Move forward long distance (75cm)", forward_m=0.75),
    Action(4, "left_15deg", "Turn left 15 degrees", turn_deg=15.0),
    Action(5, "left_30deg", "Turn left 30 degrees", turn_deg=30.0),
    Action(6, "left_45deg", "Turn left 45 degrees", turn_deg=45.0),
    Action(7, "right_15deg", "Turn right 15 degrees", turn_deg=-15.0),
    Action(8, "right_30deg", "Turn right 30 degrees", turn_deg=-30.0),
    Action(9, "right_45deg", "Turn right 45 degrees", turn_deg=-45.0),
)
NUM_ACTIONS = len(ACTIONS)
STOP_ID = 0


def action(action_id: int) -> Action:
    """The action with this id; raises MemVLNError outside 0..9."""
    if not isinstance(action_id, int) or not 0 <= action_id < NUM_ACTIONS:
        raise MemVLNError(f"action id {action_id!r} is not valid; expected an integer 0..9")
    return ACTIONS[action_id]


def to_low_level(action_id: int) -> list[LowLevel]:
    """VLN-CE low-level steps for one mid-level action, e.g. forward_50cm -> [FORWARD, FORWARD]."""
    a = action(action_id)
    if a.is_stop:
        return [LowLevel.STOP]
    if a.forward_m:
        return [LowLevel.FORWARD] * round(a.forward_m / FORWARD_STEP_M)
    turn = LowLevel.LEFT if a.turn_deg > 0 else LowLevel.RIGHT
    return [turn] * round(abs(a.turn_deg) / TURN_STEP_DEG)


def to_velocity(action_id: int, max_linear: float = 0.5, max_angular: float = 1.0) -> Velocity:
    """A velocity command that covers the action's distance or angle at the given top speeds.

    max_linear is in m/s, max_angular in rad/s; both must be positive. STOP is zero velocity
    held for zero seconds.
    """
    if not (max_linear > 0 and max_angular > 0):
        raise MemVLNError(
            f"velocity limits max_linear={max_linear!r}, max_angular={max_angular!r} are not "
            "valid; expected positive numbers (m/s, rad/s)"
        )
    a = action(action_id)
    if a.forward_m:
        return Velocity(max_linear, 0.0, a.forward_m / max_linear)
    if a.turn_deg:
        radians = math.radians(a.turn_deg)
        return Velocity(0.0, math.copysign(max_angular, radians), abs(radians) / max_angular)
    return Velocity(0.0, 0.0, 0.0)

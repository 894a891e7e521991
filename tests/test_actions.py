import math

import pytest

from memvln_edge.actions import ACTIONS, NUM_ACTIONS, LowLevel, to_low_level, to_velocity
from memvln_edge.errors import MemVLNError


def test_table_matches_paper_appendix():
    assert NUM_ACTIONS == 10
    assert [a.forward_m for a in ACTIONS[1:4]] == [0.25, 0.5, 0.75]
    assert [a.turn_deg for a in ACTIONS[4:7]] == [15, 30, 45]
    assert [a.turn_deg for a in ACTIONS[7:10]] == [-15, -30, -45]
    assert ACTIONS[0].is_stop and not any(a.is_stop for a in ACTIONS[1:])


@pytest.mark.parametrize(
    "action_id, expected",
    [
        (0, [LowLevel.STOP]),
        (1, [LowLevel.FORWARD]),
        (2, [LowLevel.FORWARD] * 2),
        (3, [LowLevel.FORWARD] * 3),
        (4, [LowLevel.LEFT]),
        (6, [LowLevel.LEFT] * 3),
        (8, [LowLevel.RIGHT] * 2),
        (9, [LowLevel.RIGHT] * 3),
    ],
)
def test_low_level(action_id, expected):
    assert to_low_level(action_id) == expected


def test_velocity_covers_distance_and_angle():
    v = to_velocity(3, max_linear=0.5, max_angular=1.0)
    assert v.linear == 0.5 and v.angular == 0 and v.duration_s == pytest.approx(1.5)
    v = to_velocity(5, max_linear=0.5, max_angular=0.5)
    assert v.angular == 0.5 and v.angular * v.duration_s == pytest.approx(math.radians(30))
    v = to_velocity(9, max_linear=0.5, max_angular=1.0)
    assert v.angular == -1.0 and v.duration_s == pytest.approx(math.radians(45))
    assert to_velocity(0).as_dict() == {"linear": 0.0, "angular": 0.0, "duration_s": 0.0}


@pytest.mark.parametrize("bad", [-1, 10, 2.0, "3"])
def test_bad_action_id(bad):
    with pytest.raises(MemVLNError, match="expected an integer 0..9"):
        to_low_level(bad)


def test_bad_velocity_limits():
    with pytest.raises(MemVLNError, match="positive"):
        to_velocity(1, max_linear=0)

"""NaVILA-style text actions: the autoregressive baseline that fast action replaces.

The model generates e.g. "The next action is turn left 30 degrees." greedily, token by token;
`parse_text_action` maps the text to one of the ten actions. Distances and angles snap to the
nearest value in the table (25/50/75 cm, 15/30/45 deg); text that names no action parses to STOP,
the safe choice for a robot.
"""

from __future__ import annotations

import re

from memvln_edge.actions import ACTIONS

_NUMBER = r"(\d+(?:\.\d+)?)"
_FORWARD = re.compile(
    rf"\b(?:move|go|walk|step)\s+forward\s+{_NUMBER}\s*(cm|centimet(?:er|re)s?|m|met(?:er|re)s?)\b",
    re.I,
)
_TURN = re.compile(rf"\bturn\s+(left|right)\s+{_NUMBER}\s*(?:deg(?:ree)?s?|°)", re.I)
_STOP = re.compile(r"\bstop\b", re.I)
_FORWARD_IDS = {25: 1, 50: 2, 75: 3}
_TURN_IDS = {"left": {15: 4, 30: 5, 45: 6}, "right": {15: 7, 30: 8, 45: 9}}


def _nearest(value: float, table: dict[int, int]) -> int:
    return table[min(table, key=lambda k: (abs(k - value), k))]


def parse_text_action(text: str) -> tuple[int, bool]:
    """(action_id, parsed). The first action named in the text wins; none named -> (0, False)."""
    candidates = []
    if m := _FORWARD.search(text):
        value = float(m.group(1)) * (1.0 if m.group(2).lower().startswith("c") else 100.0)
        if value > 0:
            candidates.append((m.start(), _nearest(value, _FORWARD_IDS)))
    if m := _TURN.search(text):
        value = float(m.group(2))
        if value > 0:
            candidates.append((m.start(), _nearest(value, _TURN_IDS[m.group(1).lower()])))
    if m := _STOP.search(text):
        candidates.append((m.start(), 0))
    if not candidates:
        return 0, False
    return min(candidates)[1], True


def action_text(action_id: int) -> str:
    """The target text of an action in the text-action mode (for training and tests)."""
    a = ACTIONS[action_id]
    if a.is_stop:
        return "The next action is stop."
    if a.forward_m:
        return f"The next action is move forward {round(a.forward_m * 100)} cm."
    side = "left" if a.turn_deg > 0 else "right"
    return f"The next action is turn {side} {round(abs(a.turn_deg))} degrees."

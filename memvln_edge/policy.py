"""The policy interface that the torch reference and the ONNX runtime both implement.

    policy.reset(instruction)        # once per episode: tokenise and embed the prompt
    out = policy.step(frame)         # one decision: HxWx3 uint8 RGB -> StepOutput

`step` blocks for one forward pass (plus vision encoding of what changed). It raises MemVLNError
only for bad input (a malformed frame); anything else is a fault the control loop turns into STOP.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from memvln_edge.actions import ACTIONS


class PolicyFault(RuntimeError):
    """A fault inside a step (NaN logits, a provider error): the control loop emits STOP, the
    profiler counts the step as STOP. Part of the policy contract, so catching it imports no
    runtime."""


@dataclass
class StepOutput:
    action_id: int
    logits: np.ndarray  # float32 [10], the action-token logits of the last position
    latency_ms: dict[str, float] = field(default_factory=dict)  # per stage, plus "total"
    tokens_recomputed: int = 0  # decoder tokens run this step
    tokens_reused: int = 0  # decoder tokens taken from the previous step's KV
    tokens_rerotated: int = 0  # of those, moved to new positions (approximate reuse)
    text: str | None = None  # autoregressive text-action mode: the generated text
    parsed: bool = True  # text-action mode: False when the text did not parse (-> stop)

    @property
    def action(self) -> str:
        return ACTIONS[self.action_id].name


class Policy(Protocol):
    """What the control loop and the profiler drive."""

    name: str

    def reset(self, instruction: str) -> None: ...

    def step(self, frame: np.ndarray) -> StepOutput: ...


def argmax_action(logits: np.ndarray) -> int:
    """The fast action: argmax over the ten action logits (ties -> lowest id)."""
    return int(np.argmax(logits))

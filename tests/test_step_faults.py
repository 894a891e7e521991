"""A step's failures as one line and as a fault, never a crash: the errors helper, the vision
graph's output length checked at each call (STOP first in the loop), and an evaluation step that
raises anything."""

from __future__ import annotations

import numpy as np
import pytest

from memvln_edge.errors import MemVLNError, one_line
from memvln_edge.policy import PolicyFault


class Broken(Exception):
    def __str__(self):
        raise RuntimeError("no message")


@pytest.mark.parametrize(
    ("exc", "text"),
    [
        (RuntimeError(""), "RuntimeError"),  # str(exc).splitlines()[0] raised IndexError here
        (ValueError("\n\n  second line\nthird"), "ValueError: second line"),
        (MemVLNError("a   b\nc"), "a b c"),
        (Broken(), "Broken"),
        (OSError("x" * 500), "OSError: " + "x" * 288 + "..."),
    ],
)
def test_an_exception_is_one_line_whatever_its_message(exc, text):
    assert one_line(exc) == text and "\n" not in one_line(exc) and len(one_line(exc)) <= 300


@pytest.fixture(scope="module")
def base_policy(fp32_bundle):
    from memvln_edge.profiles import load_profile
    from memvln_edge.serve.cli import load_base_policy

    return load_base_policy(fp32_bundle, load_profile("cpu"))


class Vision:
    """Stands in for the vision session: the real outputs with ``extra`` tokens, or raises."""

    def __init__(self, real, extra=0, error=None):
        self.real, self.extra, self.error = real, extra, error

    def run(self, names, feeds):
        if self.error is not None:
            raise self.error
        embeds, deepstack = self.real.run(names, feeds)
        if self.extra:
            embeds = np.concatenate([embeds, embeds[:, : self.extra]], axis=1)
            deepstack = np.concatenate([deepstack, deepstack[:, :, : self.extra]], axis=2)
        return embeds, deepstack


def test_a_vision_graph_with_another_output_length_is_a_fault_stop_first(base_policy, frames):
    from memvln_edge.runtime.loop import ControlLoop, LoopConfig
    from memvln_edge.sources import ScriptedSource

    good = base_policy.fork()
    good.reset("go")
    good.step(frames[0])  # the real graph passes the check
    for vision, text in (
        (Vision(base_policy.vision, extra=1), "expected ["),
        (Vision(base_policy.vision, error=RuntimeError("")), "failed: RuntimeError"),
    ):
        policy = base_policy.fork()
        policy.vision = vision
        policy.reset("go")
        with pytest.raises(PolicyFault, match=r"vision graph for \d+px") as err:
            policy.step(frames[0])
        assert text in str(err.value)

    class Sink:
        records: list = []

        def write(self, record):
            self.records.append(record)

        def close(self):
            pass

    policy = base_policy.fork()
    policy.vision = Vision(base_policy.vision, extra=4)
    with ScriptedSource([frames[0], frames[1]]) as source:
        summary = ControlLoop(policy, source, Sink(), LoopConfig(instruction="go")).run()
    first = Sink.records[0]
    assert first["action_id"] == 0 and "returned image_embeds" in first["reason"]
    assert summary.exit_code == 1

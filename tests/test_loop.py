"""The control loop: records, STOP semantics, and STOP-first on every fault path."""

import io
import json

import numpy as np
import pytest

from memvln_edge.policy import StepOutput
from memvln_edge.runtime.loop import EXIT_FAULT, EXIT_INTERRUPTED, ControlLoop, LoopConfig
from memvln_edge.sinks import JsonlSink
from memvln_edge.sources import ScriptedSource, SourceDisconnected, SourceTimeout

REQUIRED = {
    "step",
    "time",
    "action_id",
    "action",
    "latency_ms",
    "tokens_recomputed",
    "tokens_reused",
}


def frame(v=0):
    img = np.zeros((24, 32, 3), np.uint8)
    img[0, 0, 0] = v  # distinct frames, so the frozen detector stays quiet
    return img


class FakePolicy:
    """Scripted actions; an item may be an exception to raise or 'nan' for NaN logits."""

    name = "fake"

    def __init__(self, actions, clock=None, slow_ms=None):
        self.actions = list(actions)
        self.clock = clock
        self.slow_ms = slow_ms or {}
        self.steps = 0
        self.instruction = None

    def reset(self, instruction):
        self.instruction = instruction

    def step(self, image):
        item = self.actions[self.steps % len(self.actions)]
        if self.clock is not None:
            self.clock.t += self.slow_ms.get(self.steps, 1.0) / 1000.0
        self.steps += 1
        if isinstance(item, BaseException):
            raise item
        logits = np.zeros(10, np.float32)
        if item == "nan":
            logits[:] = np.nan
            item = 1
        logits[item] = 1.0
        return StepOutput(
            item, logits, {"decoder": 1.0, "total": 1.0}, tokens_recomputed=5, tokens_reused=7
        )


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class Events:
    """One ordered log of what went to the sink and to stderr."""

    def __init__(self):
        self.items = []

    def sink(self):
        events = self

        class Sink:
            def write(self, record):
                events.items.append(("record", record))

            def close(self):
                pass

        return Sink()

    def log(self):
        events = self

        class Log(io.StringIO):
            def write(self, text):
                if text.strip():
                    events.items.append(("log", text.strip()))
                return len(text)

        return Log()


def run(policy, items, events=None, **cfg):
    events = events or Events()
    source = ScriptedSource(items)
    config = LoopConfig(instruction="go to the red box", **cfg)
    clock = getattr(policy, "clock", None)
    loop = ControlLoop(
        policy, source, events.sink(), config, log=events.log(), timer=clock or Clock()
    )
    with source:
        summary = loop.run()
    return summary, events


def records(events):
    return [x for kind, x in events.items if kind == "record"]


def test_records_have_the_contract_keys_and_stop_ends_the_run():
    summary, ev = run(FakePolicy([1, 4, 0, 2]), [frame(i) for i in range(10)])
    recs = records(ev)
    assert [r["action_id"] for r in recs] == [1, 4, 0]
    assert all(set(r) >= REQUIRED for r in recs)
    assert recs[0]["low_level"] == ["FORWARD"] and recs[1]["action"] == "left_15deg"
    assert summary.ended == "stop" and summary.exit_code == 0 and summary.steps == 3
    assert recs[0]["tokens_reused"] == 7 and "reason" not in recs[0]


def test_ignore_stop_runs_to_max_steps_and_source_end():
    summary, ev = run(FakePolicy([0]), [frame(i) for i in range(10)], ignore_stop=True, max_steps=4)
    assert [r["action_id"] for r in records(ev)] == [0, 0, 0, 0] and summary.ended == "max_steps"
    summary, ev = run(FakePolicy([0]), [frame(i) for i in range(3)], ignore_stop=True)
    assert summary.steps == 3 and summary.ended == "source_ended"


def assert_stop_first(ev, reason_word):
    kinds = [k for k, _ in ev.items]
    first_stop = next(i for i, (k, x) in enumerate(ev.items) if k == "record" and "reason" in x)
    first_log = next(i for i, (k, x) in enumerate(ev.items) if k == "log" and "fault" in x)
    assert first_stop < first_log, kinds
    rec = ev.items[first_stop][1]
    assert rec["action_id"] == 0 and rec["action"] == "stop" and rec["low_level"] == ["STOP"]
    assert reason_word in rec["reason"]
    assert reason_word in ev.items[first_log][1]


@pytest.mark.parametrize(
    "items, policy_actions, reason",
    [
        ([frame(1), SourceTimeout("camera: no frame in 2.0 s")], [1], "source_timeout"),
        ([frame(1), SourceDisconnected("camera unplugged")], [1], "source_disconnected"),
        ([frame(1), np.zeros((4, 4), np.uint8)], [1], "malformed_frame"),
        ([frame(1), np.full((4, 4, 3), np.nan, np.float32)], [1], "malformed_frame"),
        ([frame(1), frame(2)], [1, "nan"], "non_finite_logits"),
        ([frame(1), frame(2)], [1, RuntimeError("CUDA error: out of memory")], "policy_error"),
    ],
)
def test_every_fault_emits_stop_first(items, policy_actions, reason):
    summary, ev = run(FakePolicy(policy_actions), items)
    assert_stop_first(ev, reason)
    assert summary.ended == "fault" and summary.exit_code == EXIT_FAULT
    assert records(ev)[0]["action_id"] == 1  # the good step before the fault went through


def test_slow_step_over_deadline_is_a_fault():
    clock = Clock()
    policy = FakePolicy([1], clock=clock, slow_ms={0: 500.0, 2: 250.0})
    summary, ev = run(policy, [frame(i) for i in range(5)], deadline_ms=100.0)
    # step 0 is the warm-up (exempt); step 1 is fast; step 2 takes 250 ms > 100 ms
    assert [r["action_id"] for r in records(ev)] == [1, 1, 0]
    assert_stop_first(ev, "deadline")


def test_frozen_live_source_is_a_fault():
    same = frame(3)
    source = ScriptedSource([same] * 10, live=True)
    ev = Events()
    loop = ControlLoop(
        FakePolicy([1]),
        source,
        ev.sink(),
        LoopConfig("go", frozen_limit=3),
        log=ev.log(),
        timer=Clock(),
    )
    with source:
        summary = loop.run()
    assert_stop_first(ev, "frozen_frame")
    assert summary.ended == "fault"


def test_retry_continues_after_faults():
    items = [frame(1), SourceTimeout("late"), frame(2), frame(3)]
    summary, ev = run(FakePolicy([1]), items, on_fault="retry")
    assert [r["action_id"] for r in records(ev)] == [1, 0, 1, 1]
    assert summary.faults == 1 and summary.ended == "source_ended"


def test_retry_reconnects_a_live_source():
    source = ScriptedSource([frame(1), SourceDisconnected("gone"), frame(2)], live=True)
    ev = Events()
    loop = ControlLoop(
        FakePolicy([1]),
        source,
        ev.sink(),
        LoopConfig("go", on_fault="retry", max_steps=3),
        log=ev.log(),
        timer=Clock(),
    )
    with source:
        loop.run()
    assert source.opened == 2
    assert any("reconnected" in x for k, x in ev.items if k == "log")


def test_ctrl_c_emits_stop_and_ends_cleanly():
    summary, ev = run(FakePolicy([1, KeyboardInterrupt()]), [frame(i) for i in range(5)])
    assert_stop_first(ev, "interrupted")
    assert summary.ended == "interrupted" and summary.exit_code == EXIT_INTERRUPTED


def test_summary_numbers():
    summary, _ = run(FakePolicy([1], clock=Clock()), [frame(i) for i in range(4)], ignore_stop=True)
    d = summary.as_dict()
    assert d["steps"] == 4 and d["latency_ms"]["p50"] == pytest.approx(1.0)
    assert d["fps"] == pytest.approx(1000.0)


def test_jsonl_sink_output_is_one_object_per_line():
    buf = io.StringIO()
    source = ScriptedSource([frame(i) for i in range(3)])
    loop = ControlLoop(
        FakePolicy([2]),
        source,
        JsonlSink(buf),
        LoopConfig("go", ignore_stop=True),
        log=io.StringIO(),
        timer=Clock(),
    )
    with source:
        loop.run()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 3 and all(set(json.loads(x)) >= REQUIRED for x in lines)
    assert json.loads(lines[0])["low_level"] == ["FORWARD", "FORWARD"]


def test_bad_loop_config():
    from memvln_edge.errors import MemVLNError

    with pytest.raises(MemVLNError, match="on-fault"):
        LoopConfig("go", on_fault="panic")
    with pytest.raises(MemVLNError, match="max-steps"):
        LoopConfig("go", max_steps=0)

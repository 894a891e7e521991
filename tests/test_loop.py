"""The control loop: records, STOP semantics, and STOP-first on every fault path."""

import io
import json
import os

import numpy as np
import pytest

from memvln_edge.policy import StepOutput
from memvln_edge.runtime.loop import (
    EXIT_FAULT,
    EXIT_INTERRUPTED,
    ControlLoop,
    LoopConfig,
    describe,
)
from memvln_edge.sinks import JsonlSink, MultiSink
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

    with pytest.raises(MemVLNError, match="^on_fault "):
        LoopConfig("go", on_fault="panic")
    with pytest.raises(MemVLNError, match="^max_steps "):
        LoopConfig("go", max_steps=0)


# --- the safety invariant under injection -----------------------------------------------------


class Boom(Exception):
    """An exception type no stage knows about."""


ERRORS = [
    Boom("custom"),
    ValueError("bad value"),
    ZeroDivisionError("division by zero"),
    KeyError("missing"),
    MemoryError(),
    OSError(5, "Input/output error"),
    RuntimeError("line one\nline two"),  # a multi-line message still reports one line
]


def raise_at(k, error, then=None):
    """A callable that raises ``error`` on its k-th call and otherwise returns ``then(i)``."""
    calls = {"n": 0}

    def call(*args):
        i = calls["n"]
        calls["n"] += 1
        if i == k:
            raise error
        return then(i, *args) if then else None

    return call


class ListSink:
    def __init__(self, name, fail_at=None, error=None):
        self.name, self.records = name, []
        self.fail = raise_at(fail_at, error) if fail_at is not None else None

    def write(self, record):
        if self.fail is not None:
            self.fail()
        self.records.append(record)

    def close(self):
        pass


def fault_lines(ev):
    return [x for k, x in ev.items if k == "log" and x.startswith("memvln-edge: fault")]


def assert_stopped_at(ev, summary, k, kind):
    """Step k faulted: its STOP is the last record, then exactly one one-line report."""
    recs = records(ev)
    assert [r["step"] for r in recs] == list(range(k + 1)), recs
    assert all(r["action_id"] != 0 for r in recs[:-1])
    last = recs[-1]
    assert last["action_id"] == 0 and last["action"] == "stop" and kind in last["reason"]
    lines = fault_lines(ev)
    assert len(lines) == 1 and "\n" not in lines[0] and kind in lines[0]
    assert ev.items.index(("log", lines[0])) > ev.items.index(("record", last))
    assert summary.ended == "fault" and summary.exit_code == EXIT_FAULT


@pytest.mark.parametrize("error", ERRORS, ids=lambda e: type(e).__name__)
@pytest.mark.parametrize("k", [0, 2])
def test_any_exception_from_the_source_stops_first(error, k):
    items = [frame(i) for i in range(5)]
    items[k] = raise_at(0, error)  # a callable item: the source's read raises it
    summary, ev = run(FakePolicy([1]), items)
    assert_stopped_at(ev, summary, k, "source_error")


@pytest.mark.parametrize("error", ERRORS, ids=lambda e: type(e).__name__)
def test_any_exception_from_the_policy_stops_first(error):
    summary, ev = run(FakePolicy([1, 4, error]), [frame(i) for i in range(5)])
    assert_stopped_at(ev, summary, 2, "policy_error")
    assert type(error).__name__ in fault_lines(ev)[0]


@pytest.mark.parametrize("error", ERRORS[:3], ids=lambda e: type(e).__name__)
def test_any_exception_from_the_executor_stops_first(error):
    ev = Events()
    source = ScriptedSource([frame(i) for i in range(5)])
    loop = ControlLoop(FakePolicy([1]), source, ev.sink(), LoopConfig("go"), log=ev.log())
    real = loop.execute
    loop.execute = raise_at(2, error, then=lambda i, action_id: real(action_id))
    with source:
        summary = loop.run()
    assert_stopped_at(ev, summary, 2, "executor_error")


def test_an_action_id_outside_the_ten_is_an_executor_fault():
    class OutOfRange(FakePolicy):
        def step(self, image):
            out = super().step(image)
            return StepOutput(10, out.logits, out.latency_ms) if self.steps == 2 else out

    summary, ev = run(OutOfRange([1]), [frame(i) for i in range(5)])
    assert_stopped_at(ev, summary, 1, "executor_error")
    assert "action id 10" in fault_lines(ev)[0]


@pytest.mark.parametrize("error", ERRORS[:3], ids=lambda e: type(e).__name__)
def test_any_exception_from_the_actuator_stops_first_and_ends_even_with_retry(error):
    ev = Events()
    source = ScriptedSource([frame(i) for i in range(5)])
    applied = []
    actuator = raise_at(2, error, then=lambda i, record: applied.append(record["action_id"]))
    loop = ControlLoop(
        FakePolicy([1]),
        source,
        ev.sink(),
        LoopConfig("go", on_fault="retry"),
        log=ev.log(),
        actuator=actuator,
        timer=Clock(),
    )
    with source:
        summary = loop.run()
    # The sink took step 2's motion before the actuator failed on it; STOP follows at once,
    # and the actuator, which may still take it, is offered the STOP too.
    assert [r["action_id"] for r in records(ev)] == [1, 1, 1, 0]
    assert applied == [1, 1, 0]
    assert "actuator_error: actuator of scripted" in records(ev)[-1]["reason"]
    assert type(error).__name__ in fault_lines(ev)[0]
    assert summary.ended == "fault" and len(fault_lines(ev)) == 1


@pytest.mark.parametrize("error", ERRORS[:4], ids=lambda e: type(e).__name__)
def test_a_sink_that_raises_is_offered_the_stop_and_the_others_get_it(error):
    bad, good = ListSink("bad", fail_at=2, error=error), ListSink("good")
    ev = Events()
    source = ScriptedSource([frame(i) for i in range(5)])
    loop = ControlLoop(
        FakePolicy([1]),
        source,
        MultiSink([bad, good]),
        LoopConfig("go", on_fault="retry"),  # a sink fault ends the run all the same
        log=ev.log(),
        timer=Clock(),
    )
    with source:
        summary = loop.run()
    # The other sink never saw step 2's motion: its last record is the STOP; the sink that
    # raised took the STOP (it fails only once), so every output got it and stderr need not.
    assert [r["action_id"] for r in good.records] == [1, 1, 0]
    assert [r["action_id"] for r in bad.records] == [1, 1, 0]
    logs = [x for _, x in ev.items]
    assert logs == [f"memvln-edge: fault at step 2: sink_error: bad: {describe(error)}"]
    assert summary.ended == "fault" and summary.exit_code == EXIT_FAULT


def test_a_sink_that_cannot_deliver_stops_the_others_and_stderr_gets_the_stop():
    from memvln_edge.sinks import SinkError

    class Dead(ListSink):
        def write(self, record):
            if len(self.records) == 2:
                raise SinkError("sink dead: cannot send (Network is unreachable)")
            super().write(record)

    bad, good = Dead("dead"), ListSink("good")
    ev = Events()
    source = ScriptedSource([frame(i) for i in range(5)])
    loop = ControlLoop(
        FakePolicy([1]),
        source,
        MultiSink([bad, good]),
        LoopConfig("go", on_fault="retry"),  # a sink fault ends the run all the same
        log=ev.log(),
        timer=Clock(),
    )
    with source:
        summary = loop.run()
    # The other sink never saw step 2's motion: its last record is the STOP. The dead one,
    # which said it cannot deliver, is not written again (no "STOP not delivered" below).
    assert [r["action_id"] for r in good.records] == [1, 1, 0]
    assert [r["action_id"] for r in bad.records] == [1, 1]
    logs = [x for _, x in ev.items]
    assert logs[0].startswith("stop: ") and json.loads(logs[0][6:])["action_id"] == 0
    assert (
        logs[1]
        == "memvln-edge: fault at step 2: sink_error: sink dead: cannot send (Network is unreachable)"
    )
    assert len(logs) == 2
    assert summary.ended == "fault" and summary.exit_code == EXIT_FAULT


def test_a_sink_that_refuses_the_stop_is_named_in_the_one_line():
    flaky = ListSink("flaky", fail_at=1, error=OSError(28, "No space left on device"))
    good = ListSink("good")
    ev = Events()
    source = ScriptedSource([frame(0), SourceTimeout("late")])
    loop = ControlLoop(
        FakePolicy([1]), source, MultiSink([flaky, good]), LoopConfig("go"), log=ev.log()
    )
    with source:
        summary = loop.run()
    assert [r["action_id"] for r in good.records] == [1, 0]
    (line,) = fault_lines(ev)
    assert "source_timeout" in line and "STOP not delivered to flaky: OSError" in line
    assert summary.exit_code == EXIT_FAULT


def test_a_sink_that_dropped_every_record_is_a_fault_at_the_end():
    class Deaf(ListSink):
        def delivery(self):
            return {"sent": 0, "dropped": len(self.records)}

    deaf = Deaf("udp:deaf:9")
    ev = Events()
    source = ScriptedSource([frame(i) for i in range(2)])
    loop = ControlLoop(FakePolicy([1]), source, deaf, LoopConfig("go"), log=ev.log())
    with source:
        summary = loop.run()
    assert (
        deaf.records[-1]["action_id"] == 0
        and "every record was dropped" in (deaf.records[-1]["reason"])
    )
    assert summary.ended == "fault" and summary.sinks == {"udp:deaf:9": {"sent": 0, "dropped": 3}}


def test_a_base_exception_still_stops_first_then_propagates():
    ev = Events()
    with pytest.raises(SystemExit):
        run(FakePolicy([1, SystemExit(3)]), [frame(i) for i in range(5)], events=ev)
    assert records(ev)[-1]["action_id"] == 0 and "SystemExit" in records(ev)[-1]["reason"]


def test_reset_failures():
    from memvln_edge.errors import MemVLNError

    class BadReset(FakePolicy):
        def __init__(self, error):
            super().__init__([1])
            self.error = error

        def reset(self, instruction):
            raise self.error

    summary, ev = run(BadReset(RuntimeError("tokenizer crashed")), [frame(0)])
    assert records(ev)[-1]["action_id"] == 0 and summary.exit_code == EXIT_FAULT
    ev = Events()
    with pytest.raises(MemVLNError, match="instruction"):  # bad input: exit 2, nothing sent
        run(BadReset(MemVLNError("instruction is empty")), [frame(0)], events=ev)
    assert ev.items == []


@pytest.mark.parametrize("timeout", [-1.0, 0.0, float("nan"), float("inf")])
def test_bad_read_timeout_and_deadline(timeout):
    from memvln_edge.errors import MemVLNError

    with pytest.raises(MemVLNError, match="^read_timeout_s "):
        LoopConfig("go", read_timeout_s=timeout)
    with pytest.raises(MemVLNError, match="^deadline_ms "):
        LoopConfig("go", deadline_ms=-timeout if timeout == 0 else -abs(timeout))


# --- through the CLI: deadlines, bombs, sinks, arguments (a fake policy, no model) -------------


class CliPolicy(FakePolicy):
    name = "fake"

    class pyramid:  # noqa: N801 - stands in for a PyramidConfig
        resolutions = (64, 32, 32)


@pytest.fixture
def cli(monkeypatch, tmp_path, capsys):
    """``cli(args, policy=None, source=None)`` -> (exit code, stdout records, stderr lines)."""
    from PIL import Image

    from memvln_edge import cli as cli_module

    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(4):
        Image.new("RGB", (16, 12), (i * 40, 0, 0)).save(folder / f"{i:02d}.png")

    def call(args, policy=None, source=None):
        policy = policy or CliPolicy([1])
        monkeypatch.setattr(cli_module, "make_policy", lambda a, p: policy)
        if source is not None:
            monkeypatch.setattr(cli_module, "source_for", lambda a, p, resolution=None: source)
        args = [str(folder) if a == "FRAMES" else a for a in args]
        rc = cli_module.main(["run", "--instruction", "go", *args])
        out, err = capsys.readouterr()
        assert "Traceback" not in err
        return rc, [json.loads(x) for x in out.splitlines()], err.splitlines()

    call.folder = folder
    return call


def slow_profile(tmp_path):
    """The cpu profile's shape with a deadline every real step misses (1 ps), so no test waits."""
    path = tmp_path / "slow.toml"
    path.write_text(
        'providers = ["CPUExecutionProvider"]\nprecision = "fp32"\ndeadline_ms = 1e-9\n'
    )
    return str(path)


def test_a_replay_has_no_deadline_unless_one_is_given(cli, tmp_path):
    profile = slow_profile(tmp_path)
    rc, recs, err = cli(["--images", "FRAMES", "--ignore-stop", "--profile", profile])
    assert rc == 0 and len(recs) == 4 and "deadline none" in err[0]
    rc, recs, err = cli(
        ["--images", "FRAMES", "--ignore-stop", "--profile", profile, "--deadline-ms", "1e-9"]
    )
    assert rc == EXIT_FAULT and [r["action_id"] for r in recs] == [1, 0]  # step 0 is exempt
    assert "deadline" in recs[-1]["reason"]


def test_a_live_source_keeps_the_profiles_deadline(cli, tmp_path):
    live = ScriptedSource([frame(i) for i in range(4)], live=True)
    rc, recs, err = cli(["--ignore-stop", "--profile", slow_profile(tmp_path)], source=live)
    assert rc == EXIT_FAULT and "deadline 1e-09 ms" in err[0]
    assert [r["action_id"] for r in recs] == [1, 0] and "deadline" in recs[-1]["reason"]


def test_deadline_rule_by_source_kind():
    from memvln_edge.cli import deadline_for
    from memvln_edge.profiles import load_profile
    from memvln_edge.sources import ImageFolderSource, VideoSource

    cpu = load_profile("cpu")
    assert deadline_for(VideoSource("clip.mp4"), cpu, None) is None
    assert deadline_for(ImageFolderSource("frames"), cpu, None) is None
    assert deadline_for(VideoSource("clip.mp4", realtime=True), cpu, None) == cpu.deadline_ms
    assert deadline_for(ScriptedSource([], live=True), cpu, None) == cpu.deadline_ms
    assert deadline_for(VideoSource("clip.mp4"), cpu, 75.0) == 75.0


def test_a_decompression_bomb_in_the_folder_stops_first(cli):
    from test_sources import png_header

    (cli.folder / "02.png").write_bytes(png_header(20000, 20000))
    rc, recs, err = cli(["--images", "FRAMES", "--ignore-stop"])
    assert rc == EXIT_FAULT and [r["action_id"] for r in recs] == [1, 1, 0]
    assert "decompression-bomb" in recs[-1]["reason"]
    (line,) = [x for x in err if x.startswith("memvln-edge: fault")]
    assert line.startswith("memvln-edge: fault at step 2: malformed_frame: images")


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--video", "clip.mp4", "--realtime", "--read-timeout", "-1"], "--read-timeout -1"),
        (["--video", "clip.mp4", "--read-timeout", "nan"], "--read-timeout nan"),
        (["--video", "clip.mp4", "--deadline-ms", "0"], "--deadline-ms 0"),
        (["--images", "FRAMES", "--realtime"], "--realtime is a --video option"),
    ],
)
def test_bad_timing_arguments_are_one_line_and_exit_2(cli, args, needle):
    rc, recs, err = cli(args)
    assert rc == 2 and recs == [] and err == [err[-1]] and err[-1].startswith("error: ")
    assert needle in err[-1]


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="requires /dev/full (Linux)")
def test_a_file_sink_on_a_full_disk_stops_the_other_sink(cli):
    rc, recs, err = cli(["--images", "FRAMES", "--sink", "file:/dev/full", "--sink", "-"])
    assert rc == EXIT_FAULT and [r["action_id"] for r in recs] == [0]  # never a motion
    assert "No space left" in recs[0]["reason"]
    assert err[1].startswith("stop: ") and err[2].startswith("memvln-edge: fault at step 0")
    assert json.loads(err[-1].removeprefix("summary: "))["sinks"]["/dev/full"] == {"sent": 0}


def test_a_udp_sink_that_cannot_send_is_a_fault(cli):
    rc, recs, err = cli(["--images", "FRAMES", "--sink", "udp:255.255.255.255:9"])
    assert rc == EXIT_FAULT and recs == []
    assert json.loads(err[1].removeprefix("stop: "))["action_id"] == 0
    assert "cannot send" in err[2]
    summary = json.loads(err[-1].removeprefix("summary: "))
    assert summary["sinks"]["udp:255.255.255.255:9"] == {"sent": 0, "dropped": 1}

"""Sinks write strict JSON (NaN -> null) one record per line or datagram; the executor maps every
action in both modes."""

from __future__ import annotations

import errno
import io
import json
import math
import os
import socket
from pathlib import Path

import numpy as np
import pytest

from memvln_edge.actions import ACTIONS, LowLevel
from memvln_edge.errors import MemVLNError
from memvln_edge.executor import EXECUTOR_MODES, Executor, ExecutorConfig, execute
from memvln_edge.sinks import (
    JsonlSink,
    MultiSink,
    SinkError,
    UdpSink,
    make_sink,
    make_sinks,
    to_json,
)

RECORD = {"step": 3, "action": 2, "latency_ms": 12.5, "logits": [0.1, float("nan"), -math.inf]}


def test_jsonl_to_stream_is_compact_strict_and_flushed() -> None:
    stream = io.StringIO()
    sink = JsonlSink(stream)
    sink.write(RECORD)
    sink.write({"step": 4, "score": np.float32(np.inf), "ids": np.arange(2), "ok": np.bool_(True)})
    sink.close()
    lines = stream.getvalue().splitlines()
    assert lines[0] == '{"step":3,"action":2,"latency_ms":12.5,"logits":[0.1,null,null]}'
    assert json.loads(lines[1]) == {"step": 4, "score": None, "ids": [0, 1], "ok": True}
    assert not stream.closed  # a stream handed in stays the caller's


def test_jsonl_to_file_path(tmp_path: Path) -> None:
    path = tmp_path / "steps.jsonl"
    sink = make_sink(f"file:{path}")
    sink.write(RECORD)
    # Flushed per record: the line is on disk before close (a crash keeps finished steps).
    assert json.loads(path.read_text())["logits"] == [0.1, None, None]
    sink.write({"step": 4})
    sink.close()
    assert [json.loads(line)["step"] for line in path.read_text().splitlines()] == [3, 4]


def test_plain_path_and_stdout_specs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "plain.jsonl"
    sink = make_sink(str(path))
    sink.write({"a": 1})
    sink.close()
    assert path.read_text() == '{"a":1}\n'
    for spec in ("-", "stdout"):
        out = make_sink(spec)
        out.write({"spec": spec})
        out.close()
    assert capsys.readouterr().out.splitlines() == ['{"spec":"-"}', '{"spec":"stdout"}']


def test_enums_become_names() -> None:
    assert to_json({"a": LowLevel.FORWARD}) == '{"a":"FORWARD"}'


def test_unserialisable_value_is_a_bug_not_silence() -> None:
    with pytest.raises(TypeError, match="object"):
        to_json({"x": object()})


def test_udp_sends_one_datagram_per_record() -> None:
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(2.0)
    try:
        port = receiver.getsockname()[1]
        sink = make_sink(f"udp:127.0.0.1:{port}")
        assert isinstance(sink, UdpSink)
        sink.write(RECORD)
        sink.write({"step": 4})
        sink.close()
        first, second = receiver.recv(65536), receiver.recv(65536)
    finally:
        receiver.close()
    assert json.loads(first) == {**RECORD, "logits": [0.1, None, None]}
    assert json.loads(second) == {"step": 4}


def test_udp_record_too_large_for_a_datagram() -> None:
    sink = UdpSink("127.0.0.1", 9)
    try:
        with pytest.raises(MemVLNError, match="does not fit one datagram"):
            sink.write({"blob": "x" * 70000})
    finally:
        sink.close()


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="requires /dev/full (Linux)")
def test_file_sink_on_a_full_disk_raises_one_line_and_closes_quietly() -> None:
    sink = make_sink("file:/dev/full")
    with pytest.raises(SinkError) as err:
        sink.write({"step": 0})
    assert "/dev/full" in str(err.value) and "No space left" in str(err.value)
    assert "\n" not in str(err.value)
    assert sink.delivery() == {"sent": 0}
    sink.close()  # the lost line was reported by write: close does not fail a second time


def test_stream_sink_on_a_closed_stream_raises_sink_error() -> None:
    stream = io.StringIO()
    sink = JsonlSink(stream)
    sink.write({"step": 0})
    stream.close()
    with pytest.raises(SinkError, match="cannot write"):
        sink.write({"step": 1})
    assert sink.delivery() == {"sent": 1}


class FakeSocket:
    """sendto fails with the scripted errno values (None: delivered)."""

    def __init__(self, errnos: list[int | None]) -> None:
        self.errnos = list(errnos)
        self.sent: list[bytes] = []

    def sendto(self, payload: bytes, address: object) -> int:
        code = self.errnos.pop(0) if self.errnos else None
        if code is not None:
            raise OSError(code, os.strerror(code))
        self.sent.append(payload)
        return len(payload)

    def close(self) -> None:
        pass


def udp_with(errnos: list[int | None], **options: int) -> UdpSink:
    sink = UdpSink("127.0.0.1", 9, **options)
    sink._socket.close()
    sink._socket = FakeSocket(errnos)  # type: ignore[assignment]
    return sink


@pytest.mark.parametrize("code", [errno.EACCES, errno.EPERM, errno.ENETUNREACH])
def test_udp_permanent_send_error_is_a_sink_error_at_once(code: int) -> None:
    sink = udp_with([code])
    with pytest.raises(SinkError) as err:
        sink.write({"step": 0})
    assert os.strerror(code) in str(err.value) and "udp:127.0.0.1:9" in str(err.value)
    assert sink.delivery() == {"sent": 0, "dropped": 1}


def test_udp_transient_drops_are_counted_until_too_many_in_a_row() -> None:
    busy = errno.ENOBUFS
    sink = udp_with([busy, busy, None, busy, busy, busy], max_consecutive_drops=3)
    for step in range(5):  # two drops, a delivery (resets the run), two drops
        sink.write({"step": step})
    assert sink.delivery() == {"sent": 1, "dropped": 4}
    with pytest.raises(SinkError, match="3 sends in a row failed"):
        sink.write({"step": 5})
    assert sink.delivery() == {"sent": 1, "dropped": 5}


def test_udp_to_a_broadcast_address_is_refused() -> None:
    # Without SO_BROADCAST Linux refuses the datagram (EACCES), or has no route (ENETUNREACH):
    # both are permanent, so the first write fails instead of dropping silently.
    sink = UdpSink("255.255.255.255", 9)
    try:
        with pytest.raises(SinkError, match="cannot send"):
            sink.write({"step": 0})
    finally:
        sink.close()


def test_udp_rejects_a_bad_drop_limit() -> None:
    with pytest.raises(MemVLNError, match="max_consecutive_drops"):
        UdpSink("127.0.0.1", 9, max_consecutive_drops=0)


def test_make_sinks_one_several_and_a_bad_one(tmp_path: Path) -> None:
    one = make_sinks([str(tmp_path / "a.jsonl")])
    assert isinstance(one, JsonlSink)
    one.close()
    several = make_sinks([str(tmp_path / "b.jsonl"), "udp:127.0.0.1:9"])
    assert isinstance(several, MultiSink) and len(several.sinks) == 2
    several.close()
    with pytest.raises(MemVLNError, match="scheme 'tcp'"):
        make_sinks([str(tmp_path / "c.jsonl"), "tcp:x:1"])
    with pytest.raises(MemVLNError, match="no sink"):
        make_sinks([])


class Recorder:
    def __init__(self, fail_close: bool = False) -> None:
        self.records: list[dict] = []
        self.closed = False
        self.fail_close = fail_close

    def write(self, record: dict) -> None:
        self.records.append(record)

    def close(self) -> None:
        self.closed = True
        if self.fail_close:
            raise OSError("disk gone")


def test_multisink_writes_all_and_closes_all_even_on_failure() -> None:
    a, b = Recorder(fail_close=True), Recorder()
    multi = MultiSink([a, b])
    multi.write({"step": 1})
    with pytest.raises(OSError, match="disk gone"):
        multi.close()
    assert a.records == b.records == [{"step": 1}]
    assert a.closed and b.closed


@pytest.mark.parametrize(
    ("spec", "fragment"),
    [
        ("", "is empty"),
        ("udp:localhost", "expected udp:HOST:PORT"),
        ("udp:localhost:http", "expected udp:HOST:PORT"),
        ("udp:localhost:0", "expected 1..65535"),
        ("udp:localhost:70000", "expected 1..65535"),
        ("tcp:localhost:9000", "scheme 'tcp'"),
        ("file:", "has no path"),
        ("/nonexistent-dir-memvln/x.jsonl", "cannot open for writing"),
    ],
)
def test_bad_sink_specs_are_one_line(spec: str, fragment: str) -> None:
    with pytest.raises(MemVLNError) as err:
        make_sink(spec)
    assert fragment in str(err.value) and "\n" not in str(err.value)


def test_udp_ipv6_spec_in_brackets() -> None:
    if not socket.has_ipv6:
        pytest.skip("requires IPv6 support")
    try:
        sink = make_sink("udp:[::1]:9")
    except (MemVLNError, OSError) as err:
        pytest.skip(f"requires an IPv6 loopback ({err})")
    assert isinstance(sink, UdpSink) and sink.address[0] == "::1"
    sink.close()


# --- executor -------------------------------------------------------------------------------

LOW_LEVEL = {
    0: ["STOP"],
    1: ["FORWARD"],
    2: ["FORWARD", "FORWARD"],
    3: ["FORWARD", "FORWARD", "FORWARD"],
    4: ["LEFT"],
    5: ["LEFT", "LEFT"],
    6: ["LEFT", "LEFT", "LEFT"],
    7: ["RIGHT"],
    8: ["RIGHT", "RIGHT"],
    9: ["RIGHT", "RIGHT", "RIGHT"],
}


@pytest.mark.parametrize("action_id", range(len(ACTIONS)))
def test_low_level_for_every_action(action_id: int) -> None:
    assert execute(action_id) == {"low_level": LOW_LEVEL[action_id]}
    assert json.loads(to_json(execute(action_id))) == {"low_level": LOW_LEVEL[action_id]}


@pytest.mark.parametrize("action_id", range(len(ACTIONS)))
def test_velocity_for_every_action(action_id: int) -> None:
    config = ExecutorConfig(mode="velocity", max_linear=0.25, max_angular=0.5)
    out = Executor(config)(action_id)
    assert set(out) == {"velocity"}
    v = out["velocity"]
    assert set(v) == {"linear", "angular", "duration_s"}
    spec = ACTIONS[action_id]
    # Integrating the command reproduces the action's distance and angle (left positive).
    assert v["linear"] * v["duration_s"] == pytest.approx(spec.forward_m)
    assert v["angular"] * v["duration_s"] == pytest.approx(math.radians(spec.turn_deg))
    assert abs(v["linear"]) <= 0.25 and abs(v["angular"]) <= 0.5
    if action_id == 0:
        assert v == {"linear": 0.0, "angular": 0.0, "duration_s": 0.0}


def test_executor_rejects_bad_config_and_ids() -> None:
    assert EXECUTOR_MODES == ("low_level", "velocity")
    with pytest.raises(MemVLNError, match="mode 'teleport'"):
        ExecutorConfig(mode="teleport")  # type: ignore[arg-type]
    with pytest.raises(MemVLNError, match="max_linear"):
        ExecutorConfig(mode="velocity", max_linear=0.0)
    with pytest.raises(MemVLNError, match="max_angular"):
        ExecutorConfig(max_angular=float("nan"))
    with pytest.raises(MemVLNError, match="action id 10"):
        execute(10)

"""memvln-edge serve when clients hold streams, leave, or guess: stream slots are bounded and never
starve Info, health, StartEpisode or another robot's Step; an idle stream ends; a stream is one
session's; a step whose caller left is dropped, not computed; a session answers only to the
client holding its secret, and no record carries the secret. A stand-in policy whose steps wait
on events (no sleeps, no timed assertions): these tests need no bundle."""

from __future__ import annotations

import json
import queue
import threading

import numpy as np
import pytest

grpc = pytest.importorskip("grpc")
pytest.importorskip("grpc_health")

from memvln_edge.policy import StepOutput  # noqa: E402
from memvln_edge.runtime.loop import LoopConfig  # noqa: E402
from memvln_edge.serve import memvln_pb2 as pb  # noqa: E402
from memvln_edge.serve import memvln_pb2_grpc as pb_grpc  # noqa: E402
from memvln_edge.serve.client import RemotePolicy  # noqa: E402
from memvln_edge.serve.frames import encode_frame  # noqa: E402
from memvln_edge.serve.server import PolicyServer, ServeConfig  # noqa: E402
from memvln_edge.sources import ScriptedSource  # noqa: E402
from memvln_edge.spec import PyramidConfig  # noqa: E402

WAIT_S = 10.0  # an upper bound on waiting for something that happens at once


class GatedPolicy:
    """Forks share ``log`` (the first pixel of every frame stepped); a frame whose first pixel
    has a gate waits for it."""

    name = "gated"
    pyramid = PyramidConfig()

    def __init__(self, log=None, gates=None, entered=None):
        self.log = [] if log is None else log
        self.gates = gates or {}
        self.entered = entered or threading.Semaphore(0)

    def fork(self):
        return GatedPolicy(self.log, self.gates, self.entered)

    def reset(self, instruction):
        pass

    def step(self, image):
        value = int(image[0, 0, 0])
        self.entered.release()
        gate = self.gates.get(value)
        if gate is not None:
            assert gate.wait(WAIT_S), "gate never opened"
        self.log.append(value)
        return StepOutput(action_id=2, logits=np.arange(10, dtype=np.float32))


def frame(v):
    return np.full((8, 8, 3), v, np.uint8)


def status_of(call):
    with pytest.raises(grpc.RpcError) as err:
        call()
    return err.value.code(), err.value.details()


def request(reply, v, **fields):
    return pb.StepRequest(
        session_id=reply.session_id,
        session_secret=reply.session_secret,
        **encode_frame(frame(v)),
        **fields,
    )


def start(stub):
    return stub.StartEpisode(pb.StartEpisodeRequest(instruction="go"), timeout=WAIT_S)


def until(condition):
    """Waits (bounded) for a condition another thread makes true; fails if it never does."""
    event = threading.Event()
    for _ in range(int(WAIT_S / 0.01)):
        if condition():
            return
        event.wait(0.01)
    raise AssertionError("the condition never held")


class Held:
    """A StepStream whose client sends the given requests, then nothing until released."""

    def __init__(self, stub, first=()):
        self.release = threading.Event()
        self.replies: queue.Queue = queue.Queue()
        self.first = list(first)
        self.call = stub.StepStream(self._requests())
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _requests(self):
        yield from self.first
        self.release.wait(WAIT_S)

    def _read(self):
        try:
            for reply in self.call:
                self.replies.put(reply)
            self.replies.put(None)
        except grpc.RpcError as exc:
            self.replies.put(exc)

    def end(self):
        self.release.set()
        self.call.cancel()
        self.thread.join(WAIT_S)


@pytest.fixture
def serve():
    servers = []

    def make(policy=None, **config):
        s = PolicyServer(policy or GatedPolicy(), ServeConfig(port=0, **config)).start()
        servers.append(s)
        channel = grpc.insecure_channel(f"127.0.0.1:{s.port}")
        servers.append(channel)
        return s, pb_grpc.PolicyStub(channel), channel

    yield make
    for item in reversed(servers):
        item.close() if isinstance(item, grpc.Channel) else item.stop(grace=0)


def test_streams_past_max_streams_are_refused_and_nothing_else_starves(serve):
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    # --max-sessions 1 made 8 idle streams starve every call before (a worker each).
    server, stub, channel = serve(max_sessions=1, max_streams=8)
    held = [Held(stub) for _ in range(8)]
    until(lambda: server.service._streams == 8)
    code, details = status_of(lambda: list(stub.StepStream(iter([]), timeout=WAIT_S)))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "--max-streams" in details
    assert stub.Info(pb.InfoRequest(), timeout=WAIT_S).max_streams == 8
    health = health_pb2_grpc.HealthStub(channel)
    assert health.Check(health_pb2.HealthCheckRequest(), timeout=WAIT_S).status == 1
    robot = start(stub)
    for v in range(1, 20):  # another robot steps on and on while the streams stay open
        assert stub.Step(request(robot, v), timeout=WAIT_S).step == v - 1
    for h in held:
        h.end()
    until(lambda: server.service._streams == 0)  # the slots are free again
    assert 'memvln_faults_total{code="RESOURCE_EXHAUSTED"} 1.0' in server.metrics.text()


def test_an_idle_stream_ends_and_frees_its_slot(serve):
    server, stub, _ = serve(max_streams=1, stream_idle_s=0.2)
    robot = start(stub)
    held = Held(stub, [request(robot, 1)])
    assert held.replies.get(timeout=WAIT_S).step == 0  # its frame is answered
    ended = held.replies.get(timeout=WAIT_S)  # then no frame for 0.2 s
    assert isinstance(ended, grpc.RpcError)
    assert ended.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    assert "no frame for 0.2 s (the server's --stream-idle-s)" in ended.details()
    held.end()
    until(lambda: server.service._streams == 0)
    replies = list(stub.StepStream(iter([request(robot, 2)]), timeout=WAIT_S))
    assert [r.step for r in replies] == [1]


def test_a_stream_belongs_to_one_session_and_a_session_has_one_stream(serve):
    server, stub, _ = serve()
    a, b = start(stub), start(stub)
    code, details = status_of(
        lambda: list(stub.StepStream(iter([request(a, 1), request(b, 2)]), timeout=WAIT_S))
    )
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "bound to session" in details
    held = Held(stub, [request(a, 3)])
    assert held.replies.get(timeout=WAIT_S).frame_id == 0
    code, details = status_of(lambda: list(stub.StepStream(iter([request(a, 4)]), timeout=WAIT_S)))
    assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "has a stream open already" in details
    held.end()
    until(lambda: server.service._streams == 0)
    assert [r.step for r in stub.StepStream(iter([request(a, 5)]), timeout=WAIT_S)] == [2]


def test_a_step_whose_caller_left_is_dropped_before_it_runs_and_counted(serve):
    gate = threading.Event()
    policy = GatedPolicy(gates={7: gate})
    server, stub, _ = serve(policy, max_concurrent=1)
    busy, other = start(stub), start(stub)
    running = threading.Thread(target=lambda: stub.Step(request(busy, 7), timeout=WAIT_S))
    running.start()
    assert policy.entered.acquire(timeout=WAIT_S)  # the only step worker is taken
    code, _ = status_of(lambda: stub.Step(request(other, 9), timeout=0.2))
    assert code == grpc.StatusCode.DEADLINE_EXCEEDED
    until(lambda: 'code="DEADLINE_EXCEEDED"} 1.0' in server.metrics.text())  # the server's too
    gate.set()
    running.join(WAIT_S)
    until(lambda: "memvln_steps_dropped_total 1.0" in server.metrics.text())
    assert policy.log == [7]  # frame 9 was never computed
    assert stub.Step(request(other, 3), timeout=WAIT_S).step == 0  # and its session goes on


def test_a_session_answers_only_to_the_client_with_its_secret(serve):
    server, stub, _ = serve()
    robot = start(stub)
    assert len(robot.session_secret) >= 32
    code, unknown = status_of(
        lambda: stub.Step(pb.StepRequest(session_id="robot-does-not-exist", raw=pb.RawImage()))
    )
    assert code == grpc.StatusCode.NOT_FOUND
    stolen = pb.StartEpisodeReply(session_id=robot.session_id)  # the id alone, from a record
    guessed = pb.StartEpisodeReply(session_id=robot.session_id, session_secret="x" * 32)
    for thief in (stolen, guessed):
        for call in (
            lambda t=thief: stub.Step(request(t, 1), timeout=WAIT_S),
            lambda t=thief: list(stub.StepStream(iter([request(t, 1)]), timeout=WAIT_S)),
            lambda t=thief: stub.EndEpisode(
                pb.EndEpisodeRequest(session_id=t.session_id, session_secret=t.session_secret)
            ),
        ):
            code, details = status_of(call)
            assert code == grpc.StatusCode.NOT_FOUND
            # Indistinguishable from an id that was never issued.
            assert details == unknown.replace("robot-does-not-exist", robot.session_id)
    assert server.service.sessions.get(robot.session_id, robot.session_secret).steps == 0
    assert stub.Step(request(robot, 1), timeout=WAIT_S).step == 0  # nothing reached its memory


class ListSink:
    def __init__(self):
        self.records = []

    def write(self, record):
        self.records.append(record)

    def close(self):
        pass


def test_no_record_or_log_of_a_remote_run_carries_the_session_secret(serve, capsys):
    server, _, _ = serve()
    policy = RemotePolicy(f"127.0.0.1:{server.port}", deadline_ms=5000)
    secrets = []
    original = policy._start

    def spy(instruction):
        original(instruction)
        secrets.append(policy._secret)

    policy._start = spy
    sink = ListSink()
    source = ScriptedSource([frame(1), frame(2), frame(3)])
    with source:
        policy.control_loop(
            policy, source, sink, LoopConfig(instruction="go", ignore_stop=True)
        ).run()
    assert len(sink.records) == 3 and secrets and len(secrets[0]) >= 32
    text = json.dumps(sink.records) + "".join(capsys.readouterr())
    assert sink.records[0]["session"] in text and secrets[0] not in text


def test_the_client_names_each_status_for_what_it_is():
    from memvln_edge.errors import MemVLNError
    from memvln_edge.policy import PolicyFault
    from memvln_edge.serve.client import ServerError

    class Refused(grpc.RpcError):
        def __init__(self, code, details):
            self._code, self._details = code, details

        def code(self):
            return self._code

        def details(self):
            return self._details

    policy = RemotePolicy("127.0.0.1:1")
    for code, kind in (
        (grpc.StatusCode.INVALID_ARGUMENT, MemVLNError),
        (grpc.StatusCode.INTERNAL, PolicyFault),
        (grpc.StatusCode.RESOURCE_EXHAUSTED, ServerError),
        (grpc.StatusCode.PERMISSION_DENIED, ServerError),
        (grpc.StatusCode.UNAUTHENTICATED, ServerError),
        (grpc.StatusCode.NOT_FOUND, ServerError),
    ):
        got = policy._failure(Refused(code, ""), "Step")  # an empty detail is fine too
        assert type(got) is kind, (code, got)
        assert code.name in str(got) and "\n" not in str(got)
    text = str(policy._failure(Refused(grpc.StatusCode.UNAUTHENTICATED, "wrong bearer token")))
    assert "the server refused this robot's token" in text and "--token-file" in text

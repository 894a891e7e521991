"""The session table of memvln-edge serve, without gRPC: order, newest-frame-only, concurrency,
limits and expiry, driven by policies that block on events (no sleeps, no timing)."""

from __future__ import annotations

import gc
import threading
import weakref

import numpy as np
import pytest

pytest.importorskip("grpc")

from memvln_edge.serve.sessions import (  # noqa: E402
    CallerGone,
    SessionClosed,
    SessionManager,
    SessionNotFound,
    Superseded,
    TooManySessions,
)


class GatedPolicy:
    """step(frame) records frame[0,0,0], then waits for its gate (if any) to open."""

    def __init__(self, log, gates=None, running=None):
        self.log, self.gates, self.running = log, gates or {}, running

    def step(self, image):
        value = int(image[0, 0, 0])
        if self.running is not None:
            self.running.enter()
        try:
            gate = self.gates.get(value)
            if gate is not None:
                assert gate.wait(10), "gate never opened"
            self.log.append(value)
            return value
        finally:
            if self.running is not None:
                self.running.leave()


class Running:
    def __init__(self):
        self.lock, self.now, self.peak = threading.Lock(), 0, 0
        self.entered = threading.Semaphore(0)

    def enter(self):
        with self.lock:
            self.now += 1
            self.peak = max(self.peak, self.now)
        self.entered.release()

    def leave(self):
        with self.lock:
            self.now -= 1


def img(v):
    return np.full((2, 2, 3), v, np.uint8)


def open_session(manager, policy, sid="", release=None):
    return manager.open(lambda: (policy, None, None, release), "go", sid)


def test_frames_of_a_session_run_in_order_and_a_queued_frame_is_replaced_by_a_newer_one():
    log, gate = [], threading.Event()
    running = Running()
    m = SessionManager(max_sessions=2, max_concurrent=2, ttl_s=60)
    s = open_session(m, GatedPolicy(log, {1: gate}, running))
    first = m.submit(s, img(1), frame_id=1)
    assert running.entered.acquire(timeout=10)  # frame 1 is running, blocked on its gate
    second = m.submit(s, img(2), frame_id=2)  # queued
    third = m.submit(s, img(3), frame_id=3)  # replaces frame 2
    with pytest.raises(Superseded, match="frame 2 .* replaced by frame 3"):
        second.wait(10)
    gate.set()
    assert first.wait(10) == 1 and third.wait(10) == 3
    assert log == [1, 3] and (first.step_index, third.step_index) == (0, 1)
    m.shutdown()


def test_different_sessions_run_concurrently_up_to_max_concurrent():
    log, running = [], Running()
    gates = {v: threading.Event() for v in (1, 2, 3)}
    m = SessionManager(max_sessions=3, max_concurrent=2, ttl_s=60)
    jobs = [m.submit(open_session(m, GatedPolicy(log, gates, running)), img(v)) for v in (1, 2, 3)]
    assert running.entered.acquire(timeout=10) and running.entered.acquire(timeout=10)
    assert not running.entered.acquire(timeout=0.2)  # the third waits for a worker
    assert running.now == 2
    for g in gates.values():
        g.set()
    assert sorted(j.wait(10) for j in jobs) == [1, 2, 3]
    assert running.peak == 2
    m.shutdown()


def test_max_sessions_is_refused_with_a_clear_message_and_a_closed_slot_is_free_again():
    m = SessionManager(max_sessions=2, max_concurrent=1, ttl_s=60)
    a = open_session(m, GatedPolicy([]))
    open_session(m, GatedPolicy([]))
    with pytest.raises(TooManySessions, match="2 sessions are open.*--max-sessions"):
        open_session(m, GatedPolicy([]))
    m.close(a.id, a.secret)
    assert open_session(m, GatedPolicy([])).id != a.id
    with pytest.raises(SessionNotFound, match="not open on this server"):
        m.get(a.id, a.secret)
    m.shutdown()


def test_a_failing_build_frees_its_reserved_slot():
    m = SessionManager(max_sessions=1, max_concurrent=1, ttl_s=60)

    def broken():
        raise ValueError("instruction: bad")

    with pytest.raises(ValueError, match="bad"):
        m.open(broken, "go")
    assert len(m) == 0 and open_session(m, GatedPolicy([]))
    m.shutdown()


def test_idle_sessions_expire_after_the_ttl_and_free_their_policy():
    now = [0.0]
    m = SessionManager(max_sessions=4, max_concurrent=1, ttl_s=30, clock=lambda: now[0])
    policy = GatedPolicy([])
    ref = weakref.ref(policy)
    s = open_session(m, policy, "robot-0001")
    assert m.submit(s, img(1)).wait(10) == 1
    del policy
    now[0] = 29.0
    assert m.expire() == [] and m.get("robot-0001", s.secret) is s
    now[0] = 29.0 + 30.5  # 30.5 s after the last frame
    with pytest.raises(SessionNotFound, match="expired after --session-ttl 30 s idle"):
        m.get("robot-0001", s.secret)
    del s
    gc.collect()
    assert ref() is None  # nothing holds the session's memory any more
    m.shutdown()


def test_a_running_session_does_not_expire_and_ending_one_fails_its_queued_frame():
    now = [0.0]
    gate = threading.Event()
    running = Running()
    m = SessionManager(max_sessions=2, max_concurrent=1, ttl_s=1, clock=lambda: now[0])
    s = open_session(m, GatedPolicy([], {1: gate}, running))
    first = m.submit(s, img(1))
    assert running.entered.acquire(timeout=10)
    queued = m.submit(s, img(2))
    now[0] = 100.0
    assert m.expire() == []  # busy: a long step is not idleness
    m.close(s.id, s.secret)
    with pytest.raises(SessionClosed, match="ended before this frame ran"):
        queued.wait(10)
    gate.set()
    assert first.wait(10) == 1


def test_a_proposed_session_id_is_checked():
    m = SessionManager(max_sessions=2, max_concurrent=1, ttl_s=60)
    with pytest.raises(ValueError, match="expected 8-64 characters"):
        open_session(m, GatedPolicy([]), "bad id!")
    m.shutdown()


def test_a_session_is_found_only_with_its_secret_and_a_wrong_one_looks_like_no_session():
    m = SessionManager(max_sessions=2, max_concurrent=1, ttl_s=60)
    a = open_session(m, GatedPolicy([]), "robot-0001")
    b = open_session(m, GatedPolicy([]))
    assert len(a.secret) >= 32 and a.secret != b.secret
    with pytest.raises(SessionNotFound) as unknown:
        m.get("robot-0002", a.secret)
    for wrong in ("", b.secret, a.secret[:-1], "é" * 8):
        with pytest.raises(SessionNotFound) as err:
            m.get("robot-0001", wrong)
        assert str(err.value) == str(unknown.value).replace("robot-0002", "robot-0001")
        with pytest.raises(SessionNotFound):
            m.close("robot-0001", wrong)
    assert m.get("robot-0001", a.secret) is a  # still open: the wrong closes did nothing
    assert a.secret not in repr(a)
    m.shutdown()


def test_a_frame_whose_caller_left_is_dropped_before_its_step_and_counted():
    log, gate, running = [], threading.Event(), Running()
    dropped = []
    m = SessionManager(
        max_sessions=2, max_concurrent=1, ttl_s=60, on_dropped=lambda: dropped.append(1)
    )
    busy = open_session(m, GatedPolicy(log, {1: gate}, running))
    other = open_session(m, GatedPolicy(log))
    first = m.submit(busy, img(1))
    assert running.entered.acquire(timeout=10)  # the only worker is taken
    gone = m.submit(other, img(2), alive=lambda: False)  # e.g. its deadline passed
    waiting = m.submit(busy, img(3), alive=lambda: True)
    gate.set()
    with pytest.raises(CallerGone, match="caller left before the step ran"):
        gone.wait(10)
    assert first.wait(10) == 1 and waiting.wait(10) == 3
    assert log == [1, 3] and dropped == [1] and other.steps == 0
    assert m.submit(other, img(4)).wait(10) == 4  # the session itself goes on
    m.shutdown()


def test_release_runs_once_when_a_session_ends_expires_or_the_server_stops():
    now = [0.0]
    released = []
    m = SessionManager(max_sessions=3, max_concurrent=1, ttl_s=10, clock=lambda: now[0])
    ended = open_session(m, GatedPolicy([]), release=lambda: released.append("ended"))
    open_session(m, GatedPolicy([]), release=lambda: released.append("expired"))
    m.close(ended.id, ended.secret)
    with pytest.raises(SessionNotFound):
        m.close(ended.id, ended.secret)
    now[0] = 11.0
    m.expire()
    open_session(m, GatedPolicy([]), release=lambda: released.append("shutdown"))
    m.shutdown()
    assert released == ["ended", "expired", "shutdown"]

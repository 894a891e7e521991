"""Per-robot sessions over one loaded policy: ordering, newest-frame-only, concurrency, expiry.

    submit(session, frame) ──> session.pending (a newer frame replaces it: Superseded)
                                   │  one drain task per session at a time, so its frames run
                                   ▼  in order and its policy is driven by one thread
                 worker pool of --max-concurrent threads ──> policy.step(frame) ──> Job done

A drain task runs ONE frame and then re-queues itself behind the other sessions' tasks, so a busy
session cannot starve the rest. A frame whose caller has gone (deadline passed, cancelled) is
dropped when its turn comes, before it costs a step. A session is found by its id AND its secret
(compared in constant time): a caller with the id alone gets the same SessionNotFound as for an
unknown id. Knows nothing of gRPC: the server maps these errors to statuses.
"""

from __future__ import annotations

import hmac
import re
import secrets
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

SESSION_ID = re.compile(r"[A-Za-z0-9_-]{8,64}")


class SessionError(Exception):
    """A request the session table refuses; the server maps each subclass to a gRPC status."""


class SessionNotFound(SessionError):
    """An id that was never issued here, has ended, or expired."""


class SessionExists(SessionError):
    """A client-proposed id already in use."""


class TooManySessions(SessionError):
    """--max-sessions sessions are open."""


class Superseded(SessionError):
    """A queued frame replaced by a newer one of the same session before its step ran."""


class SessionClosed(SessionError):
    """The session ended (EndEpisode or expiry) while the frame waited."""


class CallerGone(SessionError):
    """The frame's caller left (deadline passed, cancelled, disconnected) before its step ran."""


@dataclass(eq=False)
class Job:
    """One submitted frame; ``wait`` blocks for the step's output or raises its error."""

    image: np.ndarray
    frame_id: int = 0
    alive: Callable[[], bool] | None = None  # False once nobody waits for the output
    submitted: float = field(default_factory=time.perf_counter)
    started: float | None = None
    output: Any = None
    error: BaseException | None = None
    step_index: int = 0
    _done: threading.Event = field(default_factory=threading.Event)

    def finish(self, output: Any = None, error: BaseException | None = None) -> None:
        self.output, self.error = output, error
        self._done.set()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout: float | None = None) -> Any:
        """The StepOutput. Raises TimeoutError if not done in ``timeout`` s, else the step's
        error (Superseded, SessionClosed, a PolicyFault, ...)."""
        if not self._done.wait(timeout):
            raise TimeoutError("the step did not finish in time")
        if self.error is not None:
            raise self.error
        return self.output

    @property
    def queue_ms(self) -> float:
        return ((self.started or self.submitted) - self.submitted) * 1000.0


@dataclass(eq=False)
class Session:
    id: str
    policy: Any  # an OnnxPolicy fork: its own memory, vision cache and KV
    instruction: str
    executor: Any  # memvln_edge.executor.Executor
    pyramid: Any
    last_used: float
    secret: str = field(default="", repr=False)  # the capability StartEpisode hands out
    release: Callable[[], None] | None = None  # frees what the server reserved for it, once
    budget: Any = None  # its rate limit (ratelimit.SessionBudget), None: unlimited
    steps: int = 0
    stream: Any = None  # the call of the StepStream bound to it (server-side context)
    pending: Job | None = None
    scheduled: bool = False  # a drain task is queued or running
    closed: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)


class SessionManager:
    """The table of sessions. Thread-safe. ``clock`` (monotonic seconds) is injectable so expiry
    is tested without sleeping; ``on_change(n)`` is told the session count after each change."""

    def __init__(
        self,
        max_sessions: int,
        max_concurrent: int,
        ttl_s: float,
        clock: Callable[[], float] = time.monotonic,
        on_change: Callable[[int], None] | None = None,
        on_superseded: Callable[[], None] | None = None,
        on_dropped: Callable[[], None] | None = None,
    ) -> None:
        self.max_sessions, self.max_concurrent, self.ttl_s = max_sessions, max_concurrent, ttl_s
        self.clock = clock
        self._sessions: dict[str, Session] = {}
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(max_concurrent, thread_name_prefix="memvln-step")
        self._on_change = on_change or (lambda n: None)
        self._on_superseded = on_superseded or (lambda: None)
        self._on_dropped = on_dropped or (lambda: None)
        self._reaper: threading.Thread | None = None
        self._stopping = threading.Event()

    def __len__(self) -> int:
        with self._lock:
            return len(self._sessions)

    # -- table -----------------------------------------------------------------------------
    def open(
        self,
        make: Callable[[], tuple[Any, Any, Any, Callable[[], None] | None]],
        instruction: str,
        session_id: str = "",
    ) -> Session:
        """A new session whose (policy, executor, pyramid, release) ``make()`` builds (called
        only when there is room; it may raise, and then has released what it took). ``release``
        (or None) is called once when the session ends or expires. Raises TooManySessions,
        SessionExists, ValueError (a malformed proposed id)."""
        if session_id and not SESSION_ID.fullmatch(session_id):
            raise ValueError(
                f"session id {session_id[:80]!r} is not valid; expected 8-64 characters of "
                "A-Z a-z 0-9 _ -"
            )
        self.expire()
        with self._lock:
            if session_id in self._sessions:
                raise SessionExists(f"session {session_id} already exists on this server")
            if len(self._sessions) >= self.max_sessions:
                raise TooManySessions(
                    f"{len(self._sessions)} sessions are open, this server's --max-sessions; "
                    "expected EndEpisode of another session, or an idle one to expire after "
                    f"--session-ttl {self.ttl_s:g} s"
                )
            sid = session_id or secrets.token_hex(16)
            # Reserve the slot before the (possibly slow) build, so two racing opens cannot
            # both pass the limit.
            placeholder = Session(
                sid, None, instruction, None, None, 0.0, secret=secrets.token_urlsafe(24)
            )
            self._sessions[sid] = placeholder
        try:
            policy, executor, pyramid, release = make()
        except BaseException:
            with self._lock:
                self._sessions.pop(sid, None)
            raise
        with self._lock:
            placeholder.policy, placeholder.executor, placeholder.pyramid = (
                policy,
                executor,
                pyramid,
            )
            placeholder.release = release
            placeholder.last_used = self.clock()
            n = len(self._sessions)
        self._on_change(n)
        return placeholder

    def get(self, session_id: str, secret: str) -> Session:
        """The live session ``session_id`` if ``secret`` is its secret. Raises SessionNotFound
        (unknown, ended, expired, or the wrong secret: one message for all, so a caller without
        the secret learns nothing)."""
        self.expire()
        with self._lock:
            s = self._sessions.get(session_id)
        # compare_digest takes ASCII str only; a non-ASCII guess is simply wrong.
        given = secret.encode("utf-8", "replace")
        if s is None or s.policy is None or not hmac.compare_digest(given, s.secret.encode()):
            raise SessionNotFound(
                f"session {session_id[:80]!r} is not open on this server for this caller "
                f"(never started here, ended, expired after --session-ttl {self.ttl_s:g} s idle, "
                "its server restarted, or not its session_secret); expected the id and "
                "session_secret from StartEpisode"
            )
        return s

    def close(self, session_id: str, secret: str) -> Session:
        """Ends a session: its queued frame fails with SessionClosed, its memory is dropped.
        Raises SessionNotFound."""
        s = self.get(session_id, secret)
        self._drop([s], "ended")
        return s

    def expire(self) -> list[str]:
        """Drops sessions idle (no step running or queued) for longer than the TTL."""
        now = self.clock()
        with self._lock:
            idle = [
                s
                for s in self._sessions.values()
                if s.policy is not None and not s.scheduled and now - s.last_used > self.ttl_s
            ]
        if idle:
            self._drop(idle, f"expired after {self.ttl_s:g} s idle")
        return [s.id for s in idle]

    def _drop(self, sessions: list[Session], why: str) -> None:
        for s in sessions:
            with s.lock:
                s.closed = True
                job, s.pending = s.pending, None
            if job is not None:
                job.finish(error=SessionClosed(f"session {s.id} {why} before this frame ran"))
        with self._lock:
            for s in sessions:
                if self._sessions.get(s.id) is s:
                    del self._sessions[s.id]
            n = len(self._sessions)
        for s in sessions:
            # The session object may live on in a handler's frame; its memory must not.
            s.policy = None
            release, s.release = s.release, None
            if release is not None:
                release()
        self._on_change(n)

    # -- frames ----------------------------------------------------------------------------
    def submit(
        self,
        session: Session,
        image: np.ndarray,
        frame_id: int = 0,
        alive: Callable[[], bool] | None = None,
    ) -> Job:
        """Queue ``image`` for ``session``; a frame still queued for it is Superseded. When its
        turn comes, a job whose ``alive()`` is False fails with CallerGone without a step."""
        job = Job(image, frame_id, alive)
        with session.lock:
            if session.closed:
                raise SessionNotFound(f"session {session.id} has ended")
            old, session.pending = session.pending, job
            session.last_used = self.clock()
            start = not session.scheduled
            session.scheduled = True
        if old is not None:
            self._on_superseded()
            old.finish(
                error=Superseded(
                    f"frame {old.frame_id} of session {session.id} was replaced by frame "
                    f"{frame_id} before its step ran (newest frame only)"
                )
            )
        if start:
            self._pool.submit(self._drain, session)
        return job

    def _drain(self, session: Session) -> None:
        with session.lock:
            job, session.pending = session.pending, None
            policy = session.policy
            if job is None or policy is None:
                session.scheduled = False
                return
        job.started = time.perf_counter()
        if job.alive is not None and not _alive(job.alive):
            self._on_dropped()
            job.finish(
                error=CallerGone(
                    f"frame {job.frame_id} of session {session.id}: its caller left before "
                    "the step ran"
                )
            )
        else:
            try:
                job.step_index = session.steps
                output = policy.step(job.image)
                session.steps += 1
                job.finish(output)
            except BaseException as exc:  # noqa: BLE001 - handed to the waiting call
                job.finish(error=exc)
        with session.lock:
            session.last_used = self.clock()
            again = session.pending is not None and not session.closed
            session.scheduled = again
        if again:
            self._pool.submit(self._drain, session)

    # -- lifetime --------------------------------------------------------------------------
    def start_reaper(self, period_s: float | None = None) -> None:
        """A daemon thread that expires idle sessions every ``period_s`` (default TTL/4, at
        most 5 s), so an idle server frees memory without waiting for the next call."""
        period = period_s or min(max(self.ttl_s / 4, 0.05), 5.0)

        def loop() -> None:
            while not self._stopping.wait(period):
                self.expire()

        self._reaper = threading.Thread(target=loop, name="memvln-reaper", daemon=True)
        self._reaper.start()

    def shutdown(self) -> None:
        self._stopping.set()
        with self._lock:
            sessions = list(self._sessions.values())
        self._drop(sessions, "closed by server shutdown")
        self._pool.shutdown(wait=False, cancel_futures=True)


def _alive(check: Callable[[], bool]) -> bool:
    try:
        return bool(check())
    except Exception:  # noqa: BLE001 - a context that cannot say is one nobody waits on
        return False

"""The robot side of `memvln-edge run --server HOST:PORT`: a policy whose steps run on a server.

    ControlLoop (unchanged safety rules) ──> RemotePolicy.step(frame)
        frame k+1 goes out as soon as record k is emitted: the robot is still carrying out
        action k (a velocity held for its duration, a low-level step) while it is in flight
        ──> reply within the deadline: record k+1 (capture, reply and network times)
        ──> no reply in time / server gone: PolicyFault -> the loop emits STOP first; with
            --on-fault retry the next step reconnects with backoff (and starts a new episode
            if the server no longer holds the session: its memory is gone)

Statuses: INVALID_ARGUMENT is this frame's fault (MemVLNError: the loop's bad_frame), INTERNAL the
policy's (PolicyFault), anything else the server refusing or unreachable (ServerError, naming the
status; UNAUTHENTICATED names the token). Every one of them is STOP first. A rate limit's
RESOURCE_EXHAUSTED (it carries grpc-retry-pushback-ms) is RateLimited: the channel and the session
are fine, so nothing reconnects; the next step waits out the rest of the hint when that is short
(under half the deadline: the robot is stopped already), else faults again without sending.
Info and StartEpisode, before the robot moves, wait out hints up to FIRST_STEP_TIMEOUT_S. The session's secret
(from StartEpisode) goes with every call in the request body and appears in no record or sink.

The same records and sinks as a local run, plus: session, frame_id, capture_time (camera, this
clock), sent_time, reply_time (this clock), server_receive_time, server_reply_time (the server's
clock) and network_ms = round trip - time inside the server (each difference on one clock).
"""

from __future__ import annotations

import contextlib
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from typing import IO, Any

import numpy as np

from memvln_edge.errors import MemVLNError
from memvln_edge.executor import ExecutorConfig
from memvln_edge.policy import PolicyFault, StepOutput
from memvln_edge.policy_spec import RemoteSpec, parse_target
from memvln_edge.runtime.loop import ControlLoop
from memvln_edge.serve.credentials import read_pem, read_token
from memvln_edge.sources.base import backoff_delays

FIRST_STEP_TIMEOUT_S = 10.0  # the first step may warm a cold server's sessions


class ServerError(Exception):
    """The server refused a call or could not be reached (any status but INVALID_ARGUMENT and
    INTERNAL): not a policy fault, and still a STOP."""


class RateLimited(ServerError):
    """The server's rate limit refused the call; ``retry_s`` is its hint."""

    def __init__(self, text: str, retry_s: float) -> None:
        super().__init__(text)
        self.retry_s = retry_s


MAX_PUSHBACK_S = 60.0  # a hint beyond this is not believed


def pushback_s(exc: Any) -> float | None:
    """The retry hint of a rate limit's RESOURCE_EXHAUSTED (grpc-retry-pushback-ms), in s;
    None for any other failure."""
    try:
        if exc.code().name != "RESOURCE_EXHAUSTED":
            return None
        trailing = exc.trailing_metadata() or ()
    except Exception:  # noqa: BLE001 - not a call's error
        return None
    for key, value in trailing:
        if key == "grpc-retry-pushback-ms":
            try:
                ms = int(value)
            except (TypeError, ValueError):
                return None
            return min(max(ms, 0) / 1000.0, MAX_PUSHBACK_S)
    return None


@dataclass
class RemoteStepOutput(StepOutput):
    session_id: str = ""
    frame_id: int = 0
    capture_time: float | None = None
    sent_time: float = 0.0
    reply_time: float = 0.0
    server_receive_time: float = 0.0
    server_reply_time: float = 0.0
    network_ms: float = 0.0

    def timing(self) -> dict[str, Any]:
        return {
            "session": self.session_id,
            "frame_id": self.frame_id,
            "capture_time": self.capture_time,
            "sent_time": self.sent_time,
            "reply_time": self.reply_time,
            "server_receive_time": self.server_receive_time,
            "server_reply_time": self.server_reply_time,
            "network_ms": self.network_ms,
        }


class RemotePolicy:
    """A Policy (reset/step) over a `memvln-edge serve`. One episode at a time; ``close()``
    ends it on the server. ``control_loop`` is the loop `run` drives it with."""

    def __init__(
        self,
        target: str,
        token: str | None = None,
        ca: bytes | None = None,
        deadline_ms: float = 2000.0,
        executor: ExecutorConfig | None = None,
        pyramid: Any = None,  # a profile's PyramidOverride, sent with StartEpisode
        frame_format: str = "raw",
        log: IO[str] | None = None,
        reconnect_attempts: int = 5,
        delays: Iterator[float] | None = None,
        sleep: Any = time.sleep,
        clock: Any = time.monotonic,
    ) -> None:
        self.target = parse_target(target)
        self.token, self.ca = token, ca
        self.deadline_s = deadline_ms / 1000.0
        self.executor = executor or ExecutorConfig()
        self.pyramid_override = pyramid
        self.frame_format = frame_format
        self.log = log or sys.stderr
        self.reconnect_attempts = reconnect_attempts
        self._delays = delays
        self._sleep = sleep
        self._clock = clock
        self._not_before = 0.0  # a rate limit's hint: no Step is sent before this (clock)
        self.name = f"remote {self.target}"
        self.session_id: str | None = None
        self._secret = ""  # the session's capability: never logged, never in a record
        self.instruction: str | None = None
        self.capture_time: float | None = None  # set by RemoteLoop before each step
        self._channel = None
        self._stub = None
        self._info = None
        self._broken = False  # the last call failed: reconnect before the next
        self._lost = False  # the server no longer holds the session
        self._frame_id = 0
        self._steps = 0
        self.control_loop = RemoteLoop

    # -- connection --------------------------------------------------------------------------
    def _connect(self) -> None:
        import grpc

        from memvln_edge.serve import memvln_pb2_grpc as pb_grpc

        if self._channel is not None:
            self._channel.close()
        options = [("grpc.max_send_message_length", 64 * 1024 * 1024)]
        if self.ca is not None:
            creds = grpc.ssl_channel_credentials(root_certificates=self.ca)
            self._channel = grpc.secure_channel(self.target, creds, options=options)
        else:
            self._channel = grpc.insecure_channel(self.target, options=options)
        self._stub = pb_grpc.PolicyStub(self._channel)

    def _metadata(self, session_id: str | None) -> list[tuple[str, str]]:
        md = []
        if self.token is not None:
            md.append(("authorization", f"Bearer {self.token}"))
        if session_id:
            md.append(("x-session-id", session_id))
        return md

    def _call(self, method: str, request: Any, timeout: float, session_id: str | None = None):
        if self._stub is None:
            self._connect()
        return getattr(self._stub, method)(
            request, timeout=timeout, metadata=self._metadata(session_id)
        )

    def _call_waiting(self, method: str, request: Any, session_id: str | None = None):
        """``_call`` for the calls before the robot moves (Info, StartEpisode): a rate limit's
        hint is waited out and the call sent again, up to FIRST_STEP_TIMEOUT_S in all."""
        import grpc

        waited = 0.0
        while True:
            try:
                return self._call(method, request, FIRST_STEP_TIMEOUT_S, session_id)
            except grpc.RpcError as exc:
                wait = pushback_s(exc)
                if wait is None or waited + wait > FIRST_STEP_TIMEOUT_S:
                    raise
                print(
                    f"memvln-edge: {self.name}: {method} rate-limited; retrying in "
                    f"{wait * 1000:.0f} ms",
                    file=self.log,
                    flush=True,
                )
                self._sleep(wait)
                waited += wait

    def _describe(self, exc: Any) -> str:
        code = exc.code()
        detail = (exc.details() or "").strip().splitlines()
        detail = detail[0][:300] if detail else ""
        text = f"server {self.target}: {code.name}: {detail}"
        if code.name == "UNAUTHENTICATED":
            text += (
                "; the server refused this robot's token: expected --token-file to hold the "
                "token of the server's --token-file"
            )
        return text

    def _failure(self, exc: Any, what: str = "") -> Exception:
        """The exception for a failed call: MemVLNError (INVALID_ARGUMENT: this request),
        PolicyFault (INTERNAL: the policy), ServerError (any other status)."""
        name = exc.code().name
        text = (what + ": " if what else "") + self._describe(exc)
        if name == "INVALID_ARGUMENT":
            return MemVLNError(text)
        if name == "INTERNAL":
            return PolicyFault(text)
        wait = pushback_s(exc)
        if wait is not None:
            return RateLimited(text, wait)
        return ServerError(text)

    @property
    def info(self) -> Any:
        """The server's InfoReply. Raises MemVLNError when the server cannot be reached."""
        import grpc

        if self._info is None:
            try:
                self._info = self._call_waiting("Info", _pb().InfoRequest())
            except grpc.RpcError as exc:
                detail = self._describe(exc)
                if exc.code().name != "UNAUTHENTICATED":
                    detail += "; expected a memvln-edge serve listening there"
                raise MemVLNError(detail) from None
        return self._info

    @property
    def pyramid(self) -> Any:
        from memvln_edge.spec import PyramidConfig

        p = self.info.pyramid
        o = self.pyramid_override
        return PyramidConfig(
            counts=tuple((o and o.counts) or p.counts),
            resolutions=tuple((o and o.resolutions) or p.resolutions),
            variant=(o and o.variant) or p.variant,
        )

    # -- episode -----------------------------------------------------------------------------
    def _start(self, instruction: str) -> None:
        import grpc

        pb = _pb()
        request = pb.StartEpisodeRequest(
            instruction=instruction,
            # Proposed by the client so that a load balancer hashing x-session-id sends this
            # very call to the server that will hold the session.
            session_id=uuid.uuid4().hex,
            executor=pb.ExecutorSettings(
                mode=self.executor.mode,
                max_linear=self.executor.max_linear,
                max_angular=self.executor.max_angular,
            ),
        )
        o = self.pyramid_override
        if o is not None:
            request.pyramid.CopyFrom(
                pb.Pyramid(
                    counts=list(o.counts or ()),
                    resolutions=list(o.resolutions or ()),
                    variant=o.variant or "",
                )
            )
        try:
            reply = self._call_waiting("StartEpisode", request, session_id=request.session_id)
        except grpc.RpcError as exc:
            raise self._failure(exc, "StartEpisode") from None
        self.session_id, self._lost, self._steps = reply.session_id, False, 0
        self._secret = reply.session_secret

    def reset(self, instruction: str) -> None:
        """A new episode on the server. Raises MemVLNError for a bad instruction or an
        unreachable server (nothing was sent to the robot yet), PolicyFault otherwise."""
        self.info  # noqa: B018 - reachable, with the right token, or one clear line
        self.close()
        self.instruction = instruction
        self._start(instruction)

    def close(self) -> None:
        """Ends the episode on the server (best effort: an expired one is gone already)."""
        import grpc

        if self.session_id is None or self._lost:
            return
        with contextlib.suppress(grpc.RpcError):
            self._call(
                "EndEpisode",
                _pb().EndEpisodeRequest(session_id=self.session_id, session_secret=self._secret),
                self.deadline_s,
                self.session_id,
            )
        self.session_id, self._secret = None, ""

    def _recover(self) -> None:
        """After a failed call: reconnect with backoff, and start a new episode if the server
        no longer holds ours. Raises PolicyFault when the server stays unreachable."""
        import grpc

        delays = self._delays or backoff_delays()
        last = "no attempt"
        for _ in range(self.reconnect_attempts):
            self._connect()
            try:
                self._call("Info", _pb().InfoRequest(), self.deadline_s)
                break
            except grpc.RpcError as exc:
                last = self._describe(exc)
                self._sleep(next(delays))
        else:
            raise ServerError(f"reconnect failed {self.reconnect_attempts} times ({last})")
        print(f"memvln-edge: {self.name} reconnected", file=self.log, flush=True)
        if self._lost:
            old = self.session_id
            self._start(self.instruction or "")
            print(
                f"memvln-edge: session {old} was lost on the server; new episode "
                f"{self.session_id} (its memory starts empty)",
                file=self.log,
                flush=True,
            )
        self._broken = False

    # -- one decision ------------------------------------------------------------------------
    def step(self, frame: np.ndarray) -> RemoteStepOutput:
        import grpc

        from memvln_edge.serve.frames import encode_frame

        if self.session_id is None:
            raise RuntimeError("reset(instruction) must be called before step(frame)")
        if self._broken:
            self._recover()
        wait = self._not_before - self._clock()
        if wait > 0:
            if wait > self.deadline_s / 2:  # the robot is stopped (the refusal's STOP)
                raise RateLimited(
                    f"server {self.target}: rate-limited; not sent, the server's retry hint has "
                    f"{wait * 1000:.0f} ms to go",
                    wait,
                )
            self._sleep(wait)
        pb = _pb()
        self._frame_id += 1
        request = pb.StepRequest(
            session_id=self.session_id,
            session_secret=self._secret,
            capture_time=self.capture_time or 0.0,
            frame_id=self._frame_id,
            **encode_frame(frame, self.frame_format),
        )
        timeout = (
            max(self.deadline_s, FIRST_STEP_TIMEOUT_S) if self._steps == 0 else self.deadline_s
        )
        sent = time.time()
        t0 = time.perf_counter()
        try:
            reply = self._call("Step", request, timeout, self.session_id)
        except grpc.RpcError as exc:
            code = exc.code()
            if code == grpc.StatusCode.INVALID_ARGUMENT:  # this frame only: the loop says bad_frame
                raise self._failure(exc) from None
            failure = self._failure(exc)
            if isinstance(failure, RateLimited):  # channel and session fine: nothing to recover
                self._not_before = self._clock() + failure.retry_s
                raise failure from None
            self._broken = code != grpc.StatusCode.ABORTED
            self._lost = code == grpc.StatusCode.NOT_FOUND
            if code == grpc.StatusCode.DEADLINE_EXCEEDED:
                raise ServerError(
                    f"server {self.target}: no reply within {timeout * 1000:g} ms "
                    "(DEADLINE_EXCEEDED)"
                ) from None
            raise self._failure(exc) from None
        round_trip = (time.perf_counter() - t0) * 1000.0
        reply_time = time.time()
        self._steps += 1
        inside = (reply.server_reply_time - reply.server_receive_time) * 1000.0
        latency = dict(reply.latency_ms)
        network = max(round_trip - inside, 0.0)
        latency.update(round_trip=round_trip, network=network)
        out = RemoteStepOutput(
            action_id=int(reply.action_id),
            logits=np.asarray(reply.logits, dtype=np.float32),
            latency_ms=latency,
            tokens_recomputed=int(reply.tokens_recomputed),
            tokens_reused=int(reply.tokens_reused),
            session_id=reply.session_id,
            frame_id=int(reply.frame_id),
            capture_time=self.capture_time,
            sent_time=sent,
            reply_time=reply_time,
            server_receive_time=reply.server_receive_time,
            server_reply_time=reply.server_reply_time,
            network_ms=network,
        )
        out.tokens_rerotated = int(reply.tokens_rerotated)  # a field of newer StepOutputs
        return out


def _pb() -> Any:
    from memvln_edge.serve import memvln_pb2

    return memvln_pb2


class _Recording:
    """Wraps a source to keep the last Frame (its capture time); delegates everything else."""

    def __init__(self, source: Any) -> None:
        self._source = source
        self.last = None

    def read(self, timeout: float = 1.0) -> Any:
        self.last = self._source.read(timeout)
        return self.last

    def __getattr__(self, name: str) -> Any:
        return getattr(self._source, name)


def wall_time(monotonic_stamp: float) -> float:
    """A time.monotonic() stamp on the wall clock (records carry wall times)."""
    return time.time() - (time.monotonic() - monotonic_stamp)


class RemoteLoop(ControlLoop):
    """The control loop with the server's times in each record; ends the episode at the end."""

    def __init__(self, policy: RemotePolicy, source: Any, *args: Any, **kwargs: Any) -> None:
        super().__init__(policy, source, *args, **kwargs)
        self.source = _Recording(source)

    def _read(self) -> np.ndarray:
        self.policy.capture_time = None
        image = super()._read()
        if self.source.last is not None:
            self.policy.capture_time = wall_time(self.source.last.timestamp)
        return image

    def _record(self, action_id, command, latency, out=None, reason=None) -> dict:
        record = super()._record(action_id, command, latency, out, reason)
        if isinstance(out, RemoteStepOutput):
            record.update(out.timing())
        else:  # a STOP: which session and frame it stopped
            record.update(session=self.policy.session_id, capture_time=self.policy.capture_time)
        return record

    def run(self) -> Any:
        try:
            return super().run()
        finally:
            self.policy.close()


def remote_policy(spec: RemoteSpec, profile: Any) -> RemotePolicy:
    """The policy over ``spec.server`` (`run --server`, `ros2 --server`): its token and CA read
    now, its deadline (else the profile's), the profile's executor and pyramid.
    Raises SettingError (one line, naming the spec's fields) for unreadable credentials."""
    token = read_token(spec.token_file, "remote.token_file") if spec.token_file else None
    ca = read_pem(spec.server_ca, "remote.server_ca") if spec.server_ca else None
    return RemotePolicy(
        spec.server,
        token=token,
        ca=ca,
        deadline_ms=profile.deadline_ms if spec.deadline_ms is None else spec.deadline_ms,
        executor=profile.executor,
        pyramid=profile.pyramid,
        frame_format=spec.frame_format,
    )

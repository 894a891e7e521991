"""The gRPC policy server: one loaded bundle, one session per robot (memvln.proto).

    StartEpisode ──> SessionManager.open ──> base.fork() (own memory, vision cache, KV)
    Step ──> decode + check frame ──> SessionManager.submit ──> wait ──> StepReply
    StepStream: a reader thread submits every frame as it arrives (a newer one replaces the
                queued one), the handler yields the replies in frame order

Every refusal is a precise status with a one-line message and touches only the calling session:
UNAUTHENTICATED (token), NOT_FOUND (session), INVALID_ARGUMENT (frame, instruction, settings),
RESOURCE_EXHAUSTED (--max-sessions; oversized messages are refused by gRPC itself), ABORTED (a
frame replaced by a newer one), INTERNAL (a policy fault: NaN logits, a provider error).
"""

from __future__ import annotations

import hmac
import json
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import grpc

from memvln_edge.actions import ACTIONS
from memvln_edge.errors import MemVLNError
from memvln_edge.executor import Executor, ExecutorConfig
from memvln_edge.factory import with_pyramid
from memvln_edge.policy import PolicyFault
from memvln_edge.serve import memvln_pb2 as pb
from memvln_edge.serve import memvln_pb2_grpc as pb_grpc
from memvln_edge.serve.frames import FrameRejected, decode_request
from memvln_edge.serve.metrics import ServeMetrics
from memvln_edge.serve.sessions import (
    SessionClosed,
    SessionExists,
    SessionManager,
    SessionNotFound,
    Superseded,
    TooManySessions,
)
from memvln_edge.spec import PyramidConfig

SERVICE_NAME = "memvln.v1.Policy"
SESSION_METADATA = "x-session-id"  # what a load balancer hashes on (docs/deployment.md)
MAX_PYRAMIDS = 4  # distinct pyramids at once (each a fork of the loaded sessions: a bound on state)


@dataclass(frozen=True)
class ServeConfig:
    """How the server listens and what it admits. Raises MemVLNError naming the bad option."""

    host: str = "127.0.0.1"
    port: int = 50051
    max_sessions: int = 16
    max_concurrent: int = 2
    session_ttl_s: float = 300.0
    max_pixels: int = 2048 * 2048
    max_message_bytes: int = 16 * 1024 * 1024
    token: str | None = None
    tls: tuple[bytes, bytes] | None = None  # (certificate chain, private key), PEM

    def __post_init__(self) -> None:
        for name in ("max_sessions", "max_concurrent", "max_pixels", "max_message_bytes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise MemVLNError(
                    f"--{name.replace('_', '-')} {value!r} is not valid; expected a positive integer"
                )
        if not (0 <= self.port <= 65535):
            raise MemVLNError(f"--port {self.port} is not valid; expected 0..65535 (0 = any free)")
        if not (self.session_ttl_s > 0 and self.session_ttl_s < float("inf")):
            raise MemVLNError(
                f"--session-ttl {self.session_ttl_s} is not valid; expected a positive number of s"
            )


# -- authentication --------------------------------------------------------------------------
class TokenInterceptor(grpc.ServerInterceptor):
    """Every call (health included) must carry ``authorization: Bearer <token>``."""

    def __init__(self, token: str, on_refuse: Any = None) -> None:
        self._expected = f"Bearer {token}".encode()
        self._on_refuse = on_refuse or (lambda: None)

    def intercept_service(self, continuation, details):
        metadata = dict(details.invocation_metadata or ())
        got = metadata.get("authorization", "")
        if hmac.compare_digest(str(got).encode(), self._expected):
            return continuation(details)
        self._on_refuse()
        why = "wrong bearer token" if got else "no bearer token"
        message = f"{why}; expected metadata 'authorization: Bearer <the server's --token-file>'"
        handler = continuation(details)
        if handler is None:
            return None
        return _refusing(handler, grpc.StatusCode.UNAUTHENTICATED, message)


def _refusing(handler: Any, code: grpc.StatusCode, message: str) -> Any:
    def unary(request, context):
        context.abort(code, message)

    def streaming(request, context):
        context.abort(code, message)
        yield  # pragma: no cover - abort raises

    make = {
        (False, False): grpc.unary_unary_rpc_method_handler,
        (True, False): grpc.stream_unary_rpc_method_handler,
        (False, True): grpc.unary_stream_rpc_method_handler,
        (True, True): grpc.stream_stream_rpc_method_handler,
    }[(handler.request_streaming, handler.response_streaming)]
    return make(
        streaming if handler.response_streaming else unary,
        request_deserializer=handler.request_deserializer,
        response_serializer=handler.response_serializer,
    )


# -- the service -----------------------------------------------------------------------------
def _pyramid_message(p: Any) -> pb.Pyramid:
    return pb.Pyramid(counts=list(p.counts), resolutions=list(p.resolutions), variant=p.variant)


class PolicyService(pb_grpc.PolicyServicer):
    """``policy`` is the loaded base policy (OnnxPolicy: ``fork()``, ``pyramid``, ``name``);
    ``executor`` the profile's ExecutorConfig, the default of every session."""

    def __init__(
        self,
        policy: Any,
        config: ServeConfig,
        executor: ExecutorConfig | None = None,
        metrics: ServeMetrics | None = None,
        bundle_name: str = "",
    ) -> None:
        self.base = policy
        self.config = config
        self.executor = executor or ExecutorConfig()
        self.metrics = metrics or ServeMetrics()
        self.bundle_name = bundle_name
        self._bases = {json.dumps(policy.pyramid.as_dict()): policy}
        self._bases_lock = threading.Lock()
        self._reset_lock = threading.Lock()
        self.sessions = SessionManager(
            config.max_sessions,
            config.max_concurrent,
            config.session_ttl_s,
            on_change=self.metrics.sessions.set,
            on_superseded=self.metrics.superseded.inc,
        )

    # -- helpers -----------------------------------------------------------------------------
    def _abort(self, context: Any, code: grpc.StatusCode, message: str) -> None:
        self.metrics.fault(code)
        context.abort(code, message)

    def _base_for(self, request_pyramid: Any) -> Any:
        """The loaded policy for a session's pyramid: the server's, or one loaded for it
        (sessions asking the same pyramid share it). Raises MemVLNError, TooManySessions."""
        base = self.base
        if not request_pyramid.ListFields():
            return base
        p = request_pyramid
        for name in ("counts", "resolutions"):
            if len(getattr(p, name)) not in (0, 3):
                raise MemVLNError(
                    f"pyramid.{name} {list(getattr(p, name))} is not valid; expected 3 values "
                    "(immediate, short-term, long-term) or none"
                )
        merged = PyramidConfig(
            counts=tuple(p.counts) or base.pyramid.counts,
            resolutions=tuple(p.resolutions) or base.pyramid.resolutions,
            variant=p.variant or base.pyramid.variant,
            long_term_sampling=base.pyramid.long_term_sampling,
        ).validate("pyramid", multiple=base.bundle.geometry.factor)
        key = json.dumps(merged.as_dict())
        with self._bases_lock:
            if key in self._bases:
                return self._bases[key]
            if len(self._bases) >= MAX_PYRAMIDS:
                raise TooManySessions(
                    f"{len(self._bases)} pyramids are loaded (at most {MAX_PYRAMIDS}); expected "
                    "one of theirs, or the server's own (leave pyramid unset)"
                )
            variant = with_pyramid(base, merged)
            self._bases[key] = variant
            return variant

    def _executor_for(self, settings: Any) -> ExecutorConfig:
        d = self.executor
        return ExecutorConfig(
            mode=settings.mode or d.mode,
            max_linear=settings.max_linear or d.max_linear,
            max_angular=settings.max_angular or d.max_angular,
        )

    def _session(self, session_id: str, context: Any) -> Any:
        try:
            return self.sessions.get(session_id)
        except SessionNotFound as exc:
            self._abort(context, grpc.StatusCode.NOT_FOUND, str(exc))

    # -- RPCs --------------------------------------------------------------------------------
    def Info(self, request, context):  # noqa: N802 - gRPC's method names
        return pb.InfoReply(
            policy=self.base.name,
            bundle=self.bundle_name,
            pyramid=_pyramid_message(self.base.pyramid),
            executor_mode=self.executor.mode,
            max_pixels=self.config.max_pixels,
            max_sessions=self.config.max_sessions,
            sessions=len(self.sessions),
            session_ttl_s=self.config.session_ttl_s,
        )

    def StartEpisode(self, request, context):  # noqa: N802
        from memvln_edge.assembler import check_instruction

        def make() -> tuple[Any, Any, Any]:
            check_instruction(request.instruction, "instruction")
            base = self._base_for(request.pyramid)
            executor = Executor(self._executor_for(request.executor))
            policy = base.fork()
            with self._reset_lock:  # the shared tokenizer, once per episode
                policy.reset(request.instruction)
            return policy, executor, policy.pyramid

        try:
            s = self.sessions.open(make, request.instruction, request.session_id)
        except TooManySessions as exc:
            self._abort(context, grpc.StatusCode.RESOURCE_EXHAUSTED, str(exc))
        except SessionExists as exc:
            self._abort(context, grpc.StatusCode.ALREADY_EXISTS, str(exc))
        except (MemVLNError, ValueError) as exc:
            self._abort(context, grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        return pb.StartEpisodeReply(
            session_id=s.id,
            pyramid=_pyramid_message(s.pyramid),
            executor_mode=s.executor.config.mode,
            session_ttl_s=self.config.session_ttl_s,
        )

    def EndEpisode(self, request, context):  # noqa: N802
        try:
            s = self.sessions.close(request.session_id)
        except SessionNotFound as exc:
            self._abort(context, grpc.StatusCode.NOT_FOUND, str(exc))
        return pb.EndEpisodeReply(steps=s.steps)

    def _submit(self, request, context) -> tuple[Any, Any, float, float]:
        """Decode, check and queue one frame: (session, job, receive time, decode ms)."""
        received = time.time()
        s = self._session(request.session_id, context)
        t0 = time.perf_counter()
        try:
            image = decode_request(request, self.config.max_pixels)
        except FrameRejected as exc:
            self._abort(context, grpc.StatusCode.INVALID_ARGUMENT, f"session {s.id}: {exc}")
        decode_ms = (time.perf_counter() - t0) * 1000.0
        try:
            job = self.sessions.submit(s, image, request.frame_id)
        except SessionNotFound as exc:
            self._abort(context, grpc.StatusCode.NOT_FOUND, str(exc))
        return s, job, received, decode_ms

    def _reply(self, request, s, job, received: float, decode_ms: float) -> pb.StepReply:
        out = job.output
        latency = {f"policy_{k}" if k == "total" else k: v for k, v in out.latency_ms.items()}
        latency.update(decode=decode_ms, queue=job.queue_ms)
        command = s.executor(out.action_id)
        reply = pb.StepReply(
            session_id=s.id,
            frame_id=request.frame_id,
            capture_time=request.capture_time,
            action_id=out.action_id,
            action=ACTIONS[out.action_id].name,
            logits=[float(x) for x in out.logits],
            tokens_recomputed=out.tokens_recomputed,
            tokens_reused=out.tokens_reused,
            tokens_rerotated=getattr(out, "tokens_rerotated", 0),
            server_receive_time=received,
            step=job.step_index,
        )
        if "low_level" in command:
            reply.low_level.extend(command["low_level"])
        else:
            reply.velocity.CopyFrom(pb.Velocity(**command["velocity"]))
        latency["server"] = (time.time() - received) * 1000.0
        reply.latency_ms.update(latency)
        self.metrics.observe_step(latency)
        reply.server_reply_time = time.time()
        return reply

    def _wait(self, job, s, context) -> None:
        """Blocks until the job is done; a step error becomes this call's status."""
        try:
            job.wait(_remaining(context))
        except TimeoutError:
            self._abort(context, grpc.StatusCode.DEADLINE_EXCEEDED, f"session {s.id}: step late")
        except Superseded as exc:
            self._abort(context, grpc.StatusCode.ABORTED, str(exc))
        except (SessionClosed, SessionNotFound) as exc:
            self._abort(context, grpc.StatusCode.NOT_FOUND, str(exc))
        except MemVLNError as exc:
            self._abort(context, grpc.StatusCode.INVALID_ARGUMENT, f"session {s.id}: {exc}")
        except PolicyFault as exc:
            self._abort(context, grpc.StatusCode.INTERNAL, f"session {s.id}: policy fault: {exc}")
        except Exception as exc:  # a provider error: this session's step, nobody else's
            self._abort(
                context,
                grpc.StatusCode.INTERNAL,
                f"session {s.id}: policy fault: {type(exc).__name__}: {str(exc)[:200]}",
            )

    def Step(self, request, context):  # noqa: N802
        s, job, received, decode_ms = self._submit(request, context)
        self._wait(job, s, context)
        return self._reply(request, s, job, received, decode_ms)

    def StepStream(self, request_iterator, context):  # noqa: N802
        pending: queue.Queue = queue.Queue()
        failure: list[tuple[grpc.StatusCode, str]] = []

        def read() -> None:
            try:
                for request in request_iterator:
                    pending.put((request, *self._submit(request, _Collect(failure))))
            except _Refused:
                pass
            except Exception:  # the client went away: nothing left to answer
                pass
            pending.put(None)

        threading.Thread(target=read, name="memvln-stream", daemon=True).start()
        while True:
            item = pending.get()
            if item is None:
                if failure:
                    self._abort(context, *failure[0])
                return
            request, s, job, received, decode_ms = item
            try:
                job.wait(_remaining(context))
            except Superseded:
                yield pb.StepReply(
                    session_id=s.id,
                    frame_id=request.frame_id,
                    capture_time=request.capture_time,
                    superseded=True,
                    server_receive_time=received,
                    server_reply_time=time.time(),
                )
                continue
            except Exception:
                self._wait(job, s, context)  # the same statuses as the unary Step
            yield self._reply(request, s, job, received, decode_ms)


def _remaining(context: Any) -> float | None:
    """Seconds to the call's deadline; None without one (gRPC reports a huge number then,
    which Event.wait cannot take)."""
    left = context.time_remaining()
    return None if left is None or left > 1e6 else max(left, 0.0)


class _Refused(Exception):
    pass


class _Collect:
    """A stand-in context for the stream's reader thread: an abort is recorded and ends the
    read; the handler then ends the stream with that status."""

    def __init__(self, failure: list) -> None:
        self.failure = failure

    def abort(self, code: grpc.StatusCode, message: str) -> None:
        self.failure.append((code, message))
        raise _Refused


# -- the server ------------------------------------------------------------------------------
class PolicyServer:
    """A started gRPC server with the policy and health services; ``port`` is the bound one."""

    def __init__(
        self,
        policy: Any,
        config: ServeConfig,
        executor: ExecutorConfig | None = None,
        bundle_name: str = "",
    ) -> None:
        from grpc_health.v1 import health, health_pb2, health_pb2_grpc

        self.config = config
        self.metrics = ServeMetrics()
        self.service = PolicyService(policy, config, executor, self.metrics, bundle_name)
        interceptors = []
        if config.token is not None:
            interceptors.append(
                TokenInterceptor(
                    config.token,
                    lambda: self.metrics.fault(grpc.StatusCode.UNAUTHENTICATED),
                )
            )
        options = [
            ("grpc.max_receive_message_length", config.max_message_bytes),
            ("grpc.max_send_message_length", config.max_message_bytes),
            ("grpc.so_reuseport", 0),  # a second server on the same port must fail, not share
        ]
        # Handlers block while their step runs; a stream holds one for its lifetime.
        workers = 2 * config.max_sessions + config.max_concurrent + 4
        self._server = grpc.server(
            ThreadPoolExecutor(workers, thread_name_prefix="memvln-rpc"),
            interceptors=interceptors,
            options=options,
        )
        pb_grpc.add_PolicyServicer_to_server(self.service, self._server)
        self.health = health.HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self._server)
        self._serving = health_pb2.HealthCheckResponse.SERVING
        self._not_serving = health_pb2.HealthCheckResponse.NOT_SERVING
        address = f"{_bracket(config.host)}:{config.port}"
        if config.tls is not None:
            cert, key = config.tls
            creds = grpc.ssl_server_credentials([(key, cert)])
            self.port = self._server.add_secure_port(address, creds)
        else:
            self.port = self._server.add_insecure_port(address)
        if self.port == 0:
            raise MemVLNError(
                f"--host {config.host} --port {config.port}: cannot bind (in use, or not an "
                "address of this host); expected a free port on a local address"
            )

    def start(self) -> PolicyServer:
        self._server.start()
        self.service.sessions.start_reaper()
        for name in ("", SERVICE_NAME):
            self.health.set(name, self._serving)
        return self

    def stop(self, grace: float | None = 1.0) -> None:
        for name in ("", SERVICE_NAME):
            self.health.set(name, self._not_serving)
        self._server.stop(grace).wait()
        self.service.sessions.shutdown()

    def wait(self) -> None:
        self._server.wait_for_termination()


def _bracket(host: str) -> str:
    return f"[{host}]" if ":" in host and not host.startswith("[") else host

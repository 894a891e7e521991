"""The gRPC policy server: one loaded bundle, one session per robot (memvln.proto).

    StartEpisode ──> limits (pyramid, instruction, memory plan) ──> SessionManager.open
                     ──> base.fork() (own memory, vision cache, KV) ──> id + session_secret
    Step ──> id + secret ──> decode + check frame ──> SessionManager.submit ──> wait ──> StepReply
    StepStream: one of --max-streams slots, bound to the session of its first frame; a reader
                thread submits every frame as it arrives (a newer one replaces the queued one),
                the handler yields the replies in frame order and ends a stream idle for
                --stream-idle-s. Its handler thread comes from a pool sized so that the slots
                never take the threads unary calls (Info, health, StartEpisode, Step) need.

Every refusal is a precise status with a one-line message and touches only the calling session:
UNAUTHENTICATED (token), NOT_FOUND (session, or not its secret), INVALID_ARGUMENT (undecodable
request, frame, instruction, pyramid, settings), RESOURCE_EXHAUSTED (--max-sessions,
--max-streams, pyramid slots, the memory budget; oversized messages are refused by gRPC itself),
DEADLINE_EXCEEDED (an idle stream), ABORTED (a frame replaced by a newer one), CANCELLED (a frame
whose caller left before its step ran: dropped, not computed), INTERNAL (a policy fault only: NaN
logits, a provider error).
"""

from __future__ import annotations

import contextlib
import hmac
import ipaddress
import json
import math
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import grpc

from memvln_edge.actions import ACTIONS
from memvln_edge.errors import Field, MemVLNError, SettingError, one_line
from memvln_edge.executor import Executor, ExecutorConfig
from memvln_edge.policy import PolicyFault
from memvln_edge.serve import memvln_pb2 as pb
from memvln_edge.serve import memvln_pb2_grpc as pb_grpc
from memvln_edge.serve.frames import FrameRejected, decode_request
from memvln_edge.serve.limits import (
    DEFAULT_MAX_INSTRUCTION_TOKENS,
    MAX_RESOLUTION,
    MemoryBudget,
    OverBudget,
    check_instruction_length,
    check_limit,
    check_pyramid,
)
from memvln_edge.serve.metrics import ServeMetrics
from memvln_edge.serve.ratelimit import (
    PUSHBACK_METADATA,
    REFUSED_COST,
    RateConfig,
    RateLimiter,
    SessionBudget,
    client_key,
)
from memvln_edge.serve.sessions import (
    CallerGone,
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
MAX_PYRAMIDS = 4  # live custom pyramids (each a fork of the loaded sessions: a bound on state)
STREAM_IDLE_S = 30.0  # a camera stream sends frames many times a second


@dataclass(frozen=True)
class ServeConfig:
    """How the server listens and what it admits. Raises SettingError naming the bad field."""

    host: str = "127.0.0.1"
    port: int = 50051
    max_sessions: int = 16
    max_concurrent: int = 2
    session_ttl_s: float = 300.0
    max_pixels: int = 2048 * 2048
    max_message_bytes: int = 16 * 1024 * 1024
    token: str | None = None  # needed to listen beyond loopback
    tls: tuple[bytes, bytes] | None = None  # (certificate chain, private key), PEM
    # None: the loaded pyramid's largest side / frame count (a session may not ask for more).
    max_resolution: int | None = None
    max_frames: int | None = None
    max_instruction_tokens: int = DEFAULT_MAX_INSTRUCTION_TOKENS
    max_streams: int | None = None  # None: max_sessions
    stream_idle_s: float = STREAM_IDLE_S
    # MiB for the model and every session (the profile's memory_mb or the host's available
    # memory at start); None: sessions' memory plans are not counted.
    memory_mb: float | None = None
    # Per-client and per-session rate limits (ratelimit.py). Off here (0); `memvln-edge serve`
    # turns them on with its --rate-limit / --session-rate-limit defaults.
    rate: RateConfig = RateConfig()
    metrics_port: int | None = None  # Prometheus /metrics on host (the CLI serves it); None: off

    def __post_init__(self) -> None:
        for name in ("max_sessions", "max_concurrent", "max_pixels", "max_message_bytes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise SettingError(
                    "{} {!r} is not valid; expected a positive integer", Field(name), value
                )
        check_limit(self.max_instruction_tokens, "max_instruction_tokens", 1, 100_000)
        if self.max_resolution is not None:
            check_limit(self.max_resolution, "max_resolution", 32, MAX_RESOLUTION)
        for name in ("max_frames", "max_streams"):
            if getattr(self, name) is not None:
                check_limit(getattr(self, name), name, 1, 100_000)
        if not (self.stream_idle_s > 0 and self.stream_idle_s < float("inf")):
            raise SettingError(
                "{} {} is not valid; expected a positive number of s",
                Field("stream_idle_s"),
                self.stream_idle_s,
            )
        if self.memory_mb is not None and not (0 < self.memory_mb < float("inf")):
            raise MemVLNError(f"memory_mb {self.memory_mb} is not valid; expected positive MiB")
        if not (0 <= self.port <= 65535):
            raise SettingError(
                "{} {} is not valid; expected 0..65535 (0 = any free)", Field("port"), self.port
            )
        if self.metrics_port is not None and not (0 <= self.metrics_port <= 65535):
            raise SettingError(
                "{} {} is not valid; expected 0..65535", Field("metrics_port"), self.metrics_port
            )
        if not (self.session_ttl_s > 0 and self.session_ttl_s < float("inf")):
            raise SettingError(
                "{} {} is not valid; expected a positive number of s",
                Field("session_ttl_s"),
                self.session_ttl_s,
            )
        if not is_loopback(self.host) and self.token is None:
            raise SettingError(
                "{} {} listens beyond this machine; expected {} F as well (every call must then "
                "carry its bearer token), or the default {} 127.0.0.1",
                Field("host"),
                self.host,
                Field("token"),
                Field("host"),
            )


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


# -- authentication and decoding ---------------------------------------------------------------
class TokenInterceptor(grpc.ServerInterceptor):
    """Every call (health included) must carry ``authorization: Bearer <token>``."""

    def __init__(self, token: str, on_refuse: Any = None) -> None:
        self._expected = f"Bearer {token}".encode()
        self._on_refuse = on_refuse or (lambda: None)

    def intercept_service(self, continuation, details):
        metadata = dict(details.invocation_metadata or ())
        got = metadata.get("authorization", "")
        if isinstance(got, bytes):  # a binary header: never the token
            got = got.decode("latin-1")
        if hmac.compare_digest(got.encode("utf-8", "replace"), self._expected):
            return continuation(details)
        self._on_refuse()
        why = "wrong bearer token" if got else "no bearer token"
        message = f"{why}; expected metadata 'authorization: Bearer <the server's --token-file>'"
        handler = continuation(details)
        if handler is None:
            return None
        return _refusing(handler, grpc.StatusCode.UNAUTHENTICATED, message)


class _Undecodable:
    """What a request that is not its message type deserialises to; the handler refuses it."""

    def __init__(self, message: str) -> None:
        self.message = message


class BadRequest(Exception):
    """An undecodable message inside a request stream (its reader ends the stream)."""


class DecodeInterceptor(grpc.ServerInterceptor):
    """Bytes that do not parse as the method's request are INVALID_ARGUMENT naming the type, not
    gRPC's INTERNAL "Exception deserializing request" (INTERNAL is a policy fault here)."""

    def __init__(self, on_refuse: Any = None) -> None:
        self._on_refuse = on_refuse or (lambda: None)

    def intercept_service(self, continuation, details):
        handler = continuation(details)
        if handler is None or handler.request_deserializer is None:
            return handler
        parse, method = handler.request_deserializer, details.method
        on_refuse = self._on_refuse

        def safe(data: bytes) -> Any:
            try:
                return parse(data)
            except Exception as exc:  # DecodeError, invalid UTF-8 in a string field, ...
                return _Undecodable(
                    f"{method}: the request's {len(data):,} bytes do not parse as its message "
                    f"({type(exc).__name__}); expected a serialized request of memvln.proto"
                )

        def refuse(request: Any, context: Any) -> None:
            on_refuse()
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, request.message)

        def unary(behavior):
            def run(request, context):
                if isinstance(request, _Undecodable):
                    refuse(request, context)
                return behavior(request, context)

            return run

        def streamed(behavior):
            def checked(requests):
                for request in requests:
                    if isinstance(request, _Undecodable):
                        on_refuse()
                        raise BadRequest(request.message)
                    yield request

            def run(requests, context):
                return behavior(checked(requests), context)

            return run

        kind = _handler_kind(handler)
        wrap = streamed if handler.request_streaming else unary
        return handler._replace(request_deserializer=safe, **{kind: wrap(getattr(handler, kind))})


# -- rate limits (ratelimit.py) -------------------------------------------------------------
# What a client is charged extra for: it asked for something it may not have.
REFUSED = frozenset(
    {
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.StatusCode.NOT_FOUND,
        grpc.StatusCode.UNAUTHENTICATED,
        grpc.StatusCode.ALREADY_EXISTS,
    }
)
# Paid by their session once it checks out, never by the address they come from.
SESSION_BOUND = frozenset({f"/{SERVICE_NAME}/Step", f"/{SERVICE_NAME}/EndEpisode"})


class _Call:
    """One running call's account: its client's key, whether it paid at entry, and the session
    it turned out to be on (then refusals are that session's)."""

    __slots__ = ("key", "paid", "session")

    def __init__(self, key: str, paid: bool) -> None:
        self.key, self.paid, self.session = key, paid, None


class RateLimits:
    """The server's rate-limit state: the client table (None when --rate-limit is 0), each
    session's budget (--session-rate-limit), and the account of every call in flight."""

    def __init__(self, config: RateConfig, metrics: ServeMetrics, clock: Any = time.monotonic):
        self.config, self.metrics, self.clock = config, metrics, clock
        self.clients = (
            RateLimiter(config.rate, config.burst, config.max_clients, clock)
            if config.rate > 0
            else None
        )
        if self.clients is not None:
            metrics.rate_clients.set_function(lambda: len(self.clients))
        self._calls: dict[int, _Call] = {}
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        return self.clients is not None or self.config.session_rate > 0

    def session_budget(self) -> SessionBudget | None:
        if self.config.session_rate <= 0:
            return None
        return SessionBudget(self.config.session_rate, self.config.session_burst, self.clock)

    # -- a call's account ----------------------------------------------------------------------
    def begin(self, context: Any, pays: bool) -> _Call:
        key = client_key(context.peer(), context.invocation_metadata(), self.config.proxies)
        call = _Call(key, pays and self.clients is not None)
        with self._lock:
            self._calls[id(context)] = call
        return call

    def call_of(self, context: Any) -> _Call | None:
        with self._lock:
            return self._calls.get(id(context))

    def end(self, context: Any) -> None:
        """The call is over: a refused one pays REFUSED_COST in all (idempotent)."""
        with self._lock:
            call = self._calls.pop(id(context), None)
        if call is None:
            return
        try:
            code = context.code()
        except Exception:  # noqa: BLE001 - a context that cannot say: nothing to charge
            return
        if code not in REFUSED:
            return
        budget = getattr(call.session, "budget", None)
        if call.session is not None:
            if budget is not None:
                budget.charge(REFUSED_COST - 1.0)  # its 1 was taken when it checked out
        elif self.clients is not None:
            self.clients.charge(call.key, REFUSED_COST - (1.0 if call.paid else 0.0))

    # -- refusing ------------------------------------------------------------------------------
    def refuse(self, abort_to: Any, context: Any, wait_s: float, what: str) -> None:
        """RESOURCE_EXHAUSTED with the retry hint (ms) in trailing metadata and the message."""
        ms = max(1, math.ceil(wait_s * 1000.0))
        scope = "session" if what.startswith("session") else "client"
        self.metrics.rate_limited.labels(scope).inc()
        self.metrics.fault(grpc.StatusCode.RESOURCE_EXHAUSTED)
        with contextlib.suppress(Exception):  # a stand-in context: the message says it too
            context.set_trailing_metadata(((PUSHBACK_METADATA, str(ms)),))
        c = self.config
        limit = (
            f"--session-rate-limit {c.session_rate:g} calls/s"
            if scope == "session"
            else f"--rate-limit {c.rate:g} calls/s, --rate-burst {c.burst}; a refused call "
            f"costs {REFUSED_COST:g}"
        )
        abort_to.abort(
            grpc.StatusCode.RESOURCE_EXHAUSTED,
            f"rate limit: {what} is over this server's {limit}; expected a retry after {ms} ms "
            f"({PUSHBACK_METADATA})",
        )

    def admit_session(self, abort_to: Any, context: Any, session: Any) -> None:
        """The session checked out: its call is paid from its own budget."""
        call = self.call_of(context)
        if call is not None:
            call.session = session
        budget = getattr(session, "budget", None)
        if budget is not None:
            wait = budget.take(1.0)
            if wait > 0:
                self.refuse(abort_to, context, wait, f"session {session.id}")


class RateInterceptor(grpc.ServerInterceptor):
    """The first thing every call meets: an unbound call (anything but Step and EndEpisode: Info,
    StartEpisode, a StepStream's open, health) takes a token of its client's bucket before its
    bytes are parsed (parsing is deferred to here), else RESOURCE_EXHAUSTED with a retry hint. A
    call that ends refused pays the rest of REFUSED_COST."""

    def __init__(self, limits: RateLimits) -> None:
        self.limits = limits

    def intercept_service(self, continuation, details):
        handler = continuation(details)
        if handler is None:
            return None
        limits, parse = self.limits, handler.request_deserializer
        pays = details.method not in SESSION_BOUND

        def enter(context: Any) -> None:
            call = limits.begin(context, pays)
            if call.paid:
                wait = limits.clients.take(call.key, 1.0)
                if wait > 0:
                    limits.refuse(context, context, wait, f"client {call.key}")

        def decode(data: Any) -> Any:
            return parse(data) if parse is not None else data

        def wrap(behavior, request_streaming: bool, response_streaming: bool):
            def run(request, context):
                try:
                    enter(context)
                    many = request_streaming
                    request = (decode(r) for r in request) if many else decode(request)
                    result = behavior(request, context)
                except BaseException:
                    limits.end(context)
                    raise
                if not response_streaming:
                    limits.end(context)
                    return result
                context.add_callback(lambda: limits.end(context))
                return _ending(result, lambda: limits.end(context))

            return run

        kind = _handler_kind(handler)
        behavior = wrap(
            getattr(handler, kind), handler.request_streaming, handler.response_streaming
        )
        return handler._replace(request_deserializer=None, **{kind: behavior})


def _handler_kind(handler: Any) -> str:
    """The RpcMethodHandler attribute that holds its behaviour: unary_unary ... stream_stream."""
    first = "stream" if handler.request_streaming else "unary"
    return f"{first}_{'stream' if handler.response_streaming else 'unary'}"


def _ending(replies: Any, done: Any) -> Any:
    try:
        yield from replies
    finally:
        done()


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


class _Pyramids:
    """The loaded policy per pyramid: the server's own (always), and a fork per custom pyramid
    that live sessions ask, counted: the last session of one frees it. Thread-safe."""

    def __init__(self, base: Any, limit: int) -> None:
        self.base, self.limit = base, limit
        self._own = json.dumps(base.pyramid.as_dict())
        self._held: dict[str, list] = {}  # key -> [policy, sessions]
        self._lock = threading.Lock()

    def __len__(self) -> int:
        with self._lock:
            return len(self._held)

    def acquire(self, pyramid: PyramidConfig) -> tuple[Any, Any]:
        """(policy, release) for ``pyramid``. Raises TooManySessions past ``limit`` live custom
        pyramids."""
        key = json.dumps(pyramid.as_dict())
        if key == self._own:
            return self.base, lambda: None
        with self._lock:
            entry = self._held.get(key)
            if entry is None:
                if len(self._held) >= self.limit:
                    raise TooManySessions(
                        f"{len(self._held)} custom pyramids are in use by open sessions (at most "
                        f"{self.limit}); expected one of theirs, or the server's own (leave "
                        "pyramid unset)"
                    )
                entry = self._held[key] = [self.base.fork(pyramid), 0]  # sessions shared
            entry[1] += 1
        done = threading.Event()

        def release() -> None:
            if done.is_set():
                return
            done.set()
            with self._lock:
                entry[1] -= 1
                if entry[1] == 0 and self._held.get(key) is entry:
                    del self._held[key]

        return entry[0], release


class PolicyService(pb_grpc.PolicyServicer):
    """``policy`` is the loaded base policy (OnnxPolicy: ``fork()``, ``pyramid``, ``name``);
    ``executor`` the profile's ExecutorConfig, the default of every session. Raises MemVLNError
    when the config's limits refuse the loaded pyramid itself."""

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
        own = policy.pyramid
        self.max_resolution = config.max_resolution or max(own.resolutions)
        self.max_frames = config.max_frames or sum(own.counts)
        self.max_streams = config.max_streams or config.max_sessions
        bundle = getattr(policy, "bundle", None)  # None: a stand-in policy (tests)
        self.factor = bundle.geometry.factor if bundle is not None else 32
        try:
            check_pyramid(own, self.max_resolution, self.max_frames, self.factor)
        except MemVLNError as exc:
            raise MemVLNError(f"the loaded bundle's own {exc}") from None
        self.pyramids = _Pyramids(policy, MAX_PYRAMIDS)
        self.budget = None
        if config.memory_mb is not None:
            self.budget = MemoryBudget(config.memory_mb, self._plan, own)
        self.limits = RateLimits(config.rate, self.metrics)
        self._reset_lock = threading.Lock()
        self._streams = 0
        self._streams_lock = threading.Lock()
        self.sessions = SessionManager(
            config.max_sessions,
            config.max_concurrent,
            config.session_ttl_s,
            on_change=self.metrics.sessions.set,
            on_superseded=self.metrics.superseded.inc,
            on_dropped=self.metrics.dropped.inc,
        )

    # -- helpers -----------------------------------------------------------------------------
    def _abort(self, context: Any, code: grpc.StatusCode, message: str) -> None:
        self.metrics.fault(code)
        context.abort(code, message)

    def _plan(self, pyramid: Any) -> dict[str, Any]:
        from memvln_edge.runtime import memplan

        if not hasattr(self, "_plan_inputs"):  # the bundle's files are read once
            b = self.base.bundle
            self._plan_inputs = (memplan.bundle_shapes(b), memplan.bundle_weights_mb(b))
        shapes, weights = self._plan_inputs
        chunk = getattr(self.base, "decoder_chunk", 0) or 0
        return memplan.plan(shapes, weights, 0.0, pyramid, chunk)

    def _pyramid_of(self, request_pyramid: Any) -> PyramidConfig:
        """The session's pyramid: the server's, with the request's fields over it, within the
        server's limits. Raises MemVLNError naming the field and the limit."""
        own = self.base.pyramid
        if not request_pyramid.ListFields():
            return own
        p = request_pyramid
        for name in ("counts", "resolutions"):
            if len(getattr(p, name)) not in (0, 3):
                raise MemVLNError(
                    f"pyramid.{name} has {len(getattr(p, name))} values; expected 3 values "
                    "(immediate, short-term, long-term) or none"
                )
        merged = PyramidConfig(
            counts=tuple(p.counts) or own.counts,
            resolutions=tuple(p.resolutions) or own.resolutions,
            variant=p.variant[:40] or own.variant,
            long_term_sampling=own.long_term_sampling,
        )
        return check_pyramid(merged, self.max_resolution, self.max_frames, self.factor)

    def _executor_for(self, settings: Any) -> ExecutorConfig:
        d = self.executor
        return ExecutorConfig(
            mode=settings.mode[:40] or d.mode,
            max_linear=settings.max_linear or d.max_linear,
            max_angular=settings.max_angular or d.max_angular,
        )

    def _session(self, session_id: str, secret: str, context: Any, call: Any = None) -> Any:
        """The caller's session, paid from its budget; ``call`` is the gRPC context when
        ``context`` is a stand-in that records the abort (a stream's reader)."""
        call = call or context
        try:
            s = self.sessions.get(session_id, secret)
        except SessionNotFound as exc:
            # Its true answer even from a client over its limit: a RESOURCE_EXHAUSTED would cost
            # no less now (the bytes are parsed, the lookup done), and NOT_FOUND is what tells a
            # robot whose server failed over to start a new episode. The client pays
            # REFUSED_COST for it all the same (RateLimits.end).
            self._abort(context, grpc.StatusCode.NOT_FOUND, str(exc))
        self.limits.admit_session(context, call, s)
        return s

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
            max_resolution=self.max_resolution,
            max_frames=self.max_frames,
            max_instruction_tokens=self.config.max_instruction_tokens,
            max_streams=self.max_streams,
        )

    def StartEpisode(self, request, context):  # noqa: N802
        from memvln_edge.assembler import check_instruction

        def make() -> tuple[Any, Any, Any, Any]:
            # Everything bounded first: nothing is tokenised, forked or reserved for a request
            # that asks more than the server was started with.
            check_instruction(request.instruction, "instruction")
            check_instruction_length(
                getattr(self.base, "assembler", None),
                request.instruction,
                self.config.max_instruction_tokens,
                "the server's --max-instruction-tokens",
            )
            pyramid = self._pyramid_of(request.pyramid)
            executor = Executor(self._executor_for(request.executor))
            free_memory = (
                # len - 1: this session's own slot is reserved already
                self.budget.reserve(pyramid, len(self.sessions) - 1) if self.budget else _nothing
            )
            try:
                base, free_pyramid = self.pyramids.acquire(pyramid)
            except BaseException:
                free_memory()
                raise

            def release() -> None:
                free_pyramid()
                free_memory()

            try:
                policy = base.fork()
                with self._reset_lock:  # the shared tokenizer, once per episode
                    policy.reset(request.instruction)
            except BaseException:
                release()
                raise

            return policy, executor, policy.pyramid, release

        try:
            s = self.sessions.open(make, request.instruction, request.session_id)
            s.budget = self.limits.session_budget()
        except (TooManySessions, OverBudget) as exc:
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
            session_secret=s.secret,
        )

    def EndEpisode(self, request, context):  # noqa: N802
        self._session(request.session_id, request.session_secret, context)  # and pays
        try:
            s = self.sessions.close(request.session_id, request.session_secret)
        except SessionNotFound as exc:
            self._abort(context, grpc.StatusCode.NOT_FOUND, str(exc))
        return pb.EndEpisodeReply(steps=s.steps)

    def _submit(
        self, request, context, alive, bind=None, call=None
    ) -> tuple[Any, Any, float, float]:
        """Decode, check and queue one frame: (session, job, receive time, decode ms).
        ``bind(session)`` may refuse the session first (a stream's); ``call``: the gRPC context
        when ``context`` is a stand-in."""
        received = time.time()
        s = self._session(request.session_id, request.session_secret, context, call)
        if bind is not None:
            bind(s)
        t0 = time.perf_counter()
        try:
            image = decode_request(request, self.config.max_pixels)
        except FrameRejected as exc:
            self._abort(context, grpc.StatusCode.INVALID_ARGUMENT, f"session {s.id}: {exc}")
        decode_ms = (time.perf_counter() - t0) * 1000.0
        try:
            job = self.sessions.submit(s, image, request.frame_id, alive)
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
        except CallerGone as exc:  # nobody reads this status; the metrics count it
            self._abort(context, grpc.StatusCode.CANCELLED, str(exc))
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
                f"session {s.id}: policy fault: {one_line(exc, 200)}",
            )

    def Step(self, request, context):  # noqa: N802
        def alive() -> bool:
            left = _remaining(context)
            return context.is_active() and (left is None or left > 0)

        s, job, received, decode_ms = self._submit(request, context, alive)
        self._wait(job, s, context)
        return self._reply(request, s, job, received, decode_ms)

    # -- streams -----------------------------------------------------------------------------
    def _take_stream(self) -> Any:
        """A stream slot's release function, or None when --max-streams are open."""
        with self._streams_lock:
            if self._streams >= self.max_streams:
                return None
            self._streams += 1
            self.metrics.streams.set(self._streams)
        done = threading.Event()

        def release() -> None:
            if not done.is_set():
                done.set()
                with self._streams_lock:
                    self._streams -= 1
                    self.metrics.streams.set(self._streams)

        return release

    def StepStream(self, request_iterator, context):  # noqa: N802
        release = self._take_stream()
        if release is None:
            self._abort(
                context,
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"{self.max_streams} streams are open, this server's --max-streams; expected "
                "unary Step, or a stream once another ends",
            )
        bound: list[Any] = []  # the session of the stream's first frame
        once = threading.Lock()

        def unbind() -> None:  # from the callback or the generator's end, whichever is first
            if not once.acquire(blocking=False):
                return
            release()
            if bound:
                with bound[0].lock:
                    if bound[0].stream is context:
                        bound[0].stream = None

        # A cancelled or broken call may never resume this generator: free its slot then too.
        context.add_callback(unbind)
        try:
            yield from self._stream(request_iterator, context, bound)
        finally:
            unbind()

    def _bind(self, bound: list, s: Any, context: Any, call: Any) -> None:
        """Binds the stream ``call`` to session ``s`` on its first frame; refuses a frame of
        another session, or a session whose stream is still open. An ended stream's binding
        (its call no longer active) is taken over, so none can leak."""
        if bound:
            if bound[0] is not s:
                self._abort(
                    context,
                    grpc.StatusCode.INVALID_ARGUMENT,
                    f"this stream is bound to session {bound[0].id} (its first frame's); "
                    "expected every frame of a stream to name it",
                )
            return
        with s.lock:
            busy = s.stream is not None and s.stream is not call and _active(s.stream)
            if not busy:
                s.stream = call
        if busy:
            self._abort(
                context,
                grpc.StatusCode.RESOURCE_EXHAUSTED,
                f"session {s.id} has a stream open already; expected one stream a session (or "
                f"unary Step; an abandoned stream ends after --stream-idle-s "
                f"{self.config.stream_idle_s:g} s)",
            )
        bound.append(s)

    def _stream(self, request_iterator, context, bound: list):
        pending: queue.Queue = queue.Queue()
        failure: list[tuple[grpc.StatusCode, str]] = []
        collect = _Collect(failure)

        def read() -> None:
            try:
                for request in request_iterator:
                    item = self._submit(
                        request,
                        collect,
                        context.is_active,
                        bind=lambda s: self._bind(bound, s, collect, context),
                        call=context,
                    )
                    pending.put((request, *item))
            except _Refused:
                pass
            except BadRequest as exc:
                failure.append((grpc.StatusCode.INVALID_ARGUMENT, str(exc)))
            except Exception:  # the client went away: nothing left to answer
                pass
            pending.put(None)

        context.add_callback(lambda: pending.put(_GONE))
        threading.Thread(target=read, name="memvln-stream", daemon=True).start()
        idle = self.config.stream_idle_s
        while True:
            try:
                item = pending.get(timeout=idle)
            except queue.Empty:
                self._abort(
                    context,
                    grpc.StatusCode.DEADLINE_EXCEEDED,
                    f"stream sent no frame for {idle:g} s (the server's --stream-idle-s); "
                    "expected frames at least that often, or a new stream later",
                )
            if item is _GONE:
                return
            if item is None:
                if failure:  # counted where it was refused
                    context.abort(*failure[0])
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


_GONE = object()  # the stream's call ended (cancelled, disconnected)


def _active(context: Any) -> bool:
    try:
        return bool(context.is_active())
    except Exception:  # noqa: BLE001 - a finished call may refuse to say
        return False


def _nothing() -> None:
    pass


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
        # The token first: a caller without it learns nothing, not even that its bytes are bad.
        interceptors: list[Any] = []
        if self.service.limits.enabled:  # before anything is parsed or compared
            interceptors.append(RateInterceptor(self.service.limits))
        if config.token is not None:
            interceptors.append(
                TokenInterceptor(
                    config.token,
                    lambda: self.metrics.fault(grpc.StatusCode.UNAUTHENTICATED),
                )
            )
        interceptors.append(
            DecodeInterceptor(lambda: self.metrics.fault(grpc.StatusCode.INVALID_ARGUMENT))
        )
        options = [
            ("grpc.max_receive_message_length", config.max_message_bytes),
            ("grpc.max_send_message_length", config.max_message_bytes),
            ("grpc.so_reuseport", 0),  # a second server on the same port must fail, not share
        ]
        # Handlers block while their step runs; a stream holds one for its lifetime, so the pool
        # is the stream slots plus room for every session's unary calls and Info/health: no
        # number of open streams (they are capped) can queue a unary call behind them.
        workers = self.service.max_streams + 2 * config.max_sessions + config.max_concurrent + 4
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

"""The `serve` subcommand (hooked into memvln_edge.cli).

    memvln-edge serve --bundle B [--profile P] [--host 127.0.0.1] [--port 50051]
                      [--token-file F] [--tls-cert C --tls-key K] [--max-sessions N]
                      [--max-concurrent N] [--session-ttl S] [--max-pixels N] [--metrics-port P]
                      [--max-resolution PX] [--max-frames N] [--max-instruction-tokens N]
                      [--max-streams N] [--stream-idle-s S] [--rate-limit R] [--rate-burst N]
                      [--session-rate-limit R] [--trusted-proxy ADDR ...]

Argument parsing imports nothing heavy; grpc is imported when a command runs.
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import Any

from memvln_edge.errors import MemVLNError
from memvln_edge.flags import from_args
from memvln_edge.policy_spec import PolicySpec
from memvln_edge.serve.credentials import read_pem, read_token
from memvln_edge.serve.limits import BYTES_PER_TOKEN, DEFAULT_MAX_INSTRUCTION_TOKENS
from memvln_edge.serve.ratelimit import (
    DEFAULT_BURST,
    DEFAULT_RATE,
    DEFAULT_SESSION_RATE,
    REFUSED_COST,
    SESSION_BURST_S,
)


def add_serve(sub: Any) -> None:
    p = sub.add_parser(
        "serve", help="a gRPC policy server: one loaded bundle, one session per robot"
    )
    p.add_argument("--bundle", required=True, help="exported bundle directory")
    p.add_argument("--profile", default="cpu", help="device profile name or .toml path")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default loopback; any other needs --token-file)",
    )
    p.add_argument("--port", type=int, default=50051, help="0 picks a free port (printed)")
    p.add_argument("--token-file", help="file holding the bearer token every call must carry")
    p.add_argument("--tls-cert", help="PEM certificate chain (with --tls-key)")
    p.add_argument("--tls-key", help="PEM private key (with --tls-cert)")
    p.add_argument("--max-sessions", type=int, default=16)
    p.add_argument(
        "--max-concurrent", type=int, default=2, help="steps of different sessions at once"
    )
    p.add_argument(
        "--session-ttl", type=float, default=300.0, help="seconds idle before a session expires"
    )
    p.add_argument(
        "--max-pixels", type=int, default=2048 * 2048, help="largest frame (width x height)"
    )
    p.add_argument(
        "--max-message-bytes",
        type=int,
        default=16 * 1024 * 1024,
        help="largest gRPC message (default 16 MiB)",
    )
    p.add_argument(
        "--max-resolution",
        type=int,
        default=None,
        help="largest pyramid side a session may ask, a multiple of 32 up to 768 (default: "
        "the loaded pyramid's largest)",
    )
    p.add_argument(
        "--max-frames",
        type=int,
        default=None,
        help="most pyramid frames a session may ask (default: the loaded pyramid's count)",
    )
    p.add_argument(
        "--max-instruction-tokens",
        type=int,
        default=DEFAULT_MAX_INSTRUCTION_TOKENS,
        help=f"longest instruction, in tokens (default {DEFAULT_MAX_INSTRUCTION_TOKENS}; and "
        f"at most {BYTES_PER_TOKEN} UTF-8 bytes a token)",
    )
    p.add_argument(
        "--max-streams",
        type=int,
        default=None,
        help="StepStreams open at once, one a session (default: --max-sessions); past it "
        "RESOURCE_EXHAUSTED",
    )
    p.add_argument(
        "--stream-idle-s",
        type=float,
        default=30.0,
        help="a StepStream that sends no frame for this long ends (DEADLINE_EXCEEDED)",
    )
    p.add_argument(
        "--rate-limit",
        type=float,
        default=DEFAULT_RATE,
        metavar="CALLS/S",
        help=f"per client address (an IPv6 /64): calls a second not on a verified session "
        f"(Info, StartEpisode, a stream's open, health; a refused call costs {REFUSED_COST:g}); "
        f"past it RESOURCE_EXHAUSTED with a retry hint (default {DEFAULT_RATE:g}; 0: no limit)",
    )
    p.add_argument(
        "--rate-burst",
        type=int,
        default=DEFAULT_BURST,
        help=f"--rate-limit: calls a client may make at once (default {DEFAULT_BURST})",
    )
    p.add_argument(
        "--session-rate-limit",
        type=float,
        default=DEFAULT_SESSION_RATE,
        metavar="CALLS/S",
        help=f"per session: Steps, stream frames and EndEpisode a second, whatever address they "
        f"come from (burst {SESSION_BURST_S:g} s of it; default {DEFAULT_SESSION_RATE:g}; 0: no "
        "limit)",
    )
    p.add_argument(
        "--trusted-proxy",
        action="append",
        default=None,
        metavar="ADDR",
        help="a proxy (address or network; repeat for several) whose x-forwarded-for names the "
        "client for --rate-limit; from any other peer the header is ignored",
    )
    p.add_argument(
        "--metrics-port",
        type=int,
        default=None,
        help="Prometheus /metrics port on --host; with --token-file a scrape needs the same "
        "bearer token",
    )
    p.add_argument("--strict-provider", action="store_true", help="refuse to fall back to CPU")
    p.set_defaults(func=cmd_serve)


def _bracket(host: str) -> str:
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


def serve_config(args: Any) -> Any:
    """A ServeConfig from the command line. Raises MemVLNError for bad or unsafe options."""
    from memvln_edge.serve.ratelimit import RateConfig, parse_proxies
    from memvln_edge.serve.server import ServeConfig

    if (args.tls_cert is None) != (args.tls_key is None):
        raise MemVLNError("--tls-cert and --tls-key go together; expected both or neither")
    proxies = parse_proxies(args.trusted_proxy or ())
    rate = from_args(RateConfig, args, "rate.", proxies=proxies)
    token = read_token(args.token_file) if args.token_file else None
    tls = None
    if args.tls_cert:
        tls = (read_pem(args.tls_cert, "tls_cert"), read_pem(args.tls_key, "tls_key"))
    return from_args(ServeConfig, args, token=token, tls=tls, rate=rate)


def load_base_policy(
    bundle: str, profile: Any, strict_provider: bool = False, sessions: int = 1
) -> Any:
    """The policy `memvln-edge run --bundle B --profile P` would build, so a session over the
    server acts exactly like a local run; its memory check counts `sessions` episodes' KV."""
    from memvln_edge.factory import make_policy

    spec = PolicySpec(bundle=str(bundle), strict_provider=strict_provider)
    return make_policy(spec, profile, sessions)


def cmd_serve(args: Any) -> int:
    from dataclasses import replace

    from memvln_edge.profiles import load_profile
    from memvln_edge.runtime.info import available_mb
    from memvln_edge.serve.server import PolicyServer

    config = serve_config(args)  # options first: nothing loads for a bad one
    profile = load_profile(args.profile)
    # What the model and its sessions may hold, taken before the model loads (the start-up
    # check uses the same figure); each StartEpisode's plan is counted against it.
    config = replace(config, memory_mb=available_mb(profile))
    policy = load_base_policy(args.bundle, profile, args.strict_provider, args.max_sessions)
    server = PolicyServer(policy, config, profile.executor, bundle_name=str(args.bundle))
    metrics = ""
    if args.metrics_port is not None:
        try:
            http, _ = server.metrics.serve_http(args.metrics_port, config.host, config.token)
        except OSError as exc:
            raise MemVLNError(
                f"--metrics-port {args.metrics_port}: cannot bind ({exc.strerror}); "
                "expected a free port"
            ) from None
        auth = " (bearer token)" if config.token else ""
        metrics = f", metrics on http://{_bracket(config.host)}:{http.server_port}/metrics{auth}"
    server.start()
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    auth = "token" if config.token else "no token"
    tls = "TLS" if config.tls else "plaintext"
    print(
        f"memvln-edge serve: listening on {config.host}:{server.port} ({policy.name}, "
        f"{args.bundle}; {tls}, {auth}; max {config.max_sessions} sessions, "
        f"{config.max_concurrent} concurrent, ttl {config.session_ttl_s:g} s; "
        f"{_describe_rate(config.rate)}{metrics})",
        file=sys.stderr,
        flush=True,
    )
    try:
        while not stop.wait(0.5):
            pass
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        server.stop(grace=2.0)
        print("memvln-edge serve: stopped", file=sys.stderr, flush=True)
    return 0


def _describe_rate(rate: Any) -> str:
    client = f"{rate.rate:g}/s per client (burst {rate.burst})" if rate.rate else "no client limit"
    session = f"{rate.session_rate:g}/s per session" if rate.session_rate else "no session limit"
    proxies = f", proxies {','.join(map(str, rate.proxies))}" if rate.proxies else ""
    return f"rate {client}, {session}{proxies}"

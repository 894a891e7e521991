"""Prometheus metrics of a policy server, on a registry of its own (two servers in one process,
as in the tests, do not collide). Exposed over HTTP with ``memvln-edge serve --metrics-port``."""

from __future__ import annotations

from typing import Any

# Step stages run from a few ms (tiny bundle) to seconds (a 4B model on a CPU).
BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class ServeMetrics:
    def __init__(self) -> None:
        from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

        self.registry = CollectorRegistry()
        self.steps = Counter(
            "memvln_steps", "Decisions served", ["outcome"], registry=self.registry
        )
        self.latency = Histogram(
            "memvln_stage_latency_seconds",
            "Server-side time per step stage (decode, queue, vision_*, decoder, policy, server)",
            ["stage"],
            buckets=BUCKETS_S,
            registry=self.registry,
        )
        self.sessions = Gauge("memvln_sessions", "Open sessions", registry=self.registry)
        self.faults = Counter(
            "memvln_faults",
            "Refused or failed calls by gRPC status",
            ["code"],
            registry=self.registry,
        )
        self.dropped = Counter(
            "memvln_steps_dropped",
            "Queued frames dropped before their step: the caller had gone (deadline, cancel)",
            registry=self.registry,
        )
        self.streams = Gauge("memvln_streams", "Open StepStreams", registry=self.registry)
        self.rate_limited = Counter(
            "memvln_rate_limited",
            "Calls refused RESOURCE_EXHAUSTED by a rate limit (scope: client address, session)",
            ["scope"],
            registry=self.registry,
        )
        self.rate_clients = Gauge(
            "memvln_rate_clients", "Client addresses the rate limit tracks", registry=self.registry
        )
        self.superseded = Counter(
            "memvln_frames_superseded",
            "Queued frames replaced by a newer frame of their session",
            registry=self.registry,
        )

    def observe_step(self, latency_ms: dict[str, float]) -> None:
        self.steps.labels("ok").inc()
        for stage, ms in latency_ms.items():
            self.latency.labels(stage).observe(ms / 1000.0)

    def fault(self, code: Any) -> None:
        self.faults.labels(getattr(code, "name", str(code))).inc()

    def serve_http(self, port: int, host: str, token: str | None = None) -> Any:
        """Starts the /metrics endpoint in a daemon thread; returns (server, thread). With a
        ``token``, a scrape without ``Authorization: Bearer <token>`` is 401 (Prometheus:
        ``authorization: {credentials_file: F}``). Raises OSError when the port cannot bind."""
        import hmac
        import threading
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        from prometheus_client import CONTENT_TYPE_LATEST

        expected = f"Bearer {token}".encode() if token is not None else None
        metrics = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 - http.server's name
                got = self.headers.get("Authorization", "").encode("utf-8", "replace")
                if expected is not None and not hmac.compare_digest(got, expected):
                    self._send(401, b"missing or wrong bearer token\n", "text/plain")
                elif self.path.split("?")[0] not in ("/", "/metrics"):
                    self._send(404, b"expected /metrics\n", "text/plain")
                else:
                    self._send(200, metrics.text().encode(), CONTENT_TYPE_LATEST)

            def _send(self, code: int, body: bytes, kind: str) -> None:
                self.send_response(code)
                if code == 401:
                    self.send_header("WWW-Authenticate", "Bearer")
                self.send_header("Content-Type", kind)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, *args: Any) -> None:  # scrapes are not worth a stderr line
                pass

        address = host.strip("[]")
        cls = ThreadingHTTPServer
        if ":" in address:  # an IPv6 address
            import socket

            cls = type(
                "ThreadingHTTPServer6", (ThreadingHTTPServer,), {"address_family": socket.AF_INET6}
            )
        server = cls((address, port), Handler)
        server.daemon_threads = True
        thread = threading.Thread(
            target=server.serve_forever, args=(0.1,), name="memvln-metrics", daemon=True
        )
        thread.start()
        return server, thread

    def text(self) -> str:
        from prometheus_client import generate_latest

        return generate_latest(self.registry).decode()

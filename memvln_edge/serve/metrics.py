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

    def serve_http(self, port: int, host: str) -> Any:
        """Starts the /metrics endpoint; returns (server, thread)."""
        from prometheus_client import start_http_server

        return start_http_server(port, addr=host, registry=self.registry)

    def text(self) -> str:
        from prometheus_client import generate_latest

        return generate_latest(self.registry).decode()

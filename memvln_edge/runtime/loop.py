"""The control loop: source -> policy -> executor -> sink, with STOP before anything else on a fault.

    read frame ──> validate ──> policy.step ──> deadline / finite check ──> record ──> sink
        │               │             │                  │                            └─> actuator
        └───────────────┴─────────────┴──────────────────┴── fault: STOP record (reason) first,
                                                              then one line on stderr, then
                                                              --on-fault stop (end) or retry

A STOP record is an ordinary step record with action_id 0 and a "reason" field, so a robot that
only reads action ids stops. Ctrl-C and SIGTERM emit STOP and end the run cleanly. The first step
is exempt from the deadline (sessions warm up on it). Exit codes: 0 finished, 1 ended by a fault,
130 interrupted.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import IO, Any

import numpy as np

from memvln_edge.actions import ACTIONS, STOP_ID
from memvln_edge.errors import MemVLNError, SourceError
from memvln_edge.executor import Executor, ExecutorConfig
from memvln_edge.sources import (
    FrameInvalid,
    FrameSource,
    FrozenFrameDetector,
    SourceDisconnected,
    SourceEnded,
    SourceFrozen,
    SourceTimeout,
    validate_frame,
)

ON_FAULT = ("stop", "retry")
EXIT_OK, EXIT_FAULT, EXIT_INTERRUPTED = 0, 1, 130


@dataclass(frozen=True)
class LoopConfig:
    instruction: str
    max_steps: int | None = None
    ignore_stop: bool = False
    deadline_ms: float | None = None
    read_timeout_s: float = 2.0
    on_fault: str = "stop"
    max_faults: int = 10  # with on_fault=retry: give up after this many faults in a row
    frozen_limit: int = 30  # live sources: identical frames in a row that count as frozen
    executor: ExecutorConfig = ExecutorConfig()

    def __post_init__(self) -> None:
        if self.on_fault not in ON_FAULT:
            raise MemVLNError(
                f"--on-fault {self.on_fault!r} is not valid; expected one of {', '.join(ON_FAULT)}"
            )
        if self.max_steps is not None and self.max_steps < 1:
            raise MemVLNError(
                f"--max-steps {self.max_steps} is not valid; expected a positive integer"
            )
        if self.deadline_ms is not None and not self.deadline_ms > 0:
            raise MemVLNError(
                f"deadline {self.deadline_ms} ms is not valid; expected a positive number"
            )


@dataclass
class Summary:
    steps: int
    ended: str  # "stop" | "max_steps" | "source_ended" | "fault" | "interrupted"
    latencies_ms: list[float]
    faults: int
    wall_s: float

    @property
    def exit_code(self) -> int:
        return {"fault": EXIT_FAULT, "interrupted": EXIT_INTERRUPTED}.get(self.ended, EXIT_OK)

    def as_dict(self) -> dict[str, Any]:
        lat = np.asarray(self.latencies_ms) if self.latencies_ms else np.zeros(1)
        busy_s = float(np.sum(self.latencies_ms)) / 1000.0
        return {
            "steps": self.steps,
            "ended": self.ended,
            "faults": self.faults,
            "latency_ms": {
                "mean": float(lat.mean()),
                "p50": float(np.percentile(lat, 50)),
                "p99": float(np.percentile(lat, 99)),
            },
            "fps": (len(self.latencies_ms) / busy_s) if busy_s > 0 else 0.0,
            "wall_s": self.wall_s,
        }


class Fault(Exception):
    """Something inside the loop that must stop the robot; `kind` names it in the record."""

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind


def _interrupt(signum, frame):  # pragma: no cover - exercised through a subprocess test
    raise KeyboardInterrupt


class ControlLoop:
    def __init__(
        self,
        policy: Any,
        source: FrameSource,
        sink: Any,
        config: LoopConfig,
        log: IO[str] | None = None,
        actuator: Callable[[dict[str, Any]], None] | None = None,
        clock: Callable[[], float] = time.time,
        timer: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.policy, self.source, self.sink, self.config = policy, source, sink, config
        self.log = log or sys.stderr
        self.execute = Executor(config.executor)
        # A simulator source is also the actuator: it receives each decision's low-level steps.
        self.actuator = actuator or getattr(source, "apply", None)
        self.clock = clock  # wall time in records
        self.timer = timer  # step latency (injectable so tests need not sleep)
        self.frozen = (
            FrozenFrameDetector(config.frozen_limit, source=source.name) if source.is_live else None
        )
        self.step_index = 0

    # -- records -----------------------------------------------------------------------------
    def _record(
        self, action_id: int, latency: dict[str, float], out: Any = None, reason: str | None = None
    ) -> dict:
        record: dict[str, Any] = {
            "step": self.step_index,
            "time": self.clock(),
            "action_id": action_id,
            "action": ACTIONS[action_id].name,
            **self.execute(action_id),
            "latency_ms": latency,
            "tokens_recomputed": getattr(out, "tokens_recomputed", 0),
            "tokens_reused": getattr(out, "tokens_reused", 0),
        }
        if out is not None and getattr(out, "text", None) is not None:
            record["text"] = out.text
            record["parsed"] = out.parsed
        if reason is not None:
            record["reason"] = reason
        return record

    def _emit(self, record: dict[str, Any]) -> None:
        self.sink.write(record)
        if self.actuator is not None:
            self.actuator(record)

    def _stop(self, reason: str, started: float) -> None:
        """STOP first, then the report line: the order a robot needs."""
        try:
            self._emit(
                self._record(STOP_ID, {"total": (self.timer() - started) * 1000.0}, reason=reason)
            )
        finally:
            print(
                f"memvln-edge: fault at step {self.step_index}: {reason}", file=self.log, flush=True
            )

    # -- one step ----------------------------------------------------------------------------
    def _read(self) -> np.ndarray:
        try:
            frame = self.source.read(self.config.read_timeout_s)
            image = validate_frame(frame.image, self.source.name)
            if self.frozen is not None:
                self.frozen.check(image)
            return image
        except SourceEnded:
            raise
        except SourceTimeout as exc:
            raise Fault("source_timeout", str(exc)) from exc
        except SourceDisconnected as exc:
            raise Fault("source_disconnected", str(exc)) from exc
        except SourceFrozen as exc:
            raise Fault("frozen_frame", str(exc)) from exc
        except FrameInvalid as exc:
            raise Fault("malformed_frame", str(exc)) from exc
        except SourceError as exc:
            raise Fault("source_error", str(exc)) from exc

    def _decide(self, image: np.ndarray, started: float) -> dict[str, Any]:
        try:
            out = self.policy.step(image)
        except MemVLNError as exc:
            raise Fault("bad_frame", str(exc)) from exc
        except Exception as exc:  # a provider error, NaN logits (PolicyFault), a CUDA OOM ...
            raise Fault(
                "policy_error",
                f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
            ) from exc
        logits = np.asarray(out.logits, dtype=np.float64)
        if not np.all(np.isfinite(logits)):
            raise Fault("non_finite_logits", "NaN or inf in the action logits")
        total = (self.timer() - started) * 1000.0
        latency = dict(out.latency_ms)
        latency["total"] = total
        deadline = self.config.deadline_ms
        if deadline is not None and self.step_index > 0 and total > deadline:
            raise Fault("deadline", f"step took {total:.1f} ms, over the {deadline:g} ms deadline")
        return self._record(out.action_id, latency, out)

    # -- the loop ----------------------------------------------------------------------------
    def run(self) -> Summary:
        cfg = self.config
        latencies: list[float] = []
        faults = in_a_row = 0
        ended = "max_steps"
        t_run = time.perf_counter()
        previous = signal.getsignal(signal.SIGTERM)
        try:
            signal.signal(signal.SIGTERM, _interrupt)
        except ValueError:  # not the main thread: the caller handles signals
            previous = None
        self.policy.reset(cfg.instruction)
        try:
            while cfg.max_steps is None or self.step_index < cfg.max_steps:
                started = self.timer()
                try:
                    record = self._decide(self._read(), started)
                except SourceEnded:
                    ended = "source_ended"
                    break
                except Fault as fault:
                    faults += 1
                    in_a_row += 1
                    self._stop(str(fault), started)
                    self.step_index += 1
                    if cfg.on_fault == "stop" or in_a_row >= cfg.max_faults:
                        ended = "fault"
                        break
                    self._recover(fault)
                    continue
                in_a_row = 0
                self._emit(record)
                latencies.append(record["latency_ms"]["total"])
                self.step_index += 1
                if record["action_id"] == STOP_ID and not cfg.ignore_stop:
                    ended = "stop"
                    break
        except KeyboardInterrupt:
            ended = "interrupted"
            self._stop("interrupted (SIGINT/SIGTERM)", self.timer())
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
        return Summary(self.step_index, ended, latencies, faults, time.perf_counter() - t_run)

    def _recover(self, fault: Fault) -> None:
        """--on-fault retry: reconnect a lost source with backoff; otherwise go on."""
        # Only a live device is reopened: reopening a file would replay it from the start.
        if self.source.is_live and fault.kind in (
            "source_disconnected",
            "source_timeout",
            "frozen_frame",
        ):
            if self.frozen is not None:
                self.frozen.reset()
            try:
                self.source.reconnect()
                print(f"memvln-edge: {self.source.name} reconnected", file=self.log, flush=True)
            except SourceError as exc:
                print(f"memvln-edge: reconnect failed: {exc}", file=self.log, flush=True)

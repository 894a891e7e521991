"""The control loop: source -> policy -> executor -> sink, with STOP before anything else on a fault.

    read frame ──> validate ──> policy.step ──> deadline / finite check ──> executor ──> sinks
        │               │             │                  │                     │          └─> actuator
        └───────────────┴─────────────┴──────────────────┴─────────────────────┴── any exception:
                                     STOP record (reason) to every output still working (and to
                                     stderr if an output failed), then one line on stderr, then
                                     --on-fault stop (end) or retry

The invariant is kept in one place, ``ControlLoop.run``: an exception of any type from any stage
becomes a STOP record before anything else happens. Each stage names its faults (``source_*``,
``policy_error``, ``executor_error``, ``sink_error``, ...); an exception outside a stage is an
``internal_error``. A STOP record is an ordinary step record with action_id 0 and a "reason"
field, so a robot that only reads action ids stops. An output (a sink, the actuator) that raises
that cannot deliver (SinkError, or an exception on the STOP itself) is out for the rest of the
run, and a fault on the output side always ends the run, whatever --on-fault says: retrying
cannot bring back a sink the records no longer reach. Ctrl-C and
SIGTERM emit STOP and end the run cleanly. The first step is exempt from the deadline (sessions
warm up on it). Exit codes: 0 finished, 1 ended by a fault, 130 interrupted.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import IO, Any

import numpy as np

from memvln_edge.actions import ACTIONS, STOP_ID
from memvln_edge.errors import Field, MemVLNError, SettingError, SourceError
from memvln_edge.errors import one_line as describe  # the name the loop's callers use
from memvln_edge.executor import Executor, ExecutorConfig
from memvln_edge.sinks import SinkError, to_json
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
    """What the loop runs and how it reacts. ``deadline_ms`` None means no deadline (a source
    that waits for the policy: a replayed file, a simulator). Raises SettingError naming the
    field for a bad value."""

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
            raise SettingError(
                "{} {!r} is not valid; expected one of {}",
                Field("on_fault"),
                self.on_fault,
                ", ".join(ON_FAULT),
            )
        if self.max_steps is not None and self.max_steps < 1:
            raise SettingError(
                "{} {} is not valid; expected a positive integer",
                Field("max_steps"),
                self.max_steps,
            )
        if self.deadline_ms is not None and not self.deadline_ms > 0:
            raise SettingError(
                "{} {} is not valid; expected a positive number",
                Field("deadline_ms"),
                self.deadline_ms,
            )
        # A negative or NaN timeout would reach time.sleep / Condition.wait as a ValueError;
        # an infinite one could block a stalled camera forever.
        timeout = self.read_timeout_s
        if isinstance(timeout, bool) or not (math.isfinite(timeout) and timeout > 0):
            raise SettingError(
                "{} {} is not valid; expected a positive finite number of seconds",
                Field("read_timeout_s"),
                timeout,
            )


@dataclass
class Summary:
    steps: int
    ended: str  # "stop" | "max_steps" | "source_ended" | "fault" | "interrupted"
    latencies_ms: list[float]
    faults: int
    wall_s: float
    sinks: dict[str, dict[str, int]] = field(default_factory=dict)  # name -> sent, dropped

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
            "sinks": self.sinks,
        }


class Fault(Exception):
    """Something inside the loop that must stop the robot; `kind` names it in the record.
    ``fatal`` faults end the run whatever --on-fault says."""

    def __init__(self, kind: str, detail: str, fatal: bool = False) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.fatal = fatal


@dataclass
class Output:
    """One place records go (a sink, or the actuator); ``failed`` says why it no longer does."""

    name: str
    write: Callable[[dict[str, Any]], None]
    target: Any = None
    kind: str = "sink_error"  # the fault it raises
    failed: str | None = None


def _failure(output: Output, exc: Exception) -> str:
    """Why ``output`` failed, naming it (a SinkError names its sink already)."""
    return str(exc) if isinstance(exc, SinkError) else f"{output.name}: {describe(exc)}"


def _interrupt(signum, frame):  # pragma: no cover - exercised through a subprocess test
    raise KeyboardInterrupt


class ControlLoop:
    """Runs ``policy`` on ``source`` and writes a record per step to ``sink`` (a MultiSink's
    members count as separate outputs) and to ``actuator`` (by default the source's ``apply``,
    as a simulator has). ``run()`` blocks until the episode ends and never raises for a fault:
    it returns a Summary whose ``exit_code`` says how the run ended."""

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
        # Built once: a STOP record must not depend on anything that can fail mid-run.
        self._stop_command = self.execute(STOP_ID)
        # A simulator source is also the actuator: it receives each decision's low-level steps.
        self.actuator = actuator or getattr(source, "apply", None)
        self.outputs = [
            Output(getattr(s, "name", type(s).__name__), s.write, s)
            for s in getattr(sink, "sinks", None) or (sink,)
        ]
        if self.actuator is not None:
            self.outputs.append(
                Output(f"actuator of {source.name}", self.actuator, kind="actuator_error")
            )
        self.clock = clock  # wall time in records
        self.timer = timer  # step latency (injectable so tests need not sleep)
        self.frozen = (
            FrozenFrameDetector(config.frozen_limit, source=source.name) if source.is_live else None
        )
        self.step_index = 0

    # -- records -----------------------------------------------------------------------------
    def _record(
        self,
        action_id: int,
        command: dict[str, Any],
        latency: dict[str, float],
        out: Any = None,
        reason: str | None = None,
    ) -> dict:
        record: dict[str, Any] = {
            "step": self.step_index,
            "time": self.clock(),
            "action_id": action_id,
            "action": ACTIONS[action_id].name,
            **command,
            "latency_ms": latency,
            "tokens_recomputed": getattr(out, "tokens_recomputed", 0),
            "tokens_reused": getattr(out, "tokens_reused", 0),
            "tokens_rerotated": getattr(out, "tokens_rerotated", 0),
        }
        if out is not None and getattr(out, "text", None) is not None:
            record["text"] = out.text
            record["parsed"] = out.parsed
        if reason is not None:
            record["reason"] = reason
        return record

    def _working(self) -> list[Output]:
        return [o for o in self.outputs if o.failed is None]

    def _emit(self, record: dict[str, Any]) -> None:
        """To every working output in order. At the first that raises, the record goes no
        further (the others get the STOP that follows, never this motion). One that raised
        SinkError said it cannot deliver and is out; one that raised anything else is still
        offered the STOP, which it may take."""
        for output in self._working():
            try:
                output.write(record)
            except Exception as exc:
                detail = _failure(output, exc)
                if isinstance(exc, SinkError):
                    output.failed = detail
                raise Fault(output.kind, detail, fatal=True) from exc

    def _stop(self, reason: str, started: float) -> None:
        """STOP first, then the report line: the order a robot needs. Never raises (but for
        Ctrl-C): an output that refuses the STOP is out and named in the report."""
        try:
            latency = {"total": (self.timer() - started) * 1000.0}
            record = self._record(STOP_ID, self._stop_command, latency, reason=reason)
        except Exception:  # a broken clock or timer: the STOP goes out without them
            record = {"step": self.step_index, "action_id": STOP_ID, "action": "stop"}
            record.update(self._stop_command, reason=reason)
        refused = []
        for output in self._working():
            try:
                output.write(record)
            except Exception as exc:
                output.failed = _failure(output, exc)
                refused.append(output.failed)
        line = f"memvln-edge: fault at step {self.step_index}: {reason}"
        if any(o.failed is not None for o in self.outputs):
            # Some output never got this STOP: stderr is the channel left to say it was sent.
            print("stop: " + to_json(record), file=self.log, flush=True)
        if refused:
            line += "; STOP not delivered to " + ", ".join(refused)
        print(line, file=self.log, flush=True)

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
        except Exception as exc:  # a decoder's own error, a driver's, a bug in a source
            raise Fault("source_error", f"{self.source.name}: {describe(exc)}") from exc

    def _decide(self, image: np.ndarray, started: float) -> dict[str, Any]:
        try:
            out = self.policy.step(image)
            action_id = out.action_id
            logits = np.asarray(out.logits, dtype=np.float64)
            latency = dict(out.latency_ms)
        except MemVLNError as exc:
            raise Fault("bad_frame", str(exc)) from exc
        except Exception as exc:  # a provider error, NaN logits (PolicyFault), a CUDA OOM ...
            raise Fault("policy_error", describe(exc)) from exc
        if not np.all(np.isfinite(logits)):
            raise Fault("non_finite_logits", "NaN or inf in the action logits")
        total = (self.timer() - started) * 1000.0
        latency["total"] = total
        deadline = self.config.deadline_ms
        if deadline is not None and self.step_index > 0 and total > deadline:
            raise Fault("deadline", f"step took {total:.1f} ms, over the {deadline:g} ms deadline")
        try:
            command = self.execute(action_id)  # checks the id is one of the 10 actions
        except Exception as exc:  # an action id outside 0..9 from a faulty policy
            raise Fault("executor_error", describe(exc)) from exc
        return self._record(action_id, command, latency, out)

    # -- the loop ----------------------------------------------------------------------------
    def run(self) -> Summary:
        """Run until STOP, --max-steps, the source's end, a fault or an interrupt.

        Raises only MemVLNError from ``policy.reset`` (a bad instruction: nothing was sent yet)
        and, after emitting STOP, a BaseException that is not an Exception (SystemExit, ...)."""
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
        try:
            try:
                self.policy.reset(cfg.instruction)
            except MemVLNError:
                raise
            except Exception as exc:
                raise Fault("policy_error", describe(exc), fatal=True) from exc
            while cfg.max_steps is None or self.step_index < cfg.max_steps:
                started = self.timer()
                try:
                    record = self._decide(self._read(), started)
                    self._emit(record)
                    latencies.append(record["latency_ms"]["total"])
                except SourceEnded:
                    ended = "source_ended"
                    break
                except Exception as exc:
                    fault = (
                        exc if isinstance(exc, Fault) else Fault("internal_error", describe(exc))
                    )
                    faults += 1
                    in_a_row += 1
                    self._stop(str(fault), started)
                    self.step_index += 1
                    if cfg.on_fault == "stop" or fault.fatal or in_a_row >= cfg.max_faults:
                        ended = "fault"
                        break
                    self._recover(fault)
                    continue
                in_a_row = 0
                self.step_index += 1
                if record["action_id"] == STOP_ID and not cfg.ignore_stop:
                    ended = "stop"
                    break
            if ended != "fault":
                self._check_delivery()
        except Fault as fault:  # from reset or the delivery check: outside any step
            faults += 1
            ended = "fault"
            self._stop(str(fault), self.timer())
        except KeyboardInterrupt:
            ended = "interrupted"
            self._stop("interrupted (SIGINT/SIGTERM)", self.timer())
        except MemVLNError:
            raise
        except BaseException as exc:  # SystemExit, GeneratorExit, a bug: STOP, then let it go
            self._stop(f"internal_error: {describe(exc)}", self.timer())
            raise
        finally:
            if previous is not None:
                signal.signal(signal.SIGTERM, previous)
        return Summary(
            self.step_index,
            ended,
            latencies,
            faults,
            time.perf_counter() - t_run,
            self._delivery(),
        )

    def _delivery(self) -> dict[str, dict[str, int]]:
        """What each sink that counts its deliveries (``delivery()``) sent and dropped."""
        report = {}
        for output in self.outputs:
            counts = getattr(output.target, "delivery", None)
            if callable(counts):
                try:
                    report[output.name] = dict(counts())
                except Exception:  # noqa: BLE001 - a report is not worth a fault
                    continue
        return report

    def _check_delivery(self) -> None:
        """A sink that dropped every record of a run reached nobody: that is a fault."""
        for name, counts in self._delivery().items():
            if counts.get("dropped", 0) > 0 and counts.get("sent", 0) == 0:
                raise Fault("sink_error", f"{name}: every record was dropped", fatal=True)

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
            except Exception as exc:  # the next read faults again and stops the robot again
                print(f"memvln-edge: reconnect failed: {describe(exc)}", file=self.log, flush=True)

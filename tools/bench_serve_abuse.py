"""memvln-edge serve under an abusive client: 4 robots stepping over loopback, first alone, then
while one more client does everything hostile the server must shrug off.

    python -m tools.bench_serve_abuse [--size tiny|bench] [--robots 4] [--steps 40]
                                      [--abuse-rate R] [--max-concurrent 2] [--work DIR]
                                      [--max-seconds 600] [--rate-limit R] [--rate-burst N]
                                      [--session-rate-limit R]

Builds (cached in --work) and starts ONE `memvln-edge serve --token-file` subprocess (profile cpu)
with --max-sessions robots + 2 and --max-streams robots + 2. Run A: the robots (RemotePolicy
threads, each its own session, instruction and frames) make --steps decisions each; the first (a
cold session) is not timed. Run B: the same while the abuser loops until the robots are done:
opens idle StepStreams up to --max-streams (and one past it), StartEpisode with an instruction
one byte past the server's bound and one exactly at its token bound, pyramids past
--max-resolution / --max-frames and at them, raw garbage bytes on every method, and Steps and
EndEpisodes naming the robots' session ids with wrong secrets; --abuse-rate R rounds a second
(0, the default: as fast as one client can, a flood of a few hundred calls a second). Every round
goes over a new channel (a new connection and source port: a per-connection key would start
afresh each round); the idle streams keep a channel of their own. The abuser is a process of its
own (another machine's client), robots are threads; all of them call from 127.0.0.1, so the
robots share the abuser's address (the worst case of a per-address limit: a NAT, a proxy without
--trusted-proxy). Run C: the robots alone again. Run D (--flood-seconds, 3): the abuser alone
against 4 open, idle sessions, for the server's CPU per abuser call measured directly (the idle
server's own CPU, measured as long just before, subtracted). The server runs with serve's rate-limit
defaults unless --rate-limit / --rate-burst / --session-rate-limit say otherwise (0 0: no limit,
the "before").

Reports per run the robots' steps/s (timed steps / wall time of the slowest robot) and p50/p99
round trip, the abuser's calls by status and its own CPU time, the server's CPU time (utime +
stime from /proc) over the run, and from those the server's CPU per abuser call: (server CPU of
the abused run - its robot steps x the server CPU per step of the runs alone) / abuser calls. On
one host the abuser's own client CPU competes with the robots, which a deployment (the abuser on
another machine) would not see: both are reported. Also the server's peak RSS (VmHWM) against
its memory plan (weights, base, activations and --max-sessions sessions' KV). Bounded: --steps
per robot, --max-seconds overall. Ends with one JSON line on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from tools.bench_serve import INSTRUCTIONS, build_bundle
from tools.common import tool

TOKEN = "bench-abuse-token-0123456789"


def status_mb(pid: int, key: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no {key} for pid {pid}")


def cpu_s(pid: int) -> float:
    """utime + stime of process ``pid`` (all its threads), in s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def start_server(
    bundle: Path, token_file: Path, sessions: int, streams: int, concurrent: int, rate: list[str]
):
    proc = subprocess.Popen(
        [sys.executable, "-m", "memvln_edge.cli", "serve", "--bundle", str(bundle), "--port", "0",
         "--token-file", str(token_file), "--max-sessions", str(sessions),
         "--max-streams", str(streams), "--max-concurrent", str(concurrent), *rate],
        stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )  # fmt: skip
    for line in proc.stderr:
        m = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
        if m:
            threading.Thread(target=proc.stderr.read, daemon=True).start()
            return proc, int(m[1])
    raise RuntimeError(f"serve exited ({proc.wait()}) before listening")


class RobotFailed(RuntimeError):
    """A robot's call was refused or failed: the run measures nothing."""

    def __init__(self, errors: list[str] | None) -> None:
        errors = errors or ["(no error recorded)"]
        hint = ""
        if any("session-rate-limit" in e for e in errors):
            hint = (
                "; a robot stepping faster than serve's --session-rate-limit is refused by "
                "design (a fast host and a tiny model): pass --session-rate-limit 0 or a higher one"
            )
        super().__init__(f"a robot failed ({len(errors)} errors), first: {errors[0]}{hint}")


def robot(target: str, index: int, steps: int, shape, out: dict, barrier) -> None:
    try:
        _robot(target, index, steps, shape, out, barrier)
    except Exception as exc:  # any refusal of a robot's call fails the run, named
        out.setdefault("errors", []).append(f"robot {index}: {type(exc).__name__}: {exc}")
        barrier.abort()


def _robot(target: str, index: int, steps: int, shape, out: dict, barrier) -> None:
    import io

    from memvln_edge.serve.client import RemotePolicy

    rng = np.random.default_rng(index)
    log = io.StringIO()  # the client's lines: a rate-limited Info or StartEpisode it waited out
    policy = RemotePolicy(target, token=TOKEN, deadline_ms=60_000, log=log)
    policy.reset(INSTRUCTIONS[index % len(INSTRUCTIONS)])
    policy.step(rng.integers(0, 256, shape, dtype=np.uint8))  # cold session: untimed
    out.setdefault("sessions", []).append(policy.session_id)
    barrier.wait()
    t0 = time.perf_counter()
    rtt = []
    for _ in range(steps - 1):
        rtt.append(
            policy.step(rng.integers(0, 256, shape, dtype=np.uint8)).latency_ms["round_trip"]
        )
    waits = log.getvalue().count("rate-limited; retrying")
    out[index] = {"wall_s": time.perf_counter() - t0, "rtt": rtt, "rate_waits": waits}
    policy.close()


class Abuser:
    """One client doing every hostile thing in a loop until ``stop`` is set."""

    def __init__(self, target: str, info: Any, sessions: list[str], stop: threading.Event) -> None:
        import grpc

        from memvln_edge.serve import memvln_pb2 as pb
        from memvln_edge.serve import memvln_pb2_grpc as pb_grpc

        self.grpc, self.pb, self.pb_grpc, self.target = grpc, pb, pb_grpc, target
        self.streams = grpc.insecure_channel(target)  # the idle streams' own channel
        self.stream_stub = pb_grpc.PolicyStub(self.streams)
        self.channel = None
        self.channels = 0
        self.md = (("authorization", f"Bearer {TOKEN}"),)
        self.info, self.sessions, self.stop = info, sessions, stop
        self.calls: Counter = Counter()
        self.held: list[Any] = []

    def _call(self, what: str, fn) -> Any:
        try:
            result = fn()
            self.calls[f"{what}:OK"] += 1
            return result
        except self.grpc.RpcError as exc:
            self.calls[f"{what}:{exc.code().name}"] += 1
            return None

    def _idle_streams(self) -> None:
        gate = self.stop

        def nothing():
            gate.wait(600)
            return
            yield  # pragma: no cover - a generator that sends nothing

        self.held = [c for c in self.held if not c.done()]  # ended by --stream-idle-s
        for _ in range(int(self.info.max_streams) + 1 - len(self.held)):
            call = self.stream_stub.StepStream(nothing(), metadata=self.md)
            self.held.append(call)
            threading.Thread(target=lambda c=call: self._drain(c), daemon=True).start()

    def _drain(self, call) -> None:
        try:
            for _ in call:
                pass
            self.calls["stream:OK"] += 1
        except self.grpc.RpcError as exc:
            self.calls[f"stream:{exc.code().name}"] += 1

    def _new_channel(self) -> None:
        if self.channel is not None:
            self.channel.close()
        self.channel = self.grpc.insecure_channel(self.target)
        self.stub = self.pb_grpc.PolicyStub(self.channel)
        self.channels += 1

    def round(self) -> None:
        self._new_channel()  # a new connection, a new source port
        pb, info, md = self.pb, self.info, self.md
        limit = int(info.max_instruction_tokens)
        self._idle_streams()
        for instruction in ("x" * (limit * 16 + 1), "go " * limit):
            reply = self._call(
                "instruction",
                lambda i=instruction: self.stub.StartEpisode(
                    pb.StartEpisodeRequest(instruction=i), metadata=md, timeout=30
                ),
            )
            self._end(reply)
        side, frames = int(info.max_resolution), int(info.max_frames)
        for counts, sides in (
            ([frames + 1, 0, 0], [side] * 3),
            ([1, 0, 0], [side + 32] * 3),
            ([1, 0, 0], [8192] * 3),
            ([frames, 0, 0], [side] * 3),  # the most a session may ask: admitted or over budget
        ):
            reply = self._call(
                "pyramid",
                lambda c=counts, s=sides: self.stub.StartEpisode(
                    pb.StartEpisodeRequest(
                        instruction="go", pyramid=pb.Pyramid(counts=c, resolutions=s)
                    ),
                    metadata=md,
                    timeout=30,
                ),
            )
            self._end(reply)
        for method in ("StartEpisode", "Step", "EndEpisode", "Info"):
            call = self.channel.unary_unary(f"/memvln.v1.Policy/{method}")
            self._call("garbage", lambda c=call: c(b"\xff" * 64, metadata=md, timeout=30))
        for sid in list(self.sessions):
            wrong = pb.StepRequest(session_id=sid, session_secret="x" * 32)
            self._call("wrong_secret", lambda r=wrong: self.stub.Step(r, metadata=md, timeout=30))
            end = pb.EndEpisodeRequest(session_id=sid, session_secret="")
            self._call(
                "wrong_secret", lambda r=end: self.stub.EndEpisode(r, metadata=md, timeout=30)
            )

    def _end(self, reply) -> None:
        if reply is not None:
            end = self.pb.EndEpisodeRequest(
                session_id=reply.session_id, session_secret=reply.session_secret
            )
            self._call("end", lambda: self.stub.EndEpisode(end, metadata=self.md, timeout=30))

    def run(self, rate: float = 0.0) -> None:
        period = 1.0 / rate if rate > 0 else 0.0
        while not self.stop.is_set():
            t0 = time.perf_counter()
            self.round()
            self.stop.wait(max(0.0, period - (time.perf_counter() - t0)))

    def close(self) -> None:
        for call in self.held:
            call.cancel()
        self.streams.close()
        if self.channel is not None:
            self.channel.close()


def abuser_main(target: str, rate: float) -> int:
    """The abuser as its own process (another machine's client, not a thread sharing the robots'
    interpreter): session ids on stdin, one JSON line of its calls by status on stdout once
    stdin closes."""
    import grpc

    from memvln_edge.serve import memvln_pb2 as pb
    from memvln_edge.serve import memvln_pb2_grpc as pb_grpc

    sessions = sys.stdin.readline().split()
    cpu0, t0 = time.process_time(), time.perf_counter()
    with grpc.insecure_channel(target) as ch:
        md = (("authorization", f"Bearer {TOKEN}"),)
        info = pb_grpc.PolicyStub(ch).Info(pb.InfoRequest(), metadata=md, timeout=30)
    stop = threading.Event()
    abuser = Abuser(target, info, sessions, stop)
    abuser.round()  # streams held from here on
    print("ready", flush=True)
    thread = threading.Thread(target=abuser.run, args=(rate,), daemon=True)
    thread.start()
    sys.stdin.read()  # until the robots are done
    stop.set()
    thread.join(120)
    abuser.close()
    report = {
        "calls": dict(sorted(abuser.calls.items())),
        "channels": abuser.channels,
        "cpu_s": time.process_time() - cpu0,
        "wall_s": time.perf_counter() - t0,
    }
    print(json.dumps(report), flush=True)
    return 0


def run_robots(
    target: str, n: int, steps: int, shape, abuse: bool, rate: float = 0.0, server_pid: int = 0
) -> dict:
    out: dict[Any, Any] = {}
    barrier = threading.Barrier(n + 1)
    threads = [
        threading.Thread(target=robot, args=(target, i, steps, shape, out, barrier))
        for i in range(n)
    ]
    for t in threads:
        t.start()
    abuser = None
    if abuse:  # up before the robots' timed steps: its idle streams are open throughout
        while len(out.get("sessions", ())) < n and any(t.is_alive() for t in threads):
            time.sleep(0.01)
        cpu0 = cpu_s(server_pid)  # the server's CPU from the abuser's start to its end
        abuser = subprocess.Popen(
            tool("bench_serve_abuse", "--abuser", target, "--abuse-rate", str(rate)),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        abuser.stdin.write(" ".join(out["sessions"]) + "\n")
        abuser.stdin.flush()
        if abuser.stdout.readline().strip() != "ready":
            raise RuntimeError("the abuser did not start (see stderr)")
    try:
        barrier.wait(timeout=300)  # every robot's cold step done
    except threading.BrokenBarrierError:
        raise RobotFailed(out.get("errors")) from None
    if abuser is None:
        cpu0 = cpu_s(server_pid)  # the server's CPU over the timed steps
    for t in threads:
        t.join()
    report: dict[str, Any] = {"calls": {}}
    if abuser is not None:
        out_text, _ = abuser.communicate(timeout=120)
        report = json.loads(out_text.strip().splitlines()[-1])
    server_cpu = cpu_s(server_pid) - cpu0
    if sum(1 for k in out if isinstance(k, int)) < n:
        raise RobotFailed(out.get("errors"))
    rtt = np.concatenate([out[i]["rtt"] for i in range(n)])
    wall = max(out[i]["wall_s"] for i in range(n))
    return {
        "abuse": abuse,
        "timed_steps": int(rtt.size),
        "steps_per_s": rtt.size / wall,
        "latency_ms_p50": float(np.percentile(rtt, 50)),
        "latency_ms_p99": float(np.percentile(rtt, 99)),
        "server_cpu_s": server_cpu,
        # Robots' Info/StartEpisode waits on their address's budget (their steps never wait:
        # a refused step fails the run).
        "robot_rate_waits": sum(out[i]["rate_waits"] for i in range(n)),
        "abuser_calls": report["calls"],
        "abuser_call_count": sum(report["calls"].values()),
        "abuser_channels": report.get("channels", 0),
        "abuser_cpu_s": report.get("cpu_s", 0.0),
        "abuser_wall_s": report.get("wall_s", 0.0),
    }


def flood_only(target: str, n: int, seconds: float, rate: float, server_pid: int) -> dict:
    """Run D: the abuser for ``seconds`` against ``n`` open, idle sessions, no robot stepping:
    the server's CPU per abuser call, measured directly (nothing to subtract but the idle
    server's own, measured for as long just before)."""
    from memvln_edge.serve.client import RemotePolicy

    robots = [RemotePolicy(target, token=TOKEN, deadline_ms=60_000) for _ in range(n)]
    for r in robots:
        r.reset("go to the door")
    t0, cpu0 = time.perf_counter(), cpu_s(server_pid)
    time.sleep(seconds)
    idle = (cpu_s(server_pid) - cpu0) / (time.perf_counter() - t0)
    cpu0 = cpu_s(server_pid)
    abuser = subprocess.Popen(
        tool("bench_serve_abuse", "--abuser", target, "--abuse-rate", str(rate)),
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    abuser.stdin.write(" ".join(r.session_id for r in robots) + "\n")
    abuser.stdin.flush()
    if abuser.stdout.readline().strip() != "ready":
        raise RuntimeError("the abuser did not start (see stderr)")
    time.sleep(seconds)
    out_text, _ = abuser.communicate(timeout=120)
    report = json.loads(out_text.strip().splitlines()[-1])
    server = cpu_s(server_pid) - cpu0 - idle * report["wall_s"]
    for r in robots:
        r.close()
    calls = sum(report["calls"].values())
    return {
        "seconds": report["wall_s"],
        "calls": calls,
        "calls_per_s": calls / report["wall_s"],
        "server_cpu_s": server,
        "server_cores": server / report["wall_s"],  # of this host's 2
        "server_cpu_ms_per_call": server / calls * 1000.0,
        "abuser_cores": report["cpu_s"] / report["wall_s"],
        "idle_server_cores": idle,
        "by_status": report["calls"],
    }


def memory_plan_mb(bundle: Path, sessions: int) -> float:
    from memvln_edge.bundle import Bundle
    from memvln_edge.runtime import memplan

    b = Bundle.open(bundle, verify=False)
    plan = memplan.plan(memplan.bundle_shapes(b), memplan.bundle_weights_mb(b), 0.0, b.spec.pyramid)
    return plan["total_mb"] + (sessions - 1) * plan["kv_cache_mb"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="tiny", choices=("tiny", "bench"))
    p.add_argument("--robots", type=int, default=4)
    p.add_argument("--steps", type=int, default=40, help="decisions per robot (>= 2)")
    p.add_argument("--max-concurrent", type=int, default=2)
    p.add_argument("--frame", default="120x160", help="camera frame HxW")
    p.add_argument("--work", default="runs/bench_serve")
    p.add_argument("--max-seconds", type=float, default=600.0)
    p.add_argument("--abuse-rate", type=float, default=0.0, help="abuser rounds/s (0: flat out)")
    p.add_argument(
        "--flood-seconds",
        type=float,
        default=3.0,
        help="run D: the abuser alone this long, against idle sessions (0: skip)",
    )
    p.add_argument("--rate-limit", help="serve's --rate-limit (default: serve's)")
    p.add_argument("--rate-burst", help="serve's --rate-burst (default: serve's)")
    p.add_argument("--session-rate-limit", help="serve's --session-rate-limit (default: serve's)")
    p.add_argument("--abuser", metavar="TARGET", help=argparse.SUPPRESS)  # the child process
    args = p.parse_args(argv)
    if args.abuser:
        return abuser_main(args.abuser, args.abuse_rate)
    try:
        h, w = (int(x) for x in args.frame.split("x"))
        if args.robots < 1 or args.steps < 2 or h <= 0 or w <= 0 or not args.abuse_rate >= 0:
            raise ValueError
    except ValueError:
        print(
            f"error: --robots {args.robots} / --steps {args.steps} / --frame {args.frame!r}; "
            "expected robots >= 1, steps >= 2, HxW and --abuse-rate >= 0",
            file=sys.stderr,
        )
        return 2
    from memvln_edge.hostinfo import host_description

    t_start = time.perf_counter()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    bundle = build_bundle(work, args.size, "fp32")
    token_file = work / "abuse-token"
    token_file.write_text(TOKEN + "\n")
    token_file.chmod(0o600)
    sessions = streams = args.robots + 2
    rate = []
    for flag in ("rate_limit", "rate_burst", "session_rate_limit"):
        if getattr(args, flag) is not None:
            rate += [f"--{flag.replace('_', '-')}", getattr(args, flag)]
    proc, port = start_server(bundle, token_file, sessions, streams, args.max_concurrent, rate)
    target = f"127.0.0.1:{port}"
    runs = []
    failed = None
    try:
        shape = (h, w, 3)
        run_robots(
            target, args.robots, 3, shape, False, 0.0, proc.pid
        )  # warm-up: onnxruntime's first runs
        for abuse in (False, True, False):  # undisturbed on both sides of the abused run
            if time.perf_counter() - t_start > args.max_seconds:
                print("skipped a run (over --max-seconds)", file=sys.stderr)
                continue
            r = run_robots(target, args.robots, args.steps, shape, abuse, args.abuse_rate, proc.pid)
            runs.append(r)
            print(
                f"{'abused' if abuse else 'alone '}: {r['steps_per_s']:.2f} steps/s, round trip "
                f"p50 {r['latency_ms_p50']:.1f} ms p99 {r['latency_ms_p99']:.1f} ms, server CPU "
                f"{r['server_cpu_s']:.2f} s, abuser {r['abuser_call_count']} calls "
                f"({r['abuser_cpu_s']:.2f} s CPU)",
                file=sys.stderr,
            )
        flood = None
        if args.flood_seconds > 0:
            flood = flood_only(target, args.robots, args.flood_seconds, args.abuse_rate, proc.pid)
            print(
                f"flood : {flood['calls_per_s']:.0f} calls/s, server {flood['server_cores']:.3f} "
                f"cores ({flood['server_cpu_ms_per_call']:.3f} ms a call), abuser "
                f"{flood['abuser_cores']:.2f} cores",
                file=sys.stderr,
            )
        peak = status_mb(proc.pid, "VmHWM")
    except RobotFailed as exc:
        failed = exc
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
    if failed is not None:
        print(f"error: {failed}", file=sys.stderr)
        return 1
    alone = [r for r in runs if not r["abuse"]]
    abused = [r for r in runs if r["abuse"]]
    base_rate = float(np.mean([r["steps_per_s"] for r in alone])) if alone else None
    base_p99 = float(np.mean([r["latency_ms_p99"] for r in alone])) if alone else None
    # The server's CPU a robot step costs alone; what the abused run spent beyond that is the
    # abuser's.
    per_step = (
        sum(r["server_cpu_s"] for r in alone) / sum(r["timed_steps"] for r in alone)
        if alone
        else None
    )
    per_call = None
    if abused and per_step is not None and abused[0]["abuser_call_count"]:
        a = abused[0]
        per_call = (a["server_cpu_s"] - a["timed_steps"] * per_step) / a["abuser_call_count"]
    plan = memory_plan_mb(bundle, sessions)
    summary = {
        "bench": "serve_abuse",
        "command": "python -m tools.bench_serve_abuse " + " ".join(argv or sys.argv[1:]),
        "size": args.size,
        "robots": args.robots,
        "steps_per_robot": args.steps,
        "max_concurrent": args.max_concurrent,
        "abuse_rate": args.abuse_rate,
        "serve_rate_flags": rate,
        "max_sessions": sessions,
        "max_streams": streams,
        "frame": [h, w],
        "runs": runs,
        "abused_rate_vs_alone": (
            abused[0]["steps_per_s"] / base_rate if abused and base_rate else None
        ),
        "abused_p99_vs_alone": (
            abused[0]["latency_ms_p99"] / base_p99 if abused and base_p99 else None
        ),
        "server_cpu_ms_per_robot_step": per_step * 1000.0 if per_step is not None else None,
        "server_cpu_ms_per_abuser_call": per_call * 1000.0 if per_call is not None else None,
        "abuser_calls_per_s": (
            abused[0]["abuser_call_count"] / abused[0]["abuser_wall_s"]
            if abused and abused[0]["abuser_wall_s"]
            else None
        ),
        "flood_only": flood,
        "server_peak_rss_mb": peak,
        "memory_plan_mb": plan,
        "host": host_description(),
        "wall_s": time.perf_counter() - t_start,
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

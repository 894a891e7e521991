"""Load benchmark of memvln-edge serve on loopback: 1/2/4/8 concurrent robots on one server.

    python -m tools.bench_serve [--size tiny|bench] [--precision fp32|int8] [--sessions 1,2,4,8]
                                [--steps 12] [--max-concurrent 2] [--work DIR] [--max-seconds 600]

Builds the checkpoint of --size (tiny: 2 layers, a few tokens; bench: 29.5 M parameters, 4/8/32
frames at 512/256/128 = 2,048 visual tokens) and exports it (cached in --work), starts ONE
`memvln-edge serve` subprocess (profile cpu), and for each session count N runs N client threads,
each a `run --server` robot (RemotePolicy) with its own instruction and frames, all starting
together. Each robot makes --steps decisions; the first (a cold session) is not timed. Reports
steps/s over all robots (timed steps / wall time of the slowest robot), p50/p99 of the robot's
round trip per step, the server's own time per step (p50), and the server's RSS per open session
((RSS with N sessions open after their steps - RSS idle after a warm-up) / N). Bounded: --steps
per robot and --max-seconds overall (a level that would start after it is skipped and said so).
Ends with one JSON line on stdout.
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
from pathlib import Path
from typing import Any

import numpy as np

INSTRUCTIONS = (
    "walk to the red chair.",
    "turn left at the door.",
    "go up the stairs and stop.",
    "follow the hallway to the kitchen.",
    "exit the room and wait by the plant.",
    "go past the sofa and turn right.",
    "walk forward to the window.",
    "stop at the second door on the left.",
)


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


def build_bundle(work: Path, size: str, precision: str) -> Path:
    from tools.common import bundle_once, checkpoint_once

    ckpt = checkpoint_once(work / f"{size}-ckpt", size)
    return bundle_once(ckpt, work / f"{size}-bundle-{precision}", precision, "--no-validate")


def start_server(bundle: Path, max_sessions: int, max_concurrent: int) -> tuple[Any, int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "memvln_edge.cli", "serve", "--bundle", str(bundle), "--port", "0",
         "--max-sessions", str(max_sessions), "--max-concurrent", str(max_concurrent)],
        stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )  # fmt: skip
    for line in proc.stderr:
        m = re.search(r"listening on 127\.0\.0\.1:(\d+)", line)
        if m:
            # Keep draining stderr so the server never blocks on a full pipe.
            threading.Thread(target=proc.stderr.read, daemon=True).start()
            return proc, int(m[1])
    raise RuntimeError(f"serve exited ({proc.wait()}) before listening")


def robot(target: str, index: int, steps: int, shape, out: dict, barrier, hold) -> None:
    from memvln_edge.serve.client import RemotePolicy

    rng = np.random.default_rng(index)
    policy = RemotePolicy(target, deadline_ms=120_000)
    policy.reset(INSTRUCTIONS[index % len(INSTRUCTIONS)])
    policy.step(rng.integers(0, 256, shape, dtype=np.uint8))  # cold session: untimed
    barrier.wait()
    t0 = time.perf_counter()
    rtt, server = [], []
    for _ in range(steps - 1):
        r = policy.step(rng.integers(0, 256, shape, dtype=np.uint8))
        rtt.append(r.latency_ms["round_trip"])
        server.append(r.latency_ms["server"])
    out[index] = {"wall_s": time.perf_counter() - t0, "rtt": rtt, "server": server}
    hold.wait()  # keep the session open until its RSS is read
    policy.close()


def level(target: str, pid: int, n: int, steps: int, shape, idle_mb: float) -> dict:
    out: dict[int, dict] = {}
    barrier, hold = threading.Barrier(n), threading.Event()
    threads = [
        threading.Thread(target=robot, args=(target, i, steps, shape, out, barrier, hold))
        for i in range(n)
    ]
    for t in threads:
        t.start()
    while len(out) < n and any(t.is_alive() for t in threads):
        time.sleep(0.05)
    if len(out) < n:
        hold.set()
        raise RuntimeError(f"{n - len(out)} of {n} robots failed (see stderr)")
    open_mb = rss_mb(pid)
    hold.set()
    for t in threads:
        t.join()
    rtt = np.concatenate([r["rtt"] for r in out.values()])
    server = np.concatenate([r["server"] for r in out.values()])
    wall = max(r["wall_s"] for r in out.values())
    return {
        "sessions": n,
        "timed_steps": int(rtt.size),
        "steps_per_s": rtt.size / wall,
        "latency_ms_p50": float(np.percentile(rtt, 50)),
        "latency_ms_p99": float(np.percentile(rtt, 99)),
        "server_ms_p50": float(np.percentile(server, 50)),
        "rss_mb_open": open_mb,
        "rss_mb_per_session": (open_mb - idle_mb) / n,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="tiny", choices=("tiny", "bench"))
    p.add_argument("--precision", default="fp32", choices=("fp32", "int8"))
    p.add_argument("--sessions", default="1,2,4,8")
    p.add_argument("--steps", type=int, default=12, help="decisions per robot (>= 2)")
    p.add_argument("--max-concurrent", type=int, default=2)
    p.add_argument("--frame", default="120x160", help="camera frame HxW")
    p.add_argument("--work", default="runs/bench_serve")
    p.add_argument("--max-seconds", type=float, default=600.0)
    args = p.parse_args(argv)
    try:
        levels = [int(x) for x in args.sessions.split(",")]
        h, w = (int(x) for x in args.frame.split("x"))
        assert min(levels) >= 1 and args.steps >= 2 and h > 0 and w > 0
    except (ValueError, AssertionError):
        print(
            f"error: --sessions {args.sessions!r} / --steps {args.steps} / --frame "
            f"{args.frame!r}; expected positive integers, steps >= 2 and HxW",
            file=sys.stderr,
        )
        return 2
    from memvln_edge.hostinfo import host_description

    t_start = time.perf_counter()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    bundle = build_bundle(work, args.size, args.precision)
    proc, port = start_server(bundle, max(levels), args.max_concurrent)
    target = f"127.0.0.1:{port}"
    results, skipped = [], []
    try:
        # Warm-up: the first session of a process pays onnxruntime's first runs.
        level(target, proc.pid, 1, 2, (h, w, 3), 0.0)
        idle = rss_mb(proc.pid)
        for n in levels:
            if time.perf_counter() - t_start > args.max_seconds:
                skipped.append(n)
                continue
            r = level(target, proc.pid, n, args.steps, (h, w, 3), idle)
            results.append(r)
            print(
                f"{n} sessions: {r['steps_per_s']:.2f} steps/s, round trip p50 "
                f"{r['latency_ms_p50']:.1f} ms p99 {r['latency_ms_p99']:.1f} ms (server p50 "
                f"{r['server_ms_p50']:.1f} ms), RSS {r['rss_mb_open']:.0f} MB, "
                f"{r['rss_mb_per_session']:.1f} MB per session",
                file=sys.stderr,
            )
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
    if skipped:
        print(f"skipped (over --max-seconds): {skipped}", file=sys.stderr)
    summary = {
        "bench": "serve",
        "command": "python -m tools.bench_serve " + " ".join(argv or sys.argv[1:]),
        "size": args.size,
        "precision": args.precision,
        "profile": "cpu",
        "max_concurrent": args.max_concurrent,
        "steps_per_robot": args.steps,
        "frame": [h, w],
        "rss_mb_idle": idle,
        "levels": results,
        "skipped": skipped,
        "host": host_description(),
        "wall_s": time.perf_counter() - t_start,
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

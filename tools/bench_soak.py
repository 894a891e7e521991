"""Soak benchmark: many steps of the real control loop on the bench bundle, watching for leaks.

    python -m tools.bench_soak [--work DIR] [--steps 10000] [--warmup 500] [--window 1000]
                               [--precision int8] [--profile cpu] [--counts 4,8,32]
                               [--resolutions 512,256,128]
                               [--video-frames 300] [--sample-every 100]

Builds (once, cached in --work) the bench checkpoint (`python -m tools.make_checkpoint --size bench`) and
its bundle (`memvln-export --PRECISION`), writes a panning-scene video (tools.common's
write_video) and replays it in a loop through the runtime's own video source (reopened at each
end, like a looping camera file). The policy is the one `memvln-edge run --bundle B --video V
--profile P` builds (memvln_edge.factory.make_policy: the profile's sessions, memory check and
pyramid; --counts and --resolutions override it, as a profile's [pyramid] table does),
driven by the real control loop (memvln_edge.runtime.loop.ControlLoop, --ignore-stop so the
run lasts, no deadline: a replayed file waits for the policy) into a JSONL file sink.

Every --sample-every steps it samples the process's resident memory (/proc/self/statm) and open
file descriptors (/proc/self/fd); per --window steps after --warmup it reports p50 and p99 of the
step latency (the loop's own per-step total, wall clock), of the step's CPU time (this process's
CPU seconds between two records, all threads: the work the step did, which other processes on a
shared host do not inflate the way they inflate wall time) and the host's 1-minute load average.
Pass criteria, all measured after the warm-up:

- memory: the largest RSS sample is at most 5% above the RSS at the end of the warm-up;
- descriptors: no sample has more open descriptors than the end of the warm-up;
- latency: "stable" means the last window's p99 step CPU time is at most 1.20x the first
  window's (a leak or a growing cache is more work per step and shows as a trend; one slow window
  does not fail it). The wall-clock p99 is reported beside it with the load average, and its own
  last/first ratio too, but it is not a criterion: on a shared host it follows the other jobs;
- the loop ran every step (no fault).

Last line: one JSON object; exit status 0 if every criterion passed, 1 if one failed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from memvln_edge.defaults import DEFAULT_INSTRUCTION
from memvln_edge.factory import make_policy
from memvln_edge.hostinfo import host_description
from memvln_edge.policy_spec import PolicySpec
from memvln_edge.profiles import PyramidOverride, load_profile
from memvln_edge.runtime.loop import ControlLoop, LoopConfig
from memvln_edge.sinks import JsonlSink
from memvln_edge.sources import make_source
from tools.common import bundle_once, checkpoint_once, write_video

RSS_GROWTH_LIMIT = 0.05
P99_RATIO_LIMIT = 1.20


def rss_mb() -> float:
    """Resident set size now (not the peak), from /proc/self/statm."""
    with open("/proc/self/statm") as f:
        resident_pages = int(f.read().split()[1])
    return resident_pages * os.sysconf("SC_PAGE_SIZE") / (1 << 20)


def open_fds() -> int:
    """Open file descriptors of this process (the listing's own descriptor included: constant)."""
    return len(os.listdir("/proc/self/fd"))


class SamplingSink:
    """A real sink (JSONL file) that also samples RSS and descriptors every `every` records."""

    def __init__(self, inner, every: int, log, warmup: int = 0, window: int = 0) -> None:
        self.inner, self.every, self.log = inner, every, log
        self.warmup, self.window = warmup, window
        self.latencies: list[float] = []  # wall ms per record
        self.cpu: list[float] = []  # process CPU ms between records: one step's work
        self.loads: list[float] = []  # 1-minute load average at the end of each window
        self._cpu0 = time.process_time()
        self.name = getattr(inner, "name", "file")
        self.samples: list[dict] = []
        self.t0 = time.perf_counter()
        self.count = 0

    def write(self, record: dict) -> None:
        self.inner.write(record)
        self.count += 1
        self.latencies.append(float(record["latency_ms"]["total"]))
        cpu = time.process_time()
        self.cpu.append((cpu - self._cpu0) * 1000.0)
        self._cpu0 = cpu
        done = self.count - self.warmup
        if self.window and done > 0 and done % self.window == 0:  # progress, if cut short
            self.loads.append(os.getloadavg()[0])
            (row,) = self.rows(self.count - self.window)
            print(
                f"soak: window {json.dumps(row)} rss_mb {rss_mb():.1f} fds {open_fds()}",
                file=self.log,
                flush=True,
            )
        if self.count % self.every == 0:
            sample = {
                "step": record["step"],
                "t_s": round(time.perf_counter() - self.t0, 1),
                "rss_mb": round(rss_mb(), 1),
                "fds": open_fds(),
            }
            self.samples.append(sample)
            if self.count % (self.every * 10) == 0:
                print(f"soak: {json.dumps(sample)}", file=self.log, flush=True)

    def rows(self, start: int) -> list[dict]:
        """Per window from step `start`: wall and CPU p50/p99, and the load average."""
        wall = windows(self.latencies, start, self.window)
        cpu = windows(self.cpu, start, self.window)
        first = (start - self.warmup) // self.window
        # A window still open (the short last one) takes the load average now.
        loads = (self.loads[first:] + [os.getloadavg()[0]] * len(wall))[: len(wall)]
        return [
            {"steps": w["steps"], "wall_p50_ms": w["p50"], "wall_p99_ms": w["p99"],
             "cpu_p50_ms": c["p50"], "cpu_p99_ms": c["p99"], "load_1m": round(load, 2)}
            for w, c, load in zip(wall, cpu, loads, strict=True)
        ]  # fmt: skip

    def delivery(self) -> dict[str, int]:
        return self.inner.delivery()

    def close(self) -> None:
        self.inner.close()


def build(work: Path, precision: str) -> tuple[Path, Path]:
    """The bench checkpoint and its bundle, made once (the commands other benchmarks use)."""
    ckpt = checkpoint_once(work / "bench-ckpt", "bench")
    return ckpt, bundle_once(ckpt, work / f"bundle-{precision}", precision)


def windows(values: list[float], warmup: int, size: int) -> list[dict]:
    """p50/p99 of `values` (one per step) per `size` steps after the warm-up (a short last
    window is kept only if it has at least half a window of steps)."""
    rows = []
    for start in range(warmup, len(values), size):
        chunk = np.asarray(values[start : start + size])
        if len(chunk) < max(1, size // 2):
            break
        rows.append(
            {
                "steps": [start, start + len(chunk)],
                "p50": round(float(np.percentile(chunk, 50)), 1),
                "p99": round(float(np.percentile(chunk, 99)), 1),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", default="runs/bench_soak")
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--warmup", type=int, default=500, help="steps before the baselines")
    p.add_argument("--window", type=int, default=1000, help="steps per latency window")
    p.add_argument("--sample-every", type=int, default=100)
    p.add_argument("--precision", default="int8", choices=("fp32", "fp16", "int8", "int4"))
    p.add_argument("--profile", default="cpu", help="device profile name or .toml path")
    p.add_argument("--counts", default=None, help="override the pyramid's frame counts, e.g. 2,2,8")
    p.add_argument(
        "--resolutions",
        default=None,
        help="override the pyramid's tier sides, e.g. 256,128,128 (the bundle's vision graphs)",
    )
    p.add_argument("--video-frames", type=int, default=300, help="frames before the video loops")
    args = p.parse_args(argv)
    if not (0 <= args.warmup < args.steps and args.window > 0 and args.sample_every > 0):
        print(
            "error: expected 0 <= --warmup < --steps and positive --window, --sample-every",
            file=sys.stderr,
        )
        return 2

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    _, bundle = build(work, args.precision)
    video = work / f"pan-{args.video_frames}.avi"
    if not video.is_file():
        write_video(video, args.video_frames)

    profile = load_profile(args.profile)
    override = {
        key: tuple(int(v) for v in value.split(","))
        for key, value in (("counts", args.counts), ("resolutions", args.resolutions))
        if value
    }
    if override:  # as a profile's [pyramid] table would
        profile = replace(
            profile,
            pyramid=PyramidOverride(
                **{
                    "counts": getattr(profile.pyramid, "counts", None),
                    "resolutions": getattr(profile.pyramid, "resolutions", None),
                    "variant": getattr(profile.pyramid, "variant", None),
                    **override,
                }
            ),
        )
    t_load = time.perf_counter()
    policy = make_policy(PolicySpec(bundle=str(bundle)), profile)
    load_s = time.perf_counter() - t_load
    source = make_source("video", str(video), loop=True)
    sink = SamplingSink(
        JsonlSink(work / "records.jsonl"), args.sample_every, sys.stderr, args.warmup, args.window
    )
    config = LoopConfig(
        instruction=DEFAULT_INSTRUCTION,
        max_steps=args.steps,
        ignore_stop=True,
        deadline_ms=None,
        executor=profile.executor,
    )
    print(
        f"soak: {args.steps} steps of {policy.name} on {source.name} (loop), pyramid "
        f"{policy.pyramid.counts} at {policy.pyramid.resolutions}",
        file=sys.stderr,
        flush=True,
    )
    with source:
        summary = ControlLoop(policy, source, sink, config).run()
    sink.close()

    lat = summary.latencies_ms
    rows = sink.rows(args.warmup)
    after = [s for s in sink.samples if s["step"] >= args.warmup]
    base = max(
        (s for s in sink.samples if s["step"] < args.warmup),
        key=lambda s: s["step"],
        default=after[0] if after else None,
    )
    if base is None or not after or not rows:
        print("error: too few steps after the warm-up to measure anything", file=sys.stderr)
        return 2
    rss_max = max(s["rss_mb"] for s in after)
    fds_max = max(s["fds"] for s in after)
    growth = (rss_max - base["rss_mb"]) / base["rss_mb"]
    p99s = [r["cpu_p99_ms"] for r in rows]
    ratio = p99s[-1] / p99s[0]
    wall = [r["wall_p99_ms"] for r in rows]
    checks = {
        "all_steps_ran": summary.steps == args.steps and summary.ended == "max_steps",
        "rss_growth": growth <= RSS_GROWTH_LIMIT,
        "fd_growth": fds_max <= base["fds"],
        "p99_stable": ratio <= P99_RATIO_LIMIT,
    }
    result = {
        "bench": "soak",
        "machine": host_description(),
        "command": "python -m tools.bench_soak "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "bundle": str(bundle),
        "precision": args.precision,
        "profile": profile.name,
        "pyramid": {
            "counts": list(policy.pyramid.counts),
            "resolutions": list(policy.pyramid.resolutions),
        },
        "source": f"{source.name}, {args.video_frames} frames, looped",
        "steps": summary.steps,
        "ended": summary.ended,
        "faults": summary.faults,
        "warmup_steps": args.warmup,
        "load_s": round(load_s, 1),
        "wall_s": round(summary.wall_s, 1),
        "step_ms_mean": round(float(np.mean(lat)), 1) if lat else None,
        "windows": rows,
        "rss_mb": {
            "end_of_warmup": base["rss_mb"],
            "max_after": rss_max,
            "final": after[-1]["rss_mb"],
            "growth": round(growth, 4),
        },
        "fds": {"end_of_warmup": base["fds"], "max_after": fds_max, "final": after[-1]["fds"]},
        "p99_cpu": {
            "last_over_first": round(ratio, 3),
            "max_over_min": round(max(p99s) / min(p99s), 3),
            "wall_last_over_first": round(wall[-1] / wall[0], 3),
            "wall_max_over_min": round(max(wall) / min(wall), 3),
        },
        "criteria": {
            "rss_growth_max": RSS_GROWTH_LIMIT,
            "fd_growth_max": 0,
            "cpu_p99_last_over_first_max": P99_RATIO_LIMIT,
        },
        "checks": checks,
        "passed": all(checks.values()),
        "samples": sink.samples,
    }
    print(json.dumps(result))
    return 0 if result["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""`memvln-edge profile` serially and sharded over Ray on one machine: episodes per minute, the
speed-up, and whether the results lines are the same.

    python -m tools.bench_eval [--work DIR] [--env miniworld:rooms] [--episodes 20] [--seed 0]
                               [--workers 1,2] [--max-steps 500] [--no-threads1]

Exports the shipped MiniWorld policy (memvln_edge/data/miniworld-policy) once into --work at
int8 and int4 (memvln-export's default recipes), then runs the same `memvln-edge profile`
(the shipped checkpoint as the reference, both bundles compared; fast-action timing off) as a
child process, each into a fresh --work/runs/NAME:

- `serial`: the default serial run (torch's and the cpu profile's threads: every core);
- `serial-t1`: the same at `--threads 1`, the arithmetic of a 1-CPU Ray worker;
- `ray-N` for each N of --workers: `--ray --ray-workers N` (a local Ray started by the command,
  one CPU and one thread per worker).

Each run's wall time is the whole command (interpreter, model loads, Ray's start-up and its
workers', every episode, the report), so episodes per minute are what a user waits for. Results
lines are compared with step latencies dropped: `identical_to_serial_t1` (every line the same,
logits to the last bit) and `same_actions_and_metrics_as_serial` (each step's action and
executed steps, each episode's metrics and faults). Run it under `flock /work/.bench.lock` on a
shared machine; the ratios come from one invocation. Ends with one JSON line on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from memvln_edge.defaults import SHIPPED_CHECKPOINT
from memvln_edge.evaluation.store import RESULTS_FILE
from memvln_edge.hostinfo import host_description
from tools.common import bundle_once


def worker_counts(text: str) -> list[int]:
    try:
        counts = [int(x) for x in text.split(",") if x]
    except ValueError:
        counts = []
    if not counts or min(counts) < 1:
        raise SystemExit(f"error: --workers {text!r} is not valid; expected e.g. 1,2")
    return counts


def load_lines(out: Path) -> dict[tuple[str, str, str], dict[str, Any]]:
    """results.jsonl by (kind, model, episode), step latencies dropped."""
    lines = {}
    for text in (out / RESULTS_FILE).read_text().splitlines():
        rec = json.loads(text)
        for step in rec["data"]["steps"] if rec["kind"] == "episode" else []:
            step.pop("latency_ms")
        lines[(rec["kind"], rec["model"], rec["episode_id"])] = rec
    return lines


def decisions(lines: dict) -> dict:
    """What a run decided: actions, executed steps, faults, metrics (no logits)."""
    out = {}
    for key, rec in lines.items():
        data = rec["data"]
        if rec["kind"] == "episode":
            steps = [(s["action_id"], s["low_level"], s["fault"]) for s in data["steps"]]
            out[key] = (steps, data["metrics"], data["stop_called"])
        else:
            out[key] = (data["steps"], data["agree"], data["faults"])
    return out


def run(name: str, cmd: list[str], out: Path) -> dict[str, Any]:
    shutil.rmtree(out, ignore_errors=True)
    print(f"{name}: {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr[-4000:])
        raise SystemExit(f"error: {name} exited {proc.returncode}")
    return {"wall_s": round(wall, 2), "load_after": list(os.getloadavg())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--work", type=Path, default=Path("runs/bench_eval"))
    p.add_argument("--env", default="miniworld:rooms")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=worker_counts, default=[1, 2])
    p.add_argument("--max-steps", type=int, default=500)
    p.add_argument("--no-threads1", action="store_true", help="skip the serial --threads 1 run")
    args = p.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"error: --episodes {args.episodes} is not valid; expected N >= 1")

    work = args.work.resolve()
    int8 = bundle_once(SHIPPED_CHECKPOINT, work / "miniworld-int8", "int8")
    int4 = bundle_once(SHIPPED_CHECKPOINT, work / "miniworld-int4", "int4")
    base = [sys.executable, "-m", "memvln_edge.cli", "profile", "--reference"]
    base += [str(SHIPPED_CHECKPOINT), "--bundle", str(int8), "--bundle", str(int4)]
    base += ["--env", args.env, "--episodes", str(args.episodes), "--seed", str(args.seed)]
    base += ["--max-steps", str(args.max_steps), "--fast-action-frames", "0", "--no-progress"]

    plan = [("serial", [])]
    if not args.no_threads1:
        plan.append(("serial-t1", ["--threads", "1"]))
    plan += [(f"ray-{n}", ["--ray", "--ray-workers", str(n)]) for n in args.workers]
    host = host_description()
    load_before = list(os.getloadavg())
    runs: dict[str, dict[str, Any]] = {}
    lines: dict[str, dict] = {}
    for name, extra in plan:
        out = work / "runs" / name
        runs[name] = run(name, [*base, "--out", str(out), *extra], out)
        runs[name]["episodes_per_min"] = round(60.0 * args.episodes / runs[name]["wall_s"], 2)
        lines[name] = load_lines(out)
        report = json.loads((out / "report.json").read_text())
        runs[name]["sr"] = {m: v["sr"] for m, v in report["models"].items()}

    serial = runs["serial"]["wall_s"]
    for name in runs:
        runs[name]["speedup_vs_serial"] = round(serial / runs[name]["wall_s"], 3)
        if name.startswith("ray-"):
            if "serial-t1" in lines:
                runs[name]["identical_to_serial_t1"] = lines[name] == lines["serial-t1"]
            same = decisions(lines[name]) == decisions(lines["serial"])
            runs[name]["same_actions_and_metrics_as_serial"] = same
    if "serial-t1" in lines:
        runs["serial-t1"]["identical_to_serial"] = lines["serial-t1"] == lines["serial"]
    ray_names = [n for n in runs if n.startswith("ray-")]
    scaling = None
    if len(ray_names) >= 2:
        first, last = runs[ray_names[0]]["wall_s"], runs[ray_names[-1]]["wall_s"]
        scaling = {f"{ray_names[-1]}_vs_{ray_names[0]}": round(first / last, 3)}
    print(
        json.dumps(
            {
                "bench": "eval",
                "command": "memvln-edge profile --reference SHIPPED --bundle int8 --bundle int4",
                "env": args.env,
                "episodes": args.episodes,
                "seed": args.seed,
                "max_steps": args.max_steps,
                "models": ["reference", int8.name, int4.name],
                "runs": runs,
                "ray_scaling": scaling,
                "load_before": load_before,
                "host": host,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Runtime at real size: a released Qwen3-VL geometry's bundles against transformers, from a video.

    python -m tools.bench_realsize --size 2b [--layers 28,24] [--precisions int8,int4]
                                   [--steps 5] [--work DIR] [--chunk 512] [--fast-action]

Builds (once, cached in --work) a random bf16 checkpoint of the released geometry
(tools/make_checkpoint.py --size), exports one bundle per precision with the text head (for the
fast-action table) and without validation (this measures speed and memory; export parity at real
size is tools/bench_export.py --size's), writes a
panning-scene video and decodes it with the runtime's own video source. Then each model runs in
its own child process, so each peak RSS is its own: the transformers reference (fp32, full
recompute every step) and every bundle with prefix reuse. Every model is filled with the
pyramid's 44 frames untimed (pushed into its memory: nothing is encoded yet), runs one untimed
step (which encodes every kept frame and prefills the whole sequence), then `--steps` timed steps
on the next frames: per-stage mean latency, steps/s, the ratio to the reference in this run,
tokens recomputed/reused, peak RSS and, for bundles, the runtime memory plan
(memvln_edge.runtime.memplan) beside it. `--fast-action` adds the profiler's fast-action table
(evaluation.runner.measure_fast_action: one fast-action step against 1/5/10 decoded
tokens on the same frames) for each bundle. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from tools.common import bundle_once, checkpoint_once, tool, write_video

INSTRUCTION = "go down the hallway and stop at the red box"


def read_video(path: Path) -> np.ndarray:
    """Every frame through memvln_edge.sources' video source (the CLI's --video code)."""
    from memvln_edge.sources import open_source
    from memvln_edge.sources.base import SourceEnded

    frames = []
    with open_source("video", str(path)) as src:
        while True:
            try:
                frames.append(src.read().image)
            except SourceEnded:
                break
    return np.stack(frames)


def child_main(args: argparse.Namespace) -> int:
    """One model: fill, one warm step, timed steps; one JSON line."""
    frames = np.load(args.frames_file)
    if args.kind == "reference":
        from memvln_edge.reference import ReferencePolicy

        policy = ReferencePolicy(args.model, dtype="fp32", device="cpu")
        push = policy.memory.push
    else:
        from memvln_edge.runtime.onnx_policy import FrameEntry, OnnxPolicy

        policy = OnnxPolicy(args.model, reuse=True, decoder_chunk=args.chunk)

        def push(f):
            return policy.memory.push(FrameEntry(f))

    t_load = time.perf_counter()
    policy.reset(INSTRUCTION)
    fill = args.fill
    for f in frames[:fill]:
        push(f)
    t0 = time.perf_counter()
    policy.step(frames[fill])
    warm_s = time.perf_counter() - t0
    rows = [policy.step(f) for f in frames[fill + 1 : fill + 1 + args.steps]]
    stages: dict[str, float] = {}
    for r in rows:
        for k, v in r.latency_ms.items():
            stages[k] = stages.get(k, 0.0) + v / len(rows)
    out = {
        "warm_step_s": round(warm_s, 2),
        "setup_s": round(t0 - t_load, 2),
        "steps_per_s": 1000.0 / stages["total"],
        "latency_ms_mean": {k: round(v, 1) for k, v in stages.items()},
        "tokens_recomputed": float(np.mean([r.tokens_recomputed for r in rows])),
        "tokens_reused": float(np.mean([r.tokens_reused for r in rows])),
        "actions": [r.action_id for r in rows],
    }
    if args.kind == "bundle":
        from memvln_edge.bundle import Bundle
        from memvln_edge.runtime import memplan

        b = Bundle.open(args.model, verify=False)
        out["memory_plan"] = memplan.plan(
            memplan.bundle_shapes(b), memplan.bundle_weights_mb(b), 0.0, b.spec.pyramid, args.chunk
        )
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if args.fast_action and args.kind == "bundle":
        from memvln_edge.evaluation.runner import measure_fast_action

        out["fast_action"] = measure_fast_action(policy, list(frames[-3:]), INSTRUCTION)
    print(json.dumps(out))
    return 0


def run_child(kind: str, model: Path, frames_file: Path, args) -> dict:
    cmd = tool("bench_realsize", "--child", kind, "--model", str(model),
                "--frames-file", str(frames_file), "--fill", str(args.fill), "--steps", str(args.steps),
                "--chunk", str(args.chunk)) + (["--fast-action"] if args.fast_action else [])  # fmt: skip
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        return {"rc": proc.returncode, "error": tail}
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    return res


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", choices=("2b", "4b", "8b"), default="2b")
    p.add_argument("--layers", default="", help="TEXT,VISION layers to cut to (default: full)")
    p.add_argument("--precisions", default="int8,int4")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--fill", type=int, default=44, help="frames pushed untimed (44 fills 4/8/32)")
    p.add_argument(
        "--chunk", type=int, default=512, help="decoder prefill chunk (the cpu profile's)"
    )
    p.add_argument("--work", type=Path, default=Path("runs/bench_realsize"))
    p.add_argument("--fast-action", action="store_true")
    p.add_argument("--no-reference", action="store_true", help="bundles only (no ratio)")
    p.add_argument("--child", choices=("reference", "bundle"), help=argparse.SUPPRESS)
    p.add_argument("--model", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--frames-file", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        args.kind = args.child
        return child_main(args)
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    layers = [x for x in args.layers.split(",") if x]
    name = f"ckpt_{args.size}" + ("_" + "x".join(layers) if layers else "")
    cut = ["--text-layers", layers[0], "--vision-layers", layers[1]] if layers else []
    ckpt = checkpoint_once(work / name, args.size, *cut)
    precisions = [x for x in args.precisions.split(",") if x]
    export_s = {}
    for prec in precisions:
        out = work / f"{name}_{prec}"
        if not (out / "manifest.json").exists():
            t0 = time.perf_counter()
            bundle_once(ckpt, out, prec, "--text-head", "--no-validate", "--quiet")
            export_s[prec] = round(time.perf_counter() - t0, 1)
    video = work / "pan.avi"
    n = args.fill + 1 + args.steps
    write_video(video, n)
    frames = read_video(video)
    if len(frames) < n:
        print(f"error: {video}: decoded {len(frames)} frames; expected {n}", file=sys.stderr)
        return 2
    frames_file = work / "frames.npy"
    np.save(frames_file, frames)
    models = {}
    if not args.no_reference:
        print("reference ...", file=sys.stderr, flush=True)
        models["reference-fp32"] = run_child("reference", ckpt, frames_file, args)
    for prec in precisions:
        print(f"bundle {prec} ...", file=sys.stderr, flush=True)
        key = f"onnx-{prec}-reuse" + (f"-chunk{args.chunk}" if args.chunk else "")
        models[key] = run_child("bundle", work / f"{name}_{prec}", frames_file, args)
    ref = models.get("reference-fp32", {})
    for res in models.values():
        if "steps_per_s" in res and "steps_per_s" in ref:
            res["speedup_vs_reference"] = res["steps_per_s"] / ref["steps_per_s"]
            res["rss_vs_reference"] = res["peak_rss_mb"] / ref["peak_rss_mb"]
            res["agreement_with_reference"] = float(
                np.mean(np.array(res["actions"]) == np.array(ref["actions"]))
            )
        if "memory_plan" in res:
            res["plan_over_rss"] = res["memory_plan"]["total_mb"] / res["peak_rss_mb"]
    from memvln_edge.hostinfo import host_description

    summary = {
        "bench": "realsize",
        "size": args.size,
        "layers": layers or "full",
        "machine": host_description(),
        "video": f"{video.name}: {len(frames)} frames 320x240, decoded by the runtime's video source",
        "fill": args.fill,
        "timed_steps": args.steps,
        "decoder_chunk": args.chunk,
        "export_s": export_s,
        "models": models,
    }
    for key, res in models.items():
        print(
            f"{key}: {json.dumps({k: v for k, v in res.items() if k != 'memory_plan'})}",
            file=sys.stderr,
        )
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Per-operator kernel time of one bundle's decoder step, from onnxruntime's own profiler.

    python -m tools.profile_decoder BUNDLE [--new 1622] [--past 380] [--chunks 1] [--threads 2]
                                           [--runs 5] [--kv copied|in-place|both|runtime]

Feeds random inputs of the bench shapes (NEW tokens after PAST cached ones, every new token
visual, so DeepStack runs) through the runtime's DecoderRunner, optionally as --chunks equal
calls like OnnxPolicy's decoder_chunk, warms up once, then times --runs full prefills and sums
onnxruntime's per-node kernel times by operator type. Prints a table on stderr and ends with ONE JSON line on stdout. Random inputs: the
timing does not depend on the values, but nothing here says anything about accuracy.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("--new", type=int, default=1622, help="new tokens per step")
    parser.add_argument("--past", type=int, default=380, help="reused (cached) tokens")
    parser.add_argument("--chunks", type=int, default=1, help="equal decoder calls per step")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    parser.add_argument("--runs", type=int, default=5, help="timed steps after one warm-up")
    parser.add_argument(
        "--kv",
        choices=("copied", "in-place", "both", "runtime"),
        default="copied",
        help="the past KV fed as arrays (copied into each present), held in one KVArena that "
        "GroupQueryAttention reads and writes in place (fused bundles), both, taking turns, or "
        "as OnnxPolicy holds it for this bundle (in place where fused)",
    )
    parser.add_argument(
        "--no-profile",
        action="store_true",
        help="time the steps only, with onnxruntime's profiler off (its per-node events cost a "
        "one-token step about a tenth; the JSON line then has no ops table)",
    )
    args = parser.parse_args(argv)
    for key in ("new", "chunks", "threads", "runs"):
        if getattr(args, key) < 1:
            print(f"error: --{key} {getattr(args, key)}; expected >= 1", file=sys.stderr)
            return 2
    if args.past < 0 or args.chunks > args.new:
        print(f"error: --past >= 0 and --chunks <= --new expected; got {args}", file=sys.stderr)
        return 2

    import onnxruntime as ort

    from memvln_edge.bundle import Bundle
    from memvln_edge.errors import MemVLNError
    from memvln_edge.runtime.decoder import (
        DecoderRunner,
        KVArena,
        kv_in_place_by_default,
        last_layer_fused,
    )
    from memvln_edge.runtime.sessions import EXACT_U8S8, exact_u8s8_needed

    try:
        bundle = Bundle.open(args.bundle)
    except MemVLNError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    d = bundle.dims
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = args.threads
    opts.enable_profiling = not args.no_profile
    if opts.enable_profiling:
        opts.profile_file_prefix = str(Path(tempfile.mkdtemp(prefix="memvln-profile-")) / "decoder")
    opts.log_severity_level = 3
    if exact_u8s8_needed():  # as the runtime's sessions (8-bit int8 weights, no VNNI)
        opts.add_session_config_entry(*EXACT_U8S8)
    sess = ort.InferenceSession(
        str(bundle.graph_path("decoder")), opts, providers=["CPUExecutionProvider"]
    )
    runner = DecoderRunner(sess)
    rng = np.random.default_rng(0)
    embeds = rng.standard_normal((args.new, d.hidden_size), dtype=np.float32) * 0.1
    deep = rng.standard_normal((d.num_deepstack, args.new, d.hidden_size), dtype=np.float32) * 0.1
    kv_shape = (1, d.num_kv_heads, args.past, d.head_dim)

    def kv() -> np.ndarray:
        return rng.standard_normal(kv_shape, dtype=np.float32).astype(runner.float_type)

    past = [(kv(), kv()) for _ in range(d.num_layers)]
    positions = np.tile(np.arange(args.past, args.past + args.new)[None], (3, 1))
    visual = np.ones(args.new, dtype=bool)

    kv = args.kv
    if kv == "runtime":
        kv = "in-place" if kv_in_place_by_default(bundle.manifest.optimizer, False) else "copied"
    modes = ("copied", "in-place") if kv == "both" else (kv,)
    arena = None
    if "in-place" in modes:
        if bundle.manifest.optimizer.get("attention") != "fused":
            print("error: --kv in-place needs a fused-attention bundle", file=sys.stderr)
            return 2
        runner.share_kv(last_layer_fused(bundle.manifest.optimizer))
        arena = KVArena(runner, args.past + args.new)
        for i, (k, v) in enumerate(past):
            arena.put(i, 0, k, v)

    def step(mode: str) -> None:
        if mode == "copied":
            runner.prefill(embeds, positions, visual, deep, past, calls=args.chunks)
        else:
            arena.length = args.past
            runner.prefill_in(arena, embeds, positions, visual, deep, calls=args.chunks)

    for mode in modes:
        step(mode)
    times: dict[str, list[float]] = {m: [] for m in modes}
    for _ in range(args.runs):
        for mode in modes:  # taking turns
            t0 = time.perf_counter()
            step(mode)
            times[mode].append((time.perf_counter() - t0) * 1000.0)
    events = [] if args.no_profile else json.loads(Path(sess.end_profiling()).read_text())
    per_op: collections.Counter = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            per_op[e["args"]["op_name"]] += e["dur"]
    total = sum(per_op.values()) or 1
    steps = (args.runs + 1) * len(modes)  # the profiler also saw the warm-ups
    table = {
        op: {"ms_per_step": us / steps / 1000.0, "share": us / total}
        for op, us in per_op.most_common()
    }
    for op, row in list(table.items())[:12]:
        print(f"{op:32s} {row['ms_per_step']:8.1f} ms  {100 * row['share']:5.1f}%", file=sys.stderr)
    print(
        json.dumps(
            {
                "bench": "profile_decoder",
                "bundle": str(args.bundle),
                "precision": bundle.precision,
                "new": args.new,
                "past": args.past,
                "chunks": args.chunks,
                "threads": args.threads,
                "kv": kv,
                "step_ms_median": float(np.median(times[modes[0]])),
                "step_ms_min": float(np.min(times[modes[0]])),
                "step_ms": {
                    m: {"median": float(np.median(t)), "min": float(np.min(t))}
                    for m, t in times.items()
                },
                "profiled": not args.no_profile,
                "ops": None if args.no_profile else table,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

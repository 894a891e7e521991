"""What a float16 decoder costs a CPU session, per onnxruntime setting (docs/export.md,
"Validating fp16 graphs").

    python -m tools.bench_fp16_sessions BUNDLE [--tokens 512] [--threads 2]

Each setting in a child process of its own: the runtime's (graph optimisation "all"),
optimisation off in default order, and export validation's (off, priority order). Each opens
BUNDLE's decoder, then runs one prefill of --tokens random visual tokens; reported: RSS added
by opening the session, the peak RSS above the start, the call's time, and the action logits'
SQNR against the runtime's setting. Ends with ONE JSON line.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

from tools.common import tool

SETTINGS = {"runtime": ("all", "default"), "off": ("disable", "default"),
            "validation": ("disable", "priority")}  # fmt: skip


def _rss_mib() -> int:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) // 1024 for line in f if line.startswith("VmRSS"))


def child(bundle: Path, setting: str, tokens: int, threads: int) -> dict:
    import numpy as np

    from memvln_edge import bundle as B
    from memvln_edge.runtime.decoder import DecoderRunner
    from memvln_edge.runtime.sessions import SessionConfig, make_session
    from memvln_export.budget import keep_large_allocations_mapped

    keep_large_allocations_mapped()  # as the export's process
    b = B.Bundle.open(bundle)
    level, order = SETTINGS[setting]
    config = SessionConfig(intra_op_threads=threads, inter_op_threads=1, cpu_mem_arena=False,
                           graph_optimization=level, execution_order=order)  # fmt: skip
    start = _rss_mib()
    runner = DecoderRunner(make_session(b.graph_path("decoder"), config))
    opened = _rss_mib()
    d, rng = b.dims, np.random.default_rng(0)
    embeds = rng.standard_normal((tokens, d.hidden_size), dtype=np.float32) * 0.02
    deep = rng.standard_normal((d.num_deepstack, tokens, d.hidden_size), dtype=np.float32) * 0.02
    positions = np.tile(np.arange(tokens)[None], (3, 1))
    t0 = time.perf_counter()
    out = runner.prefill(embeds, positions, np.ones(tokens, bool), deep, runner.empty_kv())
    ms = (time.perf_counter() - t0) * 1000.0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024
    return {"open_mib": opened - start, "peak_above_start_mib": peak - start, "prefill_ms": ms,
            "logits": np.asarray(out.action_logits, np.float64).ravel().tolist()}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("--tokens", type=int, default=512)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--child", choices=tuple(SETTINGS), help=argparse.SUPPRESS)
    a = parser.parse_args(argv)
    if not (a.bundle / "manifest.json").is_file() or a.tokens < 1 or a.threads < 1:
        print(f"bench_fp16_sessions: {a.bundle}: expected a bundle directory, --tokens and "
              "--threads >= 1", file=sys.stderr)  # fmt: skip
        return 2
    if a.child:
        print(json.dumps(child(a.bundle, a.child, a.tokens, a.threads)))
        return 0
    import numpy as np

    from memvln_edge.hostinfo import host_description

    out: dict = {"bench": "bench_fp16_sessions", "bundle": str(a.bundle), "tokens": a.tokens}
    for setting in SETTINGS:
        cmd = tool("bench_fp16_sessions", str(a.bundle), "--tokens", str(a.tokens),
                   "--threads", str(a.threads), "--child", setting)  # fmt: skip
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            print(f"bench_fp16_sessions: {setting}: {proc.stderr.strip()[-300:]}", file=sys.stderr)
            return 1
        out[setting] = json.loads(proc.stdout.strip().splitlines()[-1])
    ref = np.asarray(out["runtime"]["logits"])
    for setting in SETTINGS:
        noise = float(np.sum((np.asarray(out[setting]["logits"]) - ref) ** 2))
        sqnr = None if noise == 0 else float(10 * np.log10(np.sum(ref**2) / noise))
        out[setting]["sqnr_db_vs_runtime"] = sqnr
    out["host"] = host_description()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

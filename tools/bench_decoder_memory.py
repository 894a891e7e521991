"""Memory of a bundle's decoder over an episode of growing sequences, with and without
onnxruntime's CPU arena (what export validation's decoder phase does to its process).

    python -m tools.bench_decoder_memory BUNDLE [--steps 6] [--threads 2]

Each setting runs in a child process of its own: OnnxPolicy (vision included) stepped on
seeded random 480x640 frames, each step followed by a full prefill of its sequence and one
appended token, as memvln_export.validate's decoder phase does; the peak RSS after every step.
Ends with ONE JSON line: per setting the tokens and peak MiB of each step, and the host.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
from pathlib import Path

from tools.common import tool


def child(bundle: Path, arena: bool, steps: int, threads: int) -> dict:
    import numpy as np

    from memvln_edge import bundle as B
    from memvln_edge.runtime.onnx_policy import OnnxPolicy
    from memvln_edge.runtime.sessions import SessionConfig

    config = SessionConfig(intra_op_threads=threads, inter_op_threads=1, cpu_mem_arena=arena)
    policy = OnnxPolicy(B.Bundle.open(bundle), config)
    rng = np.random.default_rng(0)
    policy.reset("walk past the red chair and stop at the door")
    rows = []
    for _ in range(steps):
        policy.step(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8))
        full = policy.prefill()
        token = policy.embed_table[[int(policy.bundle.action_token_ids[0])]]
        policy.runner.one_token(token, policy.sequence.next_position, full.presents)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024
        rows.append({"tokens": len(policy.sequence), "peak_mib": peak})
    return {"arena": arena, "steps": rows}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("bundle", type=Path)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--child", choices=("on", "off"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if not (args.bundle / "manifest.json").is_file() or args.steps < 1:
        print(f"bench_decoder_memory: {args.bundle}: expected a bundle directory and --steps >= 1",
              file=sys.stderr)  # fmt: skip
        return 2
    if args.child:
        print(json.dumps(child(args.bundle, args.child == "on", args.steps, args.threads)))
        return 0
    from memvln_edge.hostinfo import host_description

    out = {"bundle": str(args.bundle), "host": host_description()}
    for setting in ("on", "off"):
        cmd = tool("bench_decoder_memory", str(args.bundle), "--steps", str(args.steps),
                   "--threads", str(args.threads), "--child", setting)  # fmt: skip
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            print(f"bench_decoder_memory: arena {setting}: {proc.stderr.strip()[-300:]}",
                  file=sys.stderr)  # fmt: skip
            return 1
        out[f"arena_{setting}"] = json.loads(proc.stdout.strip().splitlines()[-1])["steps"]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

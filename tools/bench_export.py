"""Benchmark memvln-export: export time, peak RSS, bundle size and parity per precision.

    python -m tools.bench_export [--ckpt DIR] [--precisions fp32,int8,int4,fp16] [--work DIR]
    python -m tools.bench_export --size 2b|4b|8b [--layers 4,6] [--precisions int4,int8]
                                 [--export-args '--validation-frames 1,1,2'] [--work DIR]

Each export runs in its own child process (`python -m memvln_export.cli`), whose peak RSS is
its ru_maxrss from os.wait4. Without --ckpt the "bench" checkpoint (about 27M parameters, 4/8/32
frames at 512/256/128) is built first. --size writes (once, kept in --work) a random bf16
checkpoint of a released Qwen3-VL geometry with tools/make_checkpoint.py and reports, per
precision, export time, peak RSS (validation included) against the checkpoint's bytes, and the
bytes of every bundle file. Last line: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tools.common import tool


class _Child:
    """Popen that keeps the rusage of the waited child (Popen.wait discards it)."""

    def __init__(self, cmd: list[str]) -> None:
        self.t0 = time.perf_counter()
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)

    def finish(self) -> tuple[int, float, int, str, str]:
        out = self.proc.stdout.read().decode()
        err = self.proc.stderr.read().decode()
        _, status, usage = os.wait4(self.proc.pid, 0)
        self.proc.returncode = os.waitstatus_to_exitcode(status)
        tail = err.strip().splitlines()[-1] if err.strip() else ""
        return (
            self.proc.returncode,
            time.perf_counter() - self.t0,
            usage.ru_maxrss * 1024,
            out,
            tail,
        )


def child(cmd: list[str]) -> tuple[int, float, int, str, str]:
    return _Child(cmd).finish()


def dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def parity_summary(bundle: Path) -> dict:
    m = json.loads((bundle / "manifest.json").read_text())
    p = m["parity"]
    metrics = p.get("metrics", {})
    pick = {
        k: {"max_rel": v["max_rel"], "sqnr_db": v["sqnr_db"]}
        for k, v in metrics.items()
        if k.endswith(("action_logits", "last_hidden_state", "image_embeds"))
    }
    return {
        "passed": p.get("passed"),
        "agreement": p.get("agreement", {}).get("rate"),
        "metrics": pick,
    }


def bench(ckpt: Path, work: Path, precisions: list[str]) -> dict:
    """One export per item; an item is a precision, optionally with memvln-export arguments
    ("int4 --block-size 128"), so variants of one precision compare in one run."""
    results = {}
    for item in precisions:
        prec, *extra = item.split()
        label = "_".join(item.replace("--", "").replace(",", "+").split())
        out = work / f"bundle_{label}"
        cmd = [
            sys.executable,
            "-m",
            "memvln_export.cli",
            "--ckpt",
            str(ckpt),
            "--out",
            str(out),
            f"--{prec}",
            "--quiet",
            "--overwrite",
            *extra,
        ]
        rc, secs, rss, _, tail = child(cmd)
        row = {"rc": rc, "export_s": round(secs, 1), "peak_rss_mb": round(rss / 2**20, 1)}
        if rc == 0:
            row["bundle_mb"] = round(dir_bytes(out) / 2**20, 2)
            row["parity"] = parity_summary(out)
        else:
            row["error"] = tail
        results[item] = row
        print(f"{item}: {json.dumps(row)}", file=sys.stderr, flush=True)
    return results


def graph_sizes(bundle: Path) -> dict[str, int]:
    """Bytes per bundle file (graphs, their external data, embeddings)."""
    return {p.name: p.stat().st_size for p in sorted(bundle.iterdir()) if p.is_file()}


def estimate(ckpt: Path, precision: str, extra: list[str]) -> float:
    """The exporter's own memory plan (GiB) for these arguments, computed as it does."""
    from memvln_edge.checkpoint import load_checkpoint
    from memvln_export.cli import export_options
    from memvln_export.writer import plan_memory

    opts = export_options(["--ckpt", str(ckpt), "--out", "/nonexistent", f"--{precision}", *extra])
    return round(plan_memory(load_checkpoint(ckpt), opts).needed_bytes / 2**30, 2)


def bench_size(
    work: Path, size: str, layers: list[str], precisions: list[str], extra: list[str]
) -> dict:
    """A released geometry (tools/make_checkpoint.py --size), exported at each precision."""
    ckpt = work / (f"ckpt_{size}" + ("_" + "x".join(layers) if layers else ""))
    make = tool("make_checkpoint", str(ckpt), "--size", size)
    if layers:
        make += ["--text-layers", layers[0], "--vision-layers", layers[1]]
    build_s = 0.0
    if not (ckpt / "config.json").exists():
        rc, build_s, rss, _, tail = child(make)
        if rc != 0:
            return {"error": f"make_checkpoint: {tail}"}
    ckpt_bytes = sum(p.stat().st_size for p in ckpt.glob("*.safetensors"))
    rows = {}
    for prec in precisions:
        out = work / f"bundle_{size}_{prec}"
        # --force: a failed parity gate is a result to report, with the bundle's sizes
        cmd = [sys.executable, "-m", "memvln_export.cli", "--ckpt", str(ckpt), "--out", str(out),
               f"--{prec}", "--overwrite", "--quiet", "--force", *extra]  # fmt: skip
        plan = estimate(ckpt, prec, extra)
        rc, secs, rss, _, tail = child(cmd)
        row = {
            "rc": rc,
            "export_s": round(secs, 1),
            "peak_rss_gb": round(rss / 2**30, 2),
            "rss_over_ckpt": round(rss / ckpt_bytes, 3),
            "plan_gb": plan,
            "plan_over_measured": round(plan * 2**30 / rss, 3) if rss else None,
        }
        if rc == 0:
            sizes = graph_sizes(out)
            row["bundle_gb"] = round(sum(sizes.values()) / 2**30, 3)
            row["bundle_over_ckpt"] = round(sum(sizes.values()) / ckpt_bytes, 3)
            row["files_mb"] = {k: round(v / 2**20, 1) for k, v in sizes.items()}
            row["parity"] = parity_summary(out)
        else:
            row["error"] = tail
        rows[prec] = row
        print(f"{size} {prec}: {json.dumps(row)}", file=sys.stderr, flush=True)
    return {
        "ckpt": str(ckpt),
        "ckpt_gb": round(ckpt_bytes / 2**30, 3),
        "ckpt_build_s": round(build_s, 1),
        "extra_args": extra,
        "exports": rows,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--ckpt", type=Path, help="checkpoint to export (default: build the bench checkpoint)"
    )
    ap.add_argument(
        "--precisions",
        default="fp32,int8,int4,fp16",
        help="comma (or, when an item holds commas, semicolon) list of precisions, each optionally "
        "with export arguments, e.g. 'int4;int4 --block-size 128;int4 --keep-fp first,last' "
        "(with --ckpt or the bench checkpoint)",
    )
    ap.add_argument("--work", type=Path, help="working directory (default: a temp dir)")
    ap.add_argument(
        "--size",
        choices=("2b", "4b", "8b"),
        help="a released Qwen3-VL geometry (random bf16 weights) instead of the bench checkpoint",
    )
    ap.add_argument("--layers", default="", help="with --size: cut to TEXT,VISION layers, e.g. 4,6")
    ap.add_argument(
        "--export-args",
        default="",
        help="extra memvln-export arguments for every export, e.g. '--validation-frames 1,1,2'",
    )
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="memvln-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    sep = ";" if ";" in args.precisions else ","  # ';' when an item's arguments hold commas
    precisions = [p.strip() for p in args.precisions.split(sep) if p.strip()]
    if args.size:
        layers = [x for x in args.layers.split(",") if x]
        result = {
            "size": args.size,
            **bench_size(work, args.size, layers, precisions, args.export_args.split()),
        }
    else:
        ckpt = args.ckpt
        build_s = 0.0
        if ckpt is None:
            ckpt = work / "bench_ckpt"
            if not ckpt.exists():
                t0 = time.perf_counter()
                from memvln_export.tiny import make_checkpoint

                make_checkpoint(ckpt, size="bench", seed=0)
                build_s = time.perf_counter() - t0
        result = {
            "ckpt": str(ckpt),
            "ckpt_build_s": round(build_s, 1),
            "exports": bench(ckpt, work, precisions),
        }
    from memvln_edge.hostinfo import host_description

    result["machine"] = host_description()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

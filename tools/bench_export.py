"""Benchmark memvln-export: export time, peak RSS, bundle size and parity per precision.

    python tools/bench_export.py [--ckpt DIR] [--precisions fp32,int8,int4,fp16] [--work DIR]
    python tools/bench_export.py --big [--work DIR]

Each export runs in its own child process (`python -m memvln_export.cli`), whose peak RSS is
its ru_maxrss from os.wait4. Without --ckpt the "bench" checkpoint (about 27M parameters, 4/8/32
frames at 512/256/128) is built first. --big instead writes a random checkpoint whose weights
exceed 2 GB (config built directly, tokenizer taken from a tiny checkpoint), exports it in fp32
with external data and reports export peak RSS / fp32 weight bytes (target < 2.5). The big run
exports with validation off: its reference model and sessions would add two more copies of the
weights, which is the validation's footprint, not the exporter's. Last line: one JSON object.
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

BIG_TEXT = dict(
    hidden_size=2048,
    intermediate_size=6144,
    num_hidden_layers=12,
    num_attention_heads=16,
    num_key_value_heads=8,
    head_dim=128,
    max_position_embeddings=32768,
    rope_parameters={
        "rope_type": "default",
        "rope_theta": 500000.0,
        "mrope_section": [24, 20, 20],
        "mrope_interleaved": True,
    },
)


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
        if k.endswith("action_logits") or k.endswith("image_embeds")
    }
    return {
        "passed": p.get("passed"),
        "agreement": p.get("agreement", {}).get("rate"),
        "metrics": pick,
    }


def bench(ckpt: Path, work: Path, precisions: list[str]) -> dict:
    results = {}
    for prec in precisions:
        out = work / f"bundle_{prec}"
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
        ]
        rc, secs, rss, _, tail = child(cmd)
        row = {"rc": rc, "export_s": round(secs, 1), "peak_rss_mb": round(rss / 2**20, 1)}
        if rc == 0:
            row["bundle_mb"] = round(dir_bytes(out) / 2**20, 2)
            row["parity"] = parity_summary(out)
        else:
            row["error"] = tail
        results[prec] = row
        print(f"{prec}: {json.dumps(row)}", file=sys.stderr, flush=True)
    return results


def make_big_checkpoint(out: Path) -> int:
    """A random >2 GB Qwen3-VL checkpoint (tiny vision, big text); returns fp32 weight bytes."""
    import torch
    from safetensors.torch import save_file
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    from memvln_export.tiny import SIZES, make_checkpoint, write_json

    make_checkpoint(out, size="tiny", seed=0)  # tokenizer, memvln.json, preprocessor config
    cfg = json.loads((out / "config.json").read_text())
    vocab = cfg["text_config"]["vocab_size"]
    config = Qwen3VLConfig(
        text_config=dict(BIG_TEXT, vocab_size=vocab, rms_norm_eps=1e-6, hidden_act="silu"),
        vision_config=dict(SIZES["tiny"].vision, hidden_act="gelu_pytorch_tanh"),
        image_token_id=cfg["image_token_id"],
        video_token_id=cfg["video_token_id"],
        vision_start_token_id=cfg["vision_start_token_id"],
        vision_end_token_id=cfg["vision_end_token_id"],
        tie_word_embeddings=False,
    )
    with torch.device("meta"):
        shapes = {
            k: v.shape for k, v in Qwen3VLForConditionalGeneration(config).state_dict().items()
        }
    (out / "model.safetensors").unlink()
    gen = torch.Generator().manual_seed(0)
    total, shard, index, n = 0, {}, {}, 0

    def flush():
        nonlocal shard, n
        name = f"model-{n:05d}.safetensors"
        save_file(shard, str(out / name), metadata={"format": "pt"})
        index.update({k: name for k in shard})
        shard, n = {}, n + 1

    for key, shape in shapes.items():
        t = (
            torch.ones(shape)
            if key.endswith("norm.weight")
            else torch.randn(shape, generator=gen) * 0.02
        )
        shard[key] = t
        total += t.numel() * 4
        if sum(v.numel() for v in shard.values()) * 4 > 1 << 30:
            flush()
    if shard:
        flush()
    write_json(
        out / "model.safetensors.index.json",
        {"metadata": {"total_size": total}, "weight_map": index},
    )
    cfg_out = config.to_dict()
    cfg_out["dtype"] = "float32"
    write_json(out / "config.json", cfg_out)
    return total


BIG_EXPORT = """
import sys
from pathlib import Path
from memvln_export.quantize import QuantConfig
from memvln_export.writer import ExportOptions, export_bundle
export_bundle(ExportOptions(Path(sys.argv[1]), Path(sys.argv[2]), QuantConfig("fp32"), overwrite=True, validate=False))
"""


def bench_big(work: Path) -> dict:
    ckpt = work / "big_ckpt"
    if not (ckpt / "model.safetensors.index.json").exists():
        if ckpt.exists():
            import shutil

            shutil.rmtree(ckpt)
        make_big_checkpoint(ckpt)
    weight_bytes = sum(p.stat().st_size for p in ckpt.glob("model-*.safetensors"))
    out = work / "big_bundle"
    rc, secs, rss, _, tail = child([sys.executable, "-c", BIG_EXPORT, str(ckpt), str(out)])
    row = {
        "rc": rc,
        "export_s": round(secs, 1),
        "peak_rss_gb": round(rss / 2**30, 2),
        "weights_gb": round(weight_bytes / 2**30, 2),
        "rss_over_weights": round(rss / weight_bytes, 2),
    }
    if rc == 0:
        row["bundle_gb"] = round(dir_bytes(out) / 2**30, 2)
        row["external_data"] = sorted(p.name for p in out.glob("*.data"))
    else:
        row["error"] = tail
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--ckpt", type=Path, help="checkpoint to export (default: build the bench checkpoint)"
    )
    ap.add_argument("--precisions", default="fp32,int8,int4,fp16")
    ap.add_argument("--work", type=Path, help="working directory (default: a temp dir)")
    ap.add_argument(
        "--big", action="store_true", help="the >2 GB external-data fp32 export instead"
    )
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="memvln-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    if args.big:
        result = {"big": bench_big(work)}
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
            "exports": bench(ckpt, work, [p for p in args.precisions.split(",") if p]),
        }
    from memvln_edge.hostinfo import host_description

    result["machine"] = host_description()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""llama.cpp beside our runtime on the same checkpoint, taking turns, several rounds (issue 28).

    python tools/bench_peers.py --ckpt runs/ck2b_tf --llama-dir LLAMA_CPP \
        --bundle tok=runs/b2b_tf_tok_w7 --bundle int4=runs/b2b_tf_i4m_rtn-asym [--rounds 2]

Converts the checkpoint with llama.cpp's own convert_hf_to_gguf.py (text f16 and --mmproj f16)
and llama-quantize (Q8_0, Q4_0, both --pure so the tied output matrix is quantised too), cached
under --work/<checkpoint>-<digest> so reruns skip it. The converter runs from a copy under the
cache with one change: a random checkpoint's tokenizer hash registered as the "qwen2" pre-tokenizer.
Then, each round, llama.cpp and ours alternate on (a) a 2,300-token prefill, (b) one token at
2,300 context (llama-bench; ours through tools/profile_decoder.py), (c) the vision tower on one
512 px image (llama-mtmd-cli's encode line; ours: BUNDLE/vision.onnx through the runtime's
preprocess and session code). Benchmark-only dependencies: sentencepiece (the `peers` extra).
Progress on stderr; the last stdout line is one JSON object. A ratio is llama.cpp's tokens/s
(or images/s) over ours: above 1 means llama.cpp is faster.
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
QUANTS = ("Q8_0", "Q4_0")
PREFILL, DEPTH, THREADS = 2300, 2300, 2
ENCODE_RE = re.compile(r"(?:batch encoding done|slice encoded) in (\d+) ms")


def log(msg: str) -> None:
    print(f"[bench_peers {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def run(cmd: list, timeout: float = 900) -> str:
    log(" ".join(map(str, cmd)))
    p = subprocess.run(list(map(str, cmd)), capture_output=True, text=True, timeout=timeout)
    if p.returncode != 0:
        raise RuntimeError(f"{cmd[0]} exited {p.returncode}: {p.stderr.strip()[-600:]}")
    return p.stdout + p.stderr


def ckpt_digest(ckpt: Path) -> str:
    h = hashlib.sha256((ckpt / "config.json").read_bytes())
    for f in sorted(ckpt.glob("*.safetensors")):
        h.update(f"{f.name}:{f.stat().st_size}:{f.stat().st_mtime_ns}".encode())
    return h.hexdigest()[:12]


def patched_converter(llama: Path, ckpt: Path, dest: Path) -> Path:
    """A copy of convert_hf_to_gguf.py + conversion/ that knows this tokenizer as qwen2."""
    from transformers import AutoTokenizer

    conv = dest / "converter"
    if conv.exists():
        shutil.rmtree(conv)
    conv.mkdir(parents=True)
    shutil.copy2(llama / "convert_hf_to_gguf.py", conv)
    shutil.copytree(llama / "conversion", conv / "conversion")
    (conv / "gguf-py").symlink_to(llama / "gguf-py")
    base = conv / "conversion" / "base.py"
    src = base.read_text()
    chktxt = ast.literal_eval(re.search(r"^\s*chktxt = (.+)$", src, re.M).group(1))
    tokens = AutoTokenizer.from_pretrained(ckpt).encode(chktxt)
    chkhsh = hashlib.sha256(str(tokens).encode()).hexdigest()
    anchor = "        if res is None:\n"
    if chkhsh not in src:
        hook = f'        if chkhsh == "{chkhsh}":  # memvln: a random checkpoint\'s tokenizer\n'
        src = src.replace(anchor, hook + '            res = "qwen2"\n\n' + anchor, 1)
        base.write_text(src)
    log(f"converter copy at {conv}; pre-tokenizer hash {chkhsh} -> qwen2")
    return conv / "convert_hf_to_gguf.py"


def convert(llama: Path, ckpt: Path, work: Path) -> tuple[Path, dict]:
    dest = work / f"{ckpt.name}-{ckpt_digest(ckpt)}"
    want = {"F16": dest / "text-f16.gguf", "mmproj": dest / "mmproj-f16.gguf"}
    want |= {q: dest / f"text-{q.lower()}-pure.gguf" for q in QUANTS}
    if all(p.exists() for p in want.values()):
        log(f"cached ggufs in {dest}")
        return dest, want
    dest.mkdir(parents=True, exist_ok=True)
    pp = json.loads((ckpt / "preprocessor_config.json").read_text())
    log(
        f"preprocessor_config: mean {pp.get('image_mean')} std {pp.get('image_std')} patch {pp.get('patch_size')}"
    )
    script, py = patched_converter(llama, ckpt, dest), sys.executable
    for key, extra in (("F16", []), ("mmproj", ["--mmproj"])):
        if not want[key].exists():
            tmp = want[key].with_suffix(".tmp")
            run([py, script, ckpt, *extra, "--outtype", "f16", "--outfile", tmp], timeout=1800)
            tmp.rename(want[key])
    for q in QUANTS:
        if not want[q].exists():
            tmp = want[q].with_suffix(".tmp")
            run([llama / "build/bin/llama-quantize", "--pure", want["F16"], tmp, q, THREADS])
            tmp.rename(want[q])
    return dest, want


def llama_bench(llama: Path, model: Path, decode: bool) -> tuple[float, dict]:
    args = ["-p", 0, "-n", 16, "-d", DEPTH] if decode else ["-p", PREFILL, "-n", 0]
    out = run(
        [llama / "build/bin/llama-bench", "-m", model, *args, "-t", THREADS, "-r", 1, "-o", "json"]
    )
    rows = json.loads(out[out.index("[") : out.rindex("]") + 1])
    return float(rows[0]["avg_ts"]), rows[0]


def ours_decoder(bundle: Path, decode: bool) -> float:
    args = (
        ["--new", 1, "--past", DEPTH, "--runs", 10]
        if decode
        else ["--new", PREFILL, "--past", 0, "--runs", 2]
    )
    out = run(
        [sys.executable, ROOT / "tools/profile_decoder.py", bundle, *args, "--threads", THREADS]
    )
    ms = json.loads([line for line in out.splitlines() if line.startswith("{")][-1])
    return (1 if decode else PREFILL) / (ms["step_ms_median"] / 1000.0)


def test_image(work: Path, side: int = 512) -> tuple[Path, np.ndarray]:
    img = np.random.default_rng(0).integers(0, 256, (side, side, 3), dtype=np.uint8)
    path = work / f"frame{side}.png"
    from PIL import Image

    Image.fromarray(img).save(path)
    return path, img


def llama_vision_ms(llama: Path, text: Path, mmproj: Path, image: Path) -> float:
    cli = [llama / "build/bin/llama-mtmd-cli", "-m", text, "--mmproj", mmproj, "-t", THREADS]
    # a random checkpoint carries no chat template; chatml is Qwen's
    out = run(
        [*cli, "--image", image, "-p", "Go?", "-n", 1, "--temp", 0, "--chat-template", "chatml"]
    )
    found = ENCODE_RE.findall(out)
    if not found:
        raise RuntimeError("llama-mtmd-cli printed no encoding time")
    return float(found[-1])


def ours_vision_ms(bundle: Path, image: np.ndarray, runs: int = 3) -> float:
    from memvln_edge.bundle import Bundle
    from memvln_edge.preprocess import preprocess_frame
    from memvln_edge.runtime.sessions import SessionConfig, make_session
    from memvln_edge.vision_tables import vision_tables

    b = Bundle.open(bundle)
    sess = make_session(b.graph_path("vision"), SessionConfig(intra_op_threads=THREADS))
    d, side = b.dims, image.shape[0]
    tables = vision_tables(side, d.patch_size, d.merge_size, d.vision_positions)
    times = []
    for _ in range(runs + 1):  # the first is a warm-up
        t0 = time.perf_counter()
        patches = preprocess_frame(image, side, b.geometry)[0][None].astype(np.float32)
        sess.run(["image_embeds", "deepstack_embeds"], {"pixel_values": patches, **tables})
        times.append((time.perf_counter() - t0) * 1000.0)
    return float(np.median(times[1:]))


def summary(values: list[float]) -> dict:
    med, lo, hi = float(np.median(values)), float(min(values)), float(max(values))
    return {"median": med, "min": lo, "max": hi, "rounds": values}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", type=Path, required=True)
    ap.add_argument("--bundle", action="append", default=[], metavar="NAME=PATH", required=True)
    ap.add_argument(
        "--llama-dir", type=Path, required=True, help="llama.cpp sources with build/bin"
    )
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--work", type=Path, default=Path.home() / ".cache/memvln-peers/gguf")
    ap.add_argument(
        "--pair",
        action="append",
        default=[],
        metavar="QUANT=NAME",
        help="matched precisions for the ratios (default Q8_0 and F16: the first bundle; "
        "Q4_0: the bundle named int4)",
    )
    ap.add_argument("--no-vision", action="store_true")
    a = ap.parse_args(argv)
    bins = [
        a.llama_dir / "build/bin" / b for b in ("llama-bench", "llama-quantize", "llama-mtmd-cli")
    ]
    bundles = dict(s.split("=", 1) for s in a.bundle if "=" in s)
    problems = [
        f"{p} missing" for p in [*bins, a.llama_dir / "convert_hf_to_gguf.py"] if not p.exists()
    ]
    for n, p in bundles.items():
        problems += (
            [] if (Path(p) / "manifest.json").exists() else [f"bundle {n}: {p} not a bundle"]
        )
    problems += [f"--bundle {s!r}: expected NAME=PATH" for s in a.bundle if "=" not in s]
    problems += (
        [] if (a.ckpt / "config.json").exists() else [f"checkpoint {a.ckpt}: config.json missing"]
    )
    problems += [] if a.rounds >= 1 else ["--rounds must be >= 1"]
    if problems:
        print(f"error: {'; '.join(problems)}", file=sys.stderr)
        return 2
    bundles = {n: Path(p) for n, p in bundles.items()}
    names = list(bundles)
    pairs = {"Q8_0": names[0], "Q4_0": "int4" if "int4" in bundles else names[-1], "F16": names[0]}
    pairs |= dict(s.split("=", 1) for s in a.pair)

    from memvln_edge.hostinfo import host_description

    t_start = time.time()
    dest, gguf = convert(a.llama_dir, a.ckpt, a.work)
    llama_models = {q: gguf[q] for q in ("Q8_0", "Q4_0", "F16")}
    image_path, image = test_image(dest)
    res: dict[str, dict[str, list[float]]] = {}
    commit = {}

    def add(key: str, metric: str, value: float) -> None:
        res.setdefault(key, {}).setdefault(metric, []).append(value)
        log(f"  {key} {metric}: {value:.2f}")

    for r in range(a.rounds):
        log(f"round {r + 1}/{a.rounds}")
        for decode, metric in ((False, "prefill_tps"), (True, "decode_tps")):
            llamas, ours = list(llama_models.items()), list(bundles.items())
            if r % 2:  # alternate who goes first
                llamas, ours = llamas[::-1], ours[::-1]
            for i in range(max(len(llamas), len(ours))):
                if i < len(llamas):
                    tps, row = llama_bench(a.llama_dir, llamas[i][1], decode)
                    commit = {
                        k: row.get(k)
                        for k in ("build_commit", "build_number", "cpu_info", "backends")
                    }
                    add(f"llama.cpp {llamas[i][0]}", metric, tps)
                if i < len(ours):
                    add(f"ours {ours[i][0]}", metric, ours_decoder(ours[i][1], decode))
        if not a.no_vision:
            ms = llama_vision_ms(a.llama_dir, gguf["Q8_0"], gguf["mmproj"], image_path)
            add("llama.cpp mmproj F16", "vision_512_ms", ms)
            for n, p in bundles.items():
                add(f"ours {n}", "vision_512_ms", ours_vision_ms(p, image))

    table = {k: {m: summary(v) for m, v in ms.items()} for k, ms in res.items()}
    for row in table.values():
        for m in [m for m in row if m.endswith("_tps")]:
            row[m.replace("_tps", "_ms_per_token")] = {"median": 1000.0 / row[m]["median"]}
    ratios = {}
    for q, name in pairs.items():
        mine, theirs = table.get(f"ours {name}", {}), table.get(f"llama.cpp {q}", {})
        for m in ("prefill_tps", "decode_tps"):
            if m in mine and m in theirs:
                ratios[f"{q}/ours {name} {m}"] = theirs[m]["median"] / mine[m]["median"]
    if (mm := "llama.cpp mmproj F16") in table:
        for n in names:
            ours_ms = table[f"ours {n}"]["vision_512_ms"]["median"]
            ratios[f"mmproj F16/ours {n} vision_512"] = (
                ours_ms / table[mm]["vision_512_ms"]["median"]
            )
    result = {
        "bench": "bench_peers",
        "checkpoint": str(a.ckpt),
        "bundles": {n: str(p) for n, p in bundles.items()},
        "ggufs": {k: str(v) for k, v in gguf.items()},
        "quantize": "llama-quantize --pure (tied output matrix quantised too)",
        "threads": THREADS,
        "prefill_tokens": PREFILL,
        "decode_depth": DEPTH,
        "rounds": a.rounds,
        "results": table,
        "ratios_llama_over_ours": ratios,
        "host": host_description(),
        "llama_cpp": commit,
        "seconds": round(time.time() - t_start, 1),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

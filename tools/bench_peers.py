"""llama.cpp, onnxruntime-genai and OpenVINO beside our runtime on one checkpoint (issue 28).

    python -m tools.bench_peers (--ckpt runs/ck2b_tf --bundle int8=B8 --bundle int4=B4
                                 [--bundle int4.pure=B4P] | --size 2b|4b [--layers 4,6])
        [--llama-dir LLAMA_CPP] [--peers-python /work/peers-venv/bin/python \
         --builder-path /work/peers-venv/tf-builder] [--rounds 3] [--sides 512,256,128]

Each peer converts the checkpoint with its own tool, cached under --work/<peer>/<ckpt>-<digest>
so reruns skip it:

- llama.cpp: convert_hf_to_gguf.py (text f16, --mmproj f16) and llama-quantize --pure (Q8_0,
  Q4_0). The converter runs from a copy with one change: a random checkpoint's tokenizer hash
  registered as the "qwen2" pre-tokenizer.
- onnxruntime-genai: `python -m onnxruntime_genai.models.builder -p int4|int8 -e cpu` with
  block_size=32 accuracy_level=4 prune_lm_head=true. Text decoder only: the builder writes no
  vision graph and drops DeepStack.
- OpenVINO: `optimum-cli export openvino --task image-text-to-text --weight-format int4
  --group-size 32 --ratio 1.0` and `--weight-format int8`. It compiles at its CPU plugin's
  default inference precision, which is bfloat16 on a CPU with AVX512_BF16 or AMX and float32
  elsewhere (the JSON line's `openvino_inference_precision` says which it ran);
  `--openvino-precision default,f32` also times it at float32, what ours and the transformers
  reference compute in, as rows named `openvino int4 f32` (text rows and fidelity).

Then, each round, every runtime takes its turn (the order reversed every other round) on (a) a
2,300-token prefill, (b) one token at 2,300 context, (c) the vision tower on one frame per side.
llama.cpp runs through llama-bench and llama-mtmd-cli, ours through tools/profile_decoder.py
--no-profile (the KV in place where the runtime holds it so, onnxruntime's profiler off) and the runtime's vision session, onnxruntime-genai and
OpenVINO through this file's --worker mode under --peers-python (a separate venv: the peers
never enter our requirements). Progress on stderr; the last stdout line is one JSON object. A
ratio is the peer's rate (tokens/s or images/s) over ours at the matched precision, per round
and as median [min, max]: above 1 means the peer is faster.

A variant role (`--bundle int4.pure=B`, `int8.NAME=B`) is timed on (a) and (b) beside the same
peers as its precision's main bundle (to show where a gap comes from: the same runtime with
every MatMul in 4 bits, say); it gets no vision, episode or peer runs of its own.

--episode-steps T (default 8; 0 skips it) times a MemVLN step end to end (item 2): ours steps
through OnnxPolicy on a panning stream, with exact and with approximate reuse (--episode-fill
untimed frames first, then T timed frames a round, every policy kept across rounds). Exact
reuse keeps the longest unchanged prefix, which is what a general runtime's prefix cache keeps,
so each peer is timed on the same step's work in its own way of keeping a prefix: llama.cpp's
`llama-bench -p N -d P` (N new tokens over a P-token cache, what llama-server's prompt cache
does), onnxruntime-genai's continuous decoding (`rewind_to(P)`, then N tokens), OpenVINO's
stateful model with its KV states cut back to P (`query_state`, slice, set), and also with
no cache at all (`openvino ... recompute`: the whole P + N sequence from an empty state; the
faster of the two is its best way). (P, N) is ours''
steady-state exact step. A peer's step with vision adds its per-frame vision times from (c) for
the frames the step encodes (our vision cache's count at each side), composed, not measured.

--fidelity-steps N (default 8; 0 skips it) then replays an N-step episode: the transformers
reference's text-model inputs at each step go into OpenVINO's language model and into an
exclude_embeds genai build (no DeepStack input), ours steps through OnnxPolicy, and each gets
its top-1 agreement and logit SQNR on the ten action logits. --rounds 0 runs only that.
"""

from __future__ import annotations

import argparse
import ast
import hashlib
import json
import os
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
PREFILL_RUNS, DECODE_RUNS, VISION_RUNS = 2, 10, 3
ENCODE_RE = re.compile(r"(?:batch encoding done|slice encoded) in (\d+) ms")
PEERS = ("llama.cpp", "ort-genai", "openvino")
INSTRUCTION = "go down the hallway and stop at the red box"
# which of our bundles (by role) each peer model is compared with
MATCH = {
    "llama.cpp Q8_0": "int8",
    "llama.cpp F16": "int8",
    "llama.cpp Q4_0": "int4",
    "ort-genai int8": "int8",
    "ort-genai int4": "int4",
    "openvino int8": "int8",
    "openvino int4": "int4",
    "openvino int8 recompute": "int8",
    "openvino int4 recompute": "int4",
}
OV_PRECISIONS = ("default", "f32", "bf16")
# OpenVINO at an inference precision other than its default: `openvino int4 f32` and so on
MATCH |= {
    f"openvino {role} {prec}{tail}": role
    for role in ("int8", "int4")
    for prec in OV_PRECISIONS[1:]
    for tail in ("", " recompute")
}


def log(msg: str) -> None:
    print(f"[bench_peers {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def run(cmd: list, timeout: float = 900, env: dict | None = None) -> str:
    log(" ".join(map(str, cmd)))
    p = subprocess.run(
        list(map(str, cmd)), capture_output=True, text=True, timeout=timeout, env=env
    )
    if p.returncode != 0:
        raise RuntimeError(f"{cmd[0]} exited {p.returncode}: {p.stderr.strip()[-600:]}")
    return p.stdout + p.stderr


def last_json(out: str) -> dict:
    return json.loads([line for line in out.splitlines() if line.startswith("{")][-1])


def ckpt_digest(ckpt: Path) -> str:
    h = hashlib.sha256((ckpt / "config.json").read_bytes())
    for f in sorted(ckpt.glob("*.safetensors")):
        h.update(f"{f.name}:{f.stat().st_size}:{f.stat().st_mtime_ns}".encode())
    return h.hexdigest()[:12]


# ---------------------------------------------------------------- llama.cpp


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


def convert_llama(llama: Path, ckpt: Path, dest: Path) -> dict:
    want = {"F16": dest / "text-f16.gguf", "mmproj": dest / "mmproj-f16.gguf"}
    want |= {q: dest / f"text-{q.lower()}-pure.gguf" for q in QUANTS}
    if all(p.exists() for p in want.values()):
        log(f"cached ggufs in {dest}")
        return want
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
    return want


def _llama_bench_row(llama: Path, model: Path, args: list) -> dict:
    """llama-bench's one JSON row for `args` (-p/-n/-d), 2 threads, one repetition."""
    cmd = [llama / "build/bin/llama-bench", "-m", model, *args, "-t", THREADS, "-r", 1]
    out = run([*cmd, "-o", "json"])
    return json.loads(out[out.index("[") : out.rindex("]") + 1])[0]


def llama_bench(llama: Path, model: Path, decode: bool) -> tuple[float, dict]:
    args = ["-p", 0, "-n", 16, "-d", DEPTH] if decode else ["-p", PREFILL, "-n", 0]
    row = _llama_bench_row(llama, model, args)
    return float(row["avg_ts"]), row


def llama_step_ms(llama: Path, model: Path, past: int, new: int) -> float:
    """N tokens over a P-token cache (llama-bench -p N -d P), as its prompt cache runs a step."""
    row = _llama_bench_row(llama, model, ["-p", new, "-n", 0, "-d", past])
    return new / float(row["avg_ts"]) * 1000.0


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


# ------------------------------------------------ onnxruntime-genai and OpenVINO (converters)


def convert_genai(
    py: str, builder_path: str | None, ckpt: Path, dest: Path, embeds: bool = True
) -> dict:
    """onnxruntime-genai's model builder, int4 and int8 MatMulNBits (block 32, int8 activations)."""
    env = dict(os.environ)
    if builder_path:  # the builder imports Qwen3.5 classes: a newer transformers than optimum's
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [builder_path, env.get("PYTHONPATH")]))
    out = {}
    # "-embeds": the same build taking inputs_embeds (exclude_embeds), for the fidelity replay
    for prec in ("int4", "int8") + (("int4-embeds", "int8-embeds") if embeds else ()):
        out[prec] = dest / prec
        if (out[prec] / "genai_config.json").exists():
            continue
        tmp, cache = dest / f"{prec}.tmp", dest / "hf-cache"
        shutil.rmtree(tmp, ignore_errors=True)
        opts = ["block_size=32", "accuracy_level=4", "prune_lm_head=true"]
        opts += ["exclude_embeds=true"] if prec.endswith("-embeds") else []
        cmd = [py, "-m", "onnxruntime_genai.models.builder", "-i", ckpt, "-o", tmp]
        bits = prec.split("-")[0]
        run([*cmd, "-p", bits, "-e", "cpu", "-c", cache, "--extra_options", *opts], 3600, env)
        tmp.rename(out[prec])
        shutil.rmtree(cache, ignore_errors=True)
    return out


def convert_openvino(py: str, ckpt: Path, dest: Path) -> dict:
    """optimum-intel's export with NNCF weight compression (int4 group 32 asym; int8 per channel)."""
    cli = Path(py).parent / "optimum-cli"
    flags = {"int4": ["int4", "--group-size", 32, "--ratio", 1.0], "int8": ["int8"]}
    out = {}
    for prec, f in flags.items():
        out[prec] = dest / prec
        if (out[prec] / "openvino_language_model.xml").exists():
            continue
        tmp = dest / f"{prec}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        task = ["--task", "image-text-to-text", "--weight-format", *f]
        run([cli, "export", "openvino", "--model", ckpt, *task, tmp], timeout=3600)
        tmp.rename(out[prec])
    return out


# the inference precision each OpenVINO model compiled at, as its workers reported it
OV_COMPILED: dict[str, str] = {}


def worker(
    py: str,
    peer: str,
    model: Path,
    metric: str,
    runs: int,
    side: int = 0,
    step=(0, 0),
    precision: str = "default",
) -> list[float]:
    """Milliseconds per timed run, from this file's --worker mode in the peers' venv (OpenVINO
    at `precision`: its plugin's default, or an INFERENCE_PRECISION_HINT)."""
    cmd = [py, Path(__file__).resolve(), "--worker", peer, "--model", model, "--metric", metric]
    cmd += ["--past", step[0], "--new", step[1], "--ov-precision", precision]
    reply = last_json(run([*cmd, "--runs", runs, "--threads", THREADS, "--side", side]))
    if reply.get("inference_precision"):
        OV_COMPILED[f"{model} {precision}"] = reply["inference_precision"]
    return reply["ms"]


# --------------------------------------------------------------------- ours


def ours_decoder(bundle: Path, decode: bool) -> float:
    args = (
        ["--new", 1, "--past", DEPTH, "--runs", DECODE_RUNS]
        if decode
        else ["--new", PREFILL, "--past", 0, "--runs", PREFILL_RUNS]
    )
    args += ["--kv", "runtime"]  # the KV as OnnxPolicy holds it (in place where fused)
    # Timed as the peers are, without a profiler: onnxruntime's per-node events cost a one-token
    # step about a fifth (runs before 2026-12-25's fourth session timed ours under it).
    args += ["--no-profile"]
    out = run(
        [sys.executable, ROOT / "tools/profile_decoder.py", bundle, *args, "--threads", THREADS]
    )
    return (1 if decode else PREFILL) / (last_json(out)["step_ms_median"] / 1000.0)


def test_image(work: Path, side: int = 512) -> tuple[Path, np.ndarray]:
    img = np.random.default_rng(0).integers(0, 256, (side, side, 3), dtype=np.uint8)
    path = work / f"frame{side}.png"
    from PIL import Image

    Image.fromarray(img).save(path)
    return path, img


def ours_vision_ms(bundle: Path, image: np.ndarray, runs: int = VISION_RUNS) -> float:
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


# ----------------------------------------------- --worker mode (runs in the peers' venv only)


def _ov_last_token_logits(model) -> None:
    """Slice the hidden states to the last position before the LM head, as OpenVINO GenAI's
    LLM pipelines do; optimum's export computes the head at every prefill position."""
    import openvino.opset13 as ops

    node = model.output("logits").get_node()
    while node.get_type_name() != "MatMul":
        node = node.input_value(0).get_node()
    x = node.input_value(0)
    i64 = np.int64
    sl = ops.slice(
        x,
        ops.constant(np.array([-1], i64)),
        ops.constant(np.array([np.iinfo(i64).max], i64)),
        ops.constant(np.array([1], i64)),
        ops.constant(np.array([1], i64)),
    )
    node.input(0).replace_source_output(sl.output(0))
    model.validate_nodes_and_infer_types()


def _ov_language_model(model_dir: Path, threads: int, precision: str):
    """(the compiled language model, the model, the precision it computes in): OpenVINO's
    default (bfloat16 where the CPU has AVX512_BF16 or AMX) or an INFERENCE_PRECISION_HINT."""
    import openvino as ov

    core = ov.Core()
    model = core.read_model(model_dir / "openvino_language_model.xml")
    _ov_last_token_logits(model)
    config: dict = {"INFERENCE_NUM_THREADS": threads}
    if precision != "default":
        config["INFERENCE_PRECISION_HINT"] = precision
    cm = core.compile_model(model, "CPU", config)
    hint = cm.get_property("INFERENCE_PRECISION_HINT")  # an openvino Type: f32, bf16
    return cm, model, getattr(hint, "get_type_name", hint.__str__)()


def _ov_text(
    model_dir: Path,
    metric: str,
    runs: int,
    threads: int,
    past: int = 0,
    new: int = 0,
    precision: str = "default",
) -> tuple[list[float], str]:
    import openvino as ov

    cm, model, compiled = _ov_language_model(model_dir, threads, precision)
    req = cm.create_infer_request()
    hidden = model.input("inputs_embeds").get_partial_shape()[2].get_length()
    n_deep = json.loads((model_dir / "config.json").read_text())["vision_config"]
    n_deep = len(n_deep["deepstack_visual_indexes"])
    rng = np.random.default_rng(0)

    def feed(new: int, past: int, visual: bool) -> dict:
        nvis = new if visual else 0
        return {
            "inputs_embeds": rng.standard_normal((1, new, hidden), np.float32) * 0.02,
            "attention_mask": np.ones((1, past + new), np.int64),
            "position_ids": np.broadcast_to(np.arange(past, past + new), (3, 1, new)).copy(),
            "visual_pos_masks": np.full((1, new), visual),
            "deepstack_visual_embeds": rng.standard_normal((n_deep, nvis, hidden), np.float32),
            "beam_idx": np.zeros(1, np.int32),
        }

    def timed(inputs: dict) -> float:
        t0 = time.perf_counter()
        req.infer(inputs)
        return (time.perf_counter() - t0) * 1000.0

    times = []
    if metric == "prefill":  # every token visual, so DeepStack runs, as profile_decoder does
        for _ in range(runs + 1):
            req.reset_state()
            times.append(timed(feed(PREFILL, 0, True)))
        return times[1:], compiled
    if metric == "step_recompute":  # the step's whole sequence from an empty state
        for _ in range(runs + 1):
            req.reset_state()
            times.append(timed(feed(past + new, 0, True)))
        return times[1:], compiled
    if metric == "step":  # N new (visual) tokens over a P-token prefix kept from the last step
        req.reset_state()
        req.infer(feed(past, 0, True))
        for _ in range(runs + 1):
            inputs = feed(new, past, True)
            t0 = time.perf_counter()
            for state in req.query_state():  # the stateful model's KV, cut back to the prefix
                kept = np.ascontiguousarray(state.state.data[:, :, :past])
                state.state = ov.Tensor(kept)
            req.infer(inputs)
            times.append((time.perf_counter() - t0) * 1000.0)
        return times[1:], compiled
    req.reset_state()
    req.infer(feed(DEPTH, 0, True))
    # successive tokens at DEPTH, DEPTH+1, ... as llama-bench -d does: restoring the state would
    # re-quantise the u8 KV cache inside the timed call
    for i in range(runs + 1):
        times.append(timed(feed(1, DEPTH + i, False)))
    return times[1:], compiled


def _ov_vision(model_dir: Path, side: int, runs: int, threads: int) -> list[float]:
    import torch
    from optimum.intel import OVModelForVisualCausalLM
    from transformers import AutoImageProcessor

    torch.set_num_threads(threads)
    model = OVModelForVisualCausalLM.from_pretrained(
        model_dir, device="CPU", ov_config={"INFERENCE_NUM_THREADS": str(threads)}
    )
    # the released min_pixels would upscale a 128 px frame; keep every side as it is, like ours
    keep = {"shortest_edge": 32 * 32, "longest_edge": 4096 * 4096}
    proc = AutoImageProcessor.from_pretrained(model_dir, use_fast=False)
    img = np.random.default_rng(0).integers(0, 256, (side, side, 3), dtype=np.uint8)
    times = []
    for _ in range(runs + 1):  # preprocessing included, as for ours
        t0 = time.perf_counter()
        x = proc(images=[img], size=keep, return_tensors="pt")
        if tuple(x["image_grid_thw"][0].tolist()) != (1, side // 16, side // 16):
            raise RuntimeError(f"OpenVINO's processor resized {side} px: {x['image_grid_thw']}")
        model.get_vision_embeddings(x["pixel_values"], x["image_grid_thw"])
        times.append((time.perf_counter() - t0) * 1000.0)
    return times[1:]


def _genai_text(
    model_dir: Path, metric: str, runs: int, threads: int, past: int = 0, new: int = 0
) -> list[float]:
    import onnxruntime_genai as og

    cfg = og.Config(str(model_dir))
    so = {"intra_op_num_threads": threads, "inter_op_num_threads": 1}
    cfg.overlay(json.dumps({"model": {"decoder": {"session_options": so}}}))
    model = og.Model(cfg)
    vocab = json.loads((model_dir / "genai_config.json").read_text())["model"]["vocab_size"]
    longest = max(PREFILL + 1, past + new)
    ids = np.random.default_rng(0).integers(0, vocab, longest).astype(np.int32)

    def generator() -> og.Generator:
        params = og.GeneratorParams(model)
        params.set_search_options(max_length=longest + 8)
        return og.Generator(model, params)

    times = []
    if metric == "step":  # continuous decoding: keep P tokens, append the step's N
        gen = generator()
        gen.append_tokens(ids[:past])
        for _ in range(runs + 1):
            t0 = time.perf_counter()
            gen.rewind_to(past)
            gen.append_tokens(ids[past : past + new])
            gen.get_logits()
            times.append((time.perf_counter() - t0) * 1000.0)
        return times[1:]
    if metric == "prefill":
        for _ in range(runs + 1):
            gen = generator()
            t0 = time.perf_counter()
            gen.append_tokens(ids[:PREFILL])
            gen.get_logits()
            times.append((time.perf_counter() - t0) * 1000.0)
        return times[1:]
    gen = generator()
    gen.append_tokens(ids[:DEPTH])
    for _ in range(runs + 1):
        gen.rewind_to(DEPTH)  # exactly DEPTH cached tokens each time
        t0 = time.perf_counter()
        gen.append_tokens(ids[DEPTH : DEPTH + 1])
        gen.get_logits()
        times.append((time.perf_counter() - t0) * 1000.0)
    return times[1:]


def _replay_steps(steps_dir: Path) -> list[dict]:
    return [dict(np.load(f)) for f in sorted(steps_dir.glob("step*.npz"))]


def _ov_fidelity(
    model_dir: Path, steps_dir: Path, threads: int, precision: str = "default"
) -> tuple[list[list[float]], str]:
    """The ten action logits of each replayed step, a full prefill from an empty state, and
    the precision the model compiled at."""
    cm, _, compiled = _ov_language_model(model_dir, threads, precision)
    req = cm.create_infer_request()
    out = []
    for st in _replay_steps(steps_dir):
        req.reset_state()
        n = st["inputs_embeds"].shape[1]
        req.infer(
            {
                "inputs_embeds": st["inputs_embeds"],
                "attention_mask": np.ones((1, n), np.int64),
                "position_ids": st["position_ids"].astype(np.int64),
                "visual_pos_masks": st["visual_pos_masks"],
                "deepstack_visual_embeds": st["deepstack"],
                "beam_idx": np.zeros(1, np.int32),
            }
        )
        out.append(req.get_tensor("logits").data[0, -1, st["action_ids"]].tolist())
    return out, compiled


def _genai_fidelity(model_dir: Path, steps_dir: Path, threads: int) -> list[list[float]]:
    """The exclude_embeds build's graph run by onnxruntime itself: genai's generator takes no
    inputs_embeds of ours, and the graph has no DeepStack input, so DeepStack is left out."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    sess = ort.InferenceSession(str(model_dir / "model.onnx"), so, ["CPUExecutionProvider"])
    dec = json.loads((model_dir / "genai_config.json").read_text())["model"]["decoder"]
    kv = [i.name for i in sess.get_inputs() if i.name.startswith("past_key_values")]
    empty = np.zeros((1, dec["num_key_value_heads"], 0, dec["head_size"]), np.float32)
    out = []
    for st in _replay_steps(steps_dir):
        n = st["inputs_embeds"].shape[1]
        feed = {
            "inputs_embeds": st["inputs_embeds"].astype(np.float32),
            "attention_mask": np.ones((1, n), np.int64),
            "position_ids": st["position_ids"].astype(np.int64),
        }
        feed |= dict.fromkeys(kv, empty)
        logits = sess.run(["logits"], feed)[0]
        out.append(logits[0, -1, st["action_ids"]].tolist())
    return out


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("onnxruntime-genai", "onnxruntime", "openvino", "optimum-intel", "nncf"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    out["transformers (optimum-intel export)"] = version("transformers")
    return out


def worker_main(a: argparse.Namespace) -> int:
    if a.worker == "versions":
        print(json.dumps(_versions()))
        return 0
    if a.model is None or not a.model.is_dir():
        print(f"error: --model {a.model}: not a directory", file=sys.stderr)
        return 2
    compiled = None
    if a.worker == "ort-genai" and a.metric in ("prefill", "decode", "step"):
        ms = _genai_text(a.model, a.metric, a.runs, a.threads, a.past, a.new)
    elif a.worker == "openvino" and a.metric in ("prefill", "decode", "step", "step_recompute"):
        ms, compiled = _ov_text(a.model, a.metric, a.runs, a.threads, a.past, a.new, a.ov_precision)
    elif a.worker == "openvino" and a.metric == "vision":
        ms = _ov_vision(a.model, a.side, a.runs, a.threads)
    elif a.worker == "openvino" and a.metric == "fidelity":
        logits, compiled = _ov_fidelity(a.model, a.steps_dir, a.threads, a.ov_precision)
        reply = {"peer": a.worker, "metric": a.metric, "logits": logits}
        print(json.dumps(reply | {"inference_precision": compiled}))
        return 0
    elif a.metric == "fidelity":
        logits = _genai_fidelity(a.model, a.steps_dir, a.threads)
        print(json.dumps({"peer": a.worker, "metric": a.metric, "logits": logits}))
        return 0
    else:
        print(f"error: {a.worker} has no --metric {a.metric}", file=sys.stderr)
        return 2
    reply = {"peer": a.worker, "metric": a.metric, "ms": ms}
    print(json.dumps(reply | ({"inference_precision": compiled} if compiled else {})))
    return 0


# ------------------------------------------------------------- a MemVLN step (item 2)


class CountingVision:
    """A vision session that counts the frames it encodes at each side (its patch count)."""

    def __init__(self, session, patch_size: int) -> None:
        self.session, self.patch = session, patch_size
        self.frames: dict[int, int] = {}

    def run(self, names, feeds):
        pv = feeds["pixel_values"]  # [frames, patches, patch_dim]
        side = round(float(np.sqrt(pv.shape[1]))) * self.patch
        self.frames[side] = self.frames.get(side, 0) + pv.shape[0]
        return self.session.run(names, feeds)

    def __getattr__(self, name):
        return getattr(self.session, name)


class OursEpisode:
    """One OnnxPolicy on a panning stream, filled once, then stepped a few frames a round
    (approximate reuse at its default refresh interval)."""

    def __init__(self, bundle: Path, mode: str, frames: list[np.ndarray], fill: int) -> None:
        from memvln_edge.runtime.onnx_policy import OnnxPolicy
        from memvln_edge.runtime.sessions import SessionConfig

        self.policy = OnnxPolicy(bundle, SessionConfig(intra_op_threads=THREADS), reuse_mode=mode)
        self.vision = CountingVision(self.policy.vision, self.policy.bundle.dims.patch_size)
        self.policy.vision = self.vision
        self.policy.reset(INSTRUCTION)
        self.frames, self.next = frames, 0
        for _ in range(fill):
            self._step()

    def _step(self):
        out = self.policy.step(self.frames[self.next])
        self.next += 1
        return out

    def steps(self, n: int) -> list[dict]:
        rows = []
        for _ in range(n):
            before = dict(self.vision.frames)
            out = self._step()
            t = out.latency_ms
            rows.append(
                {
                    "total_ms": t["total"],
                    "decoder_ms": t["decoder"] + t.get("rerotate", 0.0),
                    "recomputed": out.tokens_recomputed,
                    "reused": out.tokens_reused,
                    "encodes": {s: c - before.get(s, 0) for s, c in self.vision.frames.items()},
                }
            )
        return rows


def steady_step(rows: list[dict]) -> tuple[int, int, dict[int, float]]:
    """(P, N, frames encoded per step at each side): medians of exact reuse's timed steps."""
    past = int(np.median([r["reused"] for r in rows]))
    new = int(np.median([r["recomputed"] for r in rows]))
    sides = {s for r in rows for s in r["encodes"]}
    encodes = {s: float(np.mean([r["encodes"].get(s, 0) for r in rows])) for s in sorted(sides)}
    return past, new, encodes


# ---------------------------------------------------------------- fidelity (item 4)


def fidelity_frames(n: int, seed: int = 0) -> list[np.ndarray]:
    """A smooth random scene panning right by 16 px a step (no simulator needed)."""
    from PIL import Image

    small = np.random.default_rng(seed).integers(0, 256, (15, 40, 3), dtype=np.uint8)
    wide = np.asarray(Image.fromarray(small).resize((640, 240), Image.BILINEAR))
    return [np.ascontiguousarray(wide[:, 16 * i : 16 * i + 320]) for i in range(n)]


def capture_reference(ckpt: Path, frames: list[np.ndarray], out: Path) -> list[list[float]]:
    """The transformers reference (fp32) on the episode; each step's text-model inputs (embeds,
    M-RoPE positions, DeepStack mask and features) saved to out/stepNN.npz for the peers."""
    import torch

    from memvln_edge.reference import ReferencePolicy

    torch.set_num_threads(THREADS)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    ref = ReferencePolicy(ckpt, dtype="fp32", device="cpu")
    seen: dict = {}

    def hook(_module, _args, kwargs):
        seen.update(kwargs)

    ref.model.model.language_model.register_forward_pre_hook(hook, with_kwargs=True)
    ref.reset(INSTRUCTION)
    logits = []
    for i, frame in enumerate(frames):
        step = ref.step(frame)
        deep = seen["deepstack_visual_embeds"]
        np.savez(
            out / f"step{i:02d}.npz",
            inputs_embeds=seen["inputs_embeds"].float().numpy(),
            position_ids=seen["position_ids"].numpy(),
            visual_pos_masks=seen["visual_pos_masks"].numpy(),
            deepstack=torch.stack(list(deep)).float().numpy(),
            action_ids=np.asarray(ref.ckpt.action_token_ids),
        )
        logits.append(step.logits.tolist())
        log(
            f"  reference step {i}: action {step.action_id}, {seen['inputs_embeds'].shape[1]} tokens"
        )
    return logits


def ours_fidelity(bundle: Path, frames: list[np.ndarray]) -> list[list[float]]:
    from memvln_edge.runtime.onnx_policy import OnnxPolicy

    policy = OnnxPolicy(bundle)
    policy.reset(INSTRUCTION)
    return [policy.step(f).logits.tolist() for f in frames]


def agreement(ref: list[list[float]], model: list[list[float]]) -> dict:
    """Top-1 agreement (argmax, ties -> lowest id) and the pooled logit SQNR in dB."""
    r, m = np.asarray(ref, np.float64), np.asarray(model, np.float64)
    noise = float(np.sum((m - r) ** 2))
    return {
        "top1": float(np.mean(r.argmax(1) == m.argmax(1))),
        "steps": len(r),
        "logit_sqnr_db": None if noise == 0 else 10 * np.log10(np.sum(r**2) / noise),
        "actions": m.argmax(1).tolist(),
    }


# ---------------------------------------------------------------------- harness


def ov_suffix(precision: str) -> str:
    """The row-name suffix of an OpenVINO inference precision ('' for its default)."""
    return "" if precision == "default" else f" {precision}"


def summary(values: list[float]) -> dict:
    med, lo, hi = float(np.median(values)), float(min(values)), float(max(values))
    return {"median": med, "min": lo, "max": hi, "rounds": values}


def base_role(role: str) -> str:
    """int8 / int4 for a role or its variant (int4.pure -> int4)."""
    return role.split(".", 1)[0]


def ratio_table(res: dict, roles: dict, sides: list[int]) -> dict:
    """Per-round peer/ours rate ratios at matched precision, as median [min, max]; a variant
    role (int4.pure) is matched with its precision's peers too."""
    out = {}
    for peer, role in MATCH.items():
        for name in [n for r, n in roles.items() if base_role(r) == role]:
            ours = f"ours {name}"
            for m in ("prefill_tps", "decode_tps"):
                theirs, mine = res.get(peer, {}).get(m), res.get(ours, {}).get(m)
                if theirs and mine:
                    out[f"{peer}/{ours} {m}"] = summary(
                        [t / o for t, o in zip(theirs, mine, strict=True)]
                    )
    for peer, role in MATCH.items():
        for mode in ("exact", "approximate"):
            for m in ("step_decoder_ms", "step_ms"):
                theirs = res.get(peer, {}).get(m)
                mine = res.get(f"ours {role} {mode}", {}).get(m)
                if theirs and mine:
                    out[f"{peer}/ours {role} {mode} {m}"] = summary(
                        [o / t for t, o in zip(theirs, mine, strict=True)]
                    )
    for vis in ("llama.cpp mmproj F16", "openvino vision int8"):
        for name in roles.values():
            for side in sides:
                m = f"vision_{side}_ms"
                theirs, mine = res.get(vis, {}).get(m), res.get(f"ours {name}", {}).get(m)
                if theirs and mine:
                    out[f"{vis}/ours {name} vision_{side}"] = summary(
                        [o / t for t, o in zip(theirs, mine, strict=True)]
                    )
    return out


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ckpt", type=Path)
    ap.add_argument(
        "--size",
        choices=("2b", "4b"),
        help="instead of --ckpt/--bundle: a random checkpoint of that released geometry "
        "(transformers' init, cut to --layers) and our default int8 and int4 bundles of it, "
        "made once into --work",
    )
    ap.add_argument("--layers", default="4,6", help="with --size: TEXT,VISION layers (4,6)")
    ap.add_argument("--bundle", action="append", default=[], metavar="ROLE=PATH")
    ap.add_argument("--llama-dir", type=Path, help="llama.cpp sources with build/bin")
    ap.add_argument("--peers", default=",".join(PEERS), help=f"subset of {','.join(PEERS)}")
    ap.add_argument("--peers-python", help="python of the venv with onnxruntime-genai/openvino")
    ap.add_argument("--builder-path", help="PYTHONPATH prefix for the onnxruntime-genai builder")
    ap.add_argument("--rounds", type=int, default=2, help="timed rounds (0: fidelity only)")
    ap.add_argument("--sides", default="512,256,128", help="vision frame sides, px")
    ap.add_argument("--work", type=Path, default=Path.home() / ".cache/memvln-peers")
    ap.add_argument("--no-vision", action="store_true")
    ap.add_argument(
        "--openvino-precision",
        default="default",
        help="OpenVINO's inference precisions to time, comma-separated: default (its CPU "
        "plugin's choice: bfloat16 where the CPU has AVX512_BF16 or AMX), f32, bf16; each "
        "is a row (`openvino int4`, `openvino int4 f32`) in the prefill, one-token and "
        "fidelity results; the MemVLN step uses the first, the vision rows always the default",
    )
    ap.add_argument(
        "--worker", choices=("ort-genai", "openvino", "versions"), help=argparse.SUPPRESS
    )
    ap.add_argument("--model", type=Path, help=argparse.SUPPRESS)
    ap.add_argument(
        "--metric",
        choices=("prefill", "decode", "step", "step_recompute", "vision", "fidelity"),
        help=argparse.SUPPRESS,
    )
    ap.add_argument("--runs", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--threads", type=int, default=THREADS, help=argparse.SUPPRESS)
    ap.add_argument("--side", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--steps-dir", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--past", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--new", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--ov-precision", default="default", help=argparse.SUPPRESS)
    ap.add_argument(
        "--episode-steps",
        type=int,
        default=8,
        help="timed MemVLN steps a round, ours (exact, approximate) and the peers' (0: skip; "
        "8, approximate reuse's refresh interval, puts one exact refresh in every round)",
    )
    ap.add_argument(
        "--episode-fill",
        type=int,
        default=None,
        help="untimed frames before them (default: the bundle pyramid's frame count)",
    )
    ap.add_argument(
        "--fidelity-steps",
        type=int,
        default=8,
        help="steps of the replayed episode for top-1 agreement with transformers (0: skip)",
    )
    return ap.parse_args(argv)


def check_args(a: argparse.Namespace) -> list[str]:
    """Every problem with the command line, each as a phrase; empty when it is usable."""
    if a.size and (a.ckpt or a.bundle):
        return ["--size makes its own checkpoint and bundles; leave out --ckpt and --bundle"]
    if a.size:
        layers = a.layers.split(",")
        if len(layers) != 2 or not all(x.isdigit() and int(x) > 0 for x in layers):
            return [f"--layers {a.layers!r}: expected TEXT,VISION positive integers"]
        return check_peers(a)
    problems = [] if a.ckpt else ["--ckpt (or --size) is required"]
    if a.ckpt and not (a.ckpt / "config.json").exists():
        problems.append(f"checkpoint {a.ckpt}: config.json missing")
    roles = dict(s.split("=", 1) for s in a.bundle if "=" in s)
    problems += [f"--bundle {s!r}: expected ROLE=PATH" for s in a.bundle if "=" not in s]
    problems += [
        f"--bundle role {r!r}: expected int8, int4 or a variant such as int4.pure"
        for r in roles
        if base_role(r) not in ("int8", "int4") or r.endswith(".")
    ]
    problems += [] if roles else ["--bundle int8=PATH and/or int4=PATH is required"]
    for n, p in roles.items():
        if not (Path(p) / "manifest.json").exists():
            problems.append(f"bundle {n}: {p} not a bundle (no manifest.json)")
    return problems + check_peers(a)


def check_peers(a: argparse.Namespace) -> list[str]:
    """The problems with --peers, --llama-dir, --peers-python, --sides, --rounds and the step
    and fidelity counts."""
    peers = [p for p in a.peers.split(",") if p]
    problems = [
        f"--peers {p!r}: expected some of {', '.join(PEERS)}" for p in peers if p not in PEERS
    ]
    if "llama.cpp" in peers:
        if a.llama_dir is None:
            problems.append("--llama-dir is required for llama.cpp (or leave it out of --peers)")
        else:
            bins = ("llama-bench", "llama-quantize", "llama-mtmd-cli")
            need = [a.llama_dir / "build/bin" / b for b in bins]
            problems += [
                f"{p} missing"
                for p in [*need, a.llama_dir / "convert_hf_to_gguf.py"]
                if not p.exists()
            ]
    precisions = [p for p in a.openvino_precision.split(",") if p]
    problems += [
        f"--openvino-precision {p!r}: expected some of {', '.join(OV_PRECISIONS)}"
        for p in precisions
        if p not in OV_PRECISIONS
    ]
    if not precisions or len(set(precisions)) != len(precisions):
        problems.append(f"--openvino-precision {a.openvino_precision!r}: expected distinct values")
    needs_py = {"ort-genai", "openvino"} & set(peers)
    if needs_py and not (a.peers_python and Path(a.peers_python).exists()):
        problems.append(f"--peers-python {a.peers_python}: expected the peers venv's python")
    try:
        sides = [int(s) for s in a.sides.split(",")]
        problems += [
            f"--sides {s}: expected a positive multiple of 32" for s in sides if s <= 0 or s % 32
        ]
    except ValueError:
        problems.append(f"--sides {a.sides!r}: expected comma-separated integers")
    if a.rounds < 0 or (a.rounds == 0 and a.fidelity_steps < 1):
        problems.append("--rounds must be >= 1 (0 only with --fidelity-steps >= 1)")
    problems += [] if a.fidelity_steps >= 0 else ["--fidelity-steps must be >= 0"]
    problems += [] if a.episode_steps >= 0 else ["--episode-steps must be >= 0"]
    if a.episode_fill is not None and a.episode_fill < 1:
        problems.append("--episode-fill must be >= 1")
    return problems


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    if a.worker:
        return worker_main(a)
    if problems := check_args(a):
        print(f"error: {'; '.join(problems)}", file=sys.stderr)
        return 2
    peers = [p for p in a.peers.split(",") if p]
    ov_precisions = [p for p in a.openvino_precision.split(",") if p]
    if a.size:  # our checkpoint and default bundles of it, made once into --work
        from tools.common import bundle_once, checkpoint_once

        text, vision = a.layers.split(",")
        a.ckpt = a.work / "ckpt" / f"{a.size}-{text}x{vision}-transformers"
        log(f"checkpoint {a.ckpt} (made once)")
        flags = ["--text-layers", text, "--vision-layers", vision, "--init", "transformers"]
        try:
            checkpoint_once(a.ckpt, a.size, *flags)
            a.bundle = [
                f"{p}={bundle_once(a.ckpt, a.work / 'ours' / f'{a.ckpt.name}-{p}', p)}"
                for p in ("int8", "int4")
            ]
        except subprocess.CalledProcessError as exc:  # its own line is on stderr above
            print(f"error: {' '.join(map(str, exc.cmd))} exited {exc.returncode}", file=sys.stderr)
            return 2
    roles = {r: Path(p) for r, p in (s.split("=", 1) for s in a.bundle)}
    sides = [] if a.no_vision else [int(s) for s in a.sides.split(",")]
    from memvln_edge.hostinfo import host_description

    t_start = time.time()
    tag = f"{a.ckpt.name}-{ckpt_digest(a.ckpt)}"
    gguf, models = {}, {}
    if "llama.cpp" in peers:
        gguf = convert_llama(a.llama_dir, a.ckpt, a.work / "gguf" / tag)
    if "ort-genai" in peers:
        for p, d in convert_genai(
            a.peers_python, a.builder_path, a.ckpt, a.work / "ort-genai" / tag, a.fidelity_steps > 0
        ).items():
            models[f"ort-genai {p}"] = d
    if "openvino" in peers:
        for p, d in convert_openvino(a.peers_python, a.ckpt, a.work / "openvino" / tag).items():
            models[f"openvino {p}"] = d
    images = {}
    if sides:
        (img_dir := a.work / "frames").mkdir(parents=True, exist_ok=True)
        images = {s: test_image(img_dir, s) for s in sides}
    res: dict[str, dict[str, list[float]]] = {}
    llama_info: dict = {}

    def add(key: str, metric: str, value: float) -> None:
        res.setdefault(key, {}).setdefault(metric, []).append(value)
        log(f"  {key} {metric}: {value:.2f}")

    def text_runners(decode: bool) -> list:
        metric, runs = ("decode", DECODE_RUNS) if decode else ("prefill", PREFILL_RUNS)
        n = 1 if decode else PREFILL
        out = []
        for role, b in roles.items():
            out.append((f"ours {role}", lambda b=b: ours_decoder(b, decode)))
            if role != base_role(role):  # a variant: timed beside the same peers, once
                continue
            q = {"int8": "Q8_0", "int4": "Q4_0"}[role]
            if q in gguf:
                out.append((f"llama.cpp {q}", lambda q=q: llama_tps(gguf[q], decode)))
            for peer in ("ort-genai", "openvino"):
                if (d := models.get(f"{peer} {role}")) is None:
                    continue
                for prec in ov_precisions if peer == "openvino" else ["default"]:

                    def tps(p=peer, d=d, prec=prec) -> float:
                        ms = worker(a.peers_python, p, d, metric, runs, precision=prec)
                        return n / (np.median(ms) / 1000.0)

                    out.append((f"{peer} {role}{ov_suffix(prec)}", tps))
        if "F16" in gguf:
            out.append(("llama.cpp F16", lambda: llama_tps(gguf["F16"], decode)))
        return out

    def llama_tps(model: Path, decode: bool) -> float:
        tps, row = llama_bench(a.llama_dir, model, decode)
        keys = ("build_commit", "build_number", "cpu_info", "backends")
        llama_info.update({k: row.get(k) for k in keys})
        return tps

    def vision_runners(side: int) -> list:
        path, img = images[side]
        mains = {r: b for r, b in roles.items() if r == base_role(r)}
        out = [(f"ours {r}", lambda b=b: ours_vision_ms(b, img)) for r, b in mains.items()]
        if gguf:
            out.append(
                (
                    "llama.cpp mmproj F16",
                    lambda: llama_vision_ms(a.llama_dir, gguf["Q8_0"], gguf["mmproj"], path),
                )
            )
        if (d := models.get("openvino int8")) is not None:
            out.append(
                (
                    "openvino vision int8",
                    lambda: float(
                        np.median(
                            worker(a.peers_python, "openvino", d, "vision", VISION_RUNS, side)
                        )
                    ),
                )
            )
        return out

    episodes: dict[str, OursEpisode] = {}
    episode_info: dict = {}
    if a.episode_steps and a.rounds:
        from memvln_edge.bundle import Bundle
        from tools.common import panning_frames

        pyramid = Bundle.open(next(iter(roles.values()))).spec.pyramid
        fill = a.episode_fill or sum(pyramid.counts)
        frames = panning_frames(fill + a.rounds * a.episode_steps)
        for role, b in [(r, b) for r, b in roles.items() if r == base_role(r)]:
            for mode in ("exact", "approximate"):
                log(f"episode: ours {role} {mode}, {fill} untimed frames")
                episodes[f"ours {role} {mode}"] = OursEpisode(b, mode, frames, fill)
        shape = {"counts": list(pyramid.counts), "resolutions": list(pyramid.resolutions)}
        episode_info = {"fill": fill, "timed_steps_per_round": a.episode_steps, "pyramid": shape}

    def peer_steps(past: int, new: int) -> list:
        """(key, a function timing one step's decoder part in ms, the key of its vision times)."""

        def llama(q: str):
            return lambda: llama_step_ms(a.llama_dir, gguf[q], past, new)

        def venv(peer: str, d: Path, metric: str = "step"):
            prec = ov_precisions[0] if peer == "openvino" else "default"
            runs = worker(
                a.peers_python, peer, d, metric, VISION_RUNS, step=(past, new), precision=prec
            )
            return float(np.median(runs))

        ov = ov_suffix(ov_precisions[0])

        out = []
        for role in [r for r in roles if r == base_role(r)]:
            q = {"int8": "Q8_0", "int4": "Q4_0"}[role]
            if q in gguf:
                out.append((f"llama.cpp {q}", llama(q), "llama.cpp mmproj F16"))
            for peer in ("ort-genai", "openvino"):
                if (d := models.get(f"{peer} {role}")) is not None:
                    vis = "openvino vision int8" if peer == "openvino" else None
                    label = f"{peer} {role}" + (ov if peer == "openvino" else "")
                    out.append((label, lambda p=peer, d=d: venv(p, d), vis))
            if (d := models.get(f"openvino {role}")) is not None:  # no cache at all
                fn = lambda d=d: venv("openvino", d, "step_recompute")  # noqa: E731
                out.append((f"openvino {role}{ov} recompute", fn, "openvino vision int8"))
        return out

    def episode_round(r: int) -> None:
        order = list(episodes.items())
        rows = {}
        for key, ep in order[::-1] if r % 2 else order:
            rows[key] = ep.steps(a.episode_steps)
            # means: a stream's cost per decision, approximate reuse's refresh steps included
            for m, x in (("step_ms", "total_ms"), ("step_decoder_ms", "decoder_ms")):
                add(key, m, float(np.mean([row[x] for row in rows[key]])))
            for x in ("recomputed", "reused"):
                add(key, f"tokens_{x}", float(np.mean([row[x] for row in rows[key]])))
        if "steady_step" not in episode_info:
            first = next(k for k in episodes if k.endswith(" exact"))
            past, new, encodes = steady_step(rows[first])
            episode_info["steady_step"] = {"past": past, "new": new, "encodes_per_step": encodes}
            log(f"  steady exact step: {new} tokens over {past}; frames encoded {encodes}")
        st = episode_info["steady_step"]
        runners = peer_steps(st["past"], st["new"])
        for key, fn, vis in runners[::-1] if r % 2 else runners:
            ms = fn()
            add(key, "step_decoder_ms", ms)
            per_side = [
                res.get(vis or "", {}).get(f"vision_{s}_ms") for s in st["encodes_per_step"]
            ]
            if vis and all(per_side):
                counts = st["encodes_per_step"].values()
                vision = sum(n * v[-1] for n, v in zip(counts, per_side, strict=True))
                add(key, "step_ms", ms + vision)

    for r in range(a.rounds):
        log(f"round {r + 1}/{a.rounds}")
        for decode, metric in ((False, "prefill_tps"), (True, "decode_tps")):
            runners = text_runners(decode)
            for key, fn in runners[::-1] if r % 2 else runners:  # alternate who goes first
                add(key, metric, fn())
        for side in sides:
            runners = vision_runners(side)
            for key, fn in runners[::-1] if r % 2 else runners:
                add(key, f"vision_{side}_ms", fn())
        if episodes:
            episode_round(r)

    fidelity = {}
    if a.fidelity_steps:
        log(f"fidelity: {a.fidelity_steps}-step episode against transformers fp32")
        frames, fdir = fidelity_frames(a.fidelity_steps), a.work / "fidelity" / tag
        ref = capture_reference(a.ckpt, frames, fdir)
        logits = {f"ours {r}": ours_fidelity(b, frames) for r, b in roles.items()}
        for key, d in models.items():
            peer, prec = key.split(" ")
            if peer == "openvino" or prec.endswith("-embeds"):
                cmd = [a.peers_python, Path(__file__).resolve(), "--worker", peer, "--model", d]
                cmd += ["--metric", "fidelity", "--steps-dir", fdir]
                for ov_prec in ov_precisions if peer == "openvino" else ["default"]:
                    label = key.replace("-embeds", " (no DeepStack)") + ov_suffix(ov_prec)
                    reply = last_json(run([*cmd, "--ov-precision", ov_prec]))
                    logits[label] = reply["logits"]
                    if reply.get("inference_precision"):
                        OV_COMPILED[f"{d} {ov_prec}"] = reply["inference_precision"]
        fidelity = {k: agreement(ref, v) for k, v in logits.items()}
        fidelity["reference actions"] = np.asarray(ref).argmax(1).tolist()
        for k, v in fidelity.items():
            log(f"  {k}: {v}")

    table = {k: {m: summary(v) for m, v in ms.items()} for k, ms in res.items()}
    for row in table.values():
        for m in [m for m in row if m.endswith("_tps")]:
            row[m.replace("_tps", "_ms_per_token")] = {"median": 1000.0 / row[m]["median"]}
    versions = {}
    if models:
        versions = last_json(
            run([a.peers_python, Path(__file__).resolve(), "--worker", "versions"])
        )
    result = {
        "bench": "bench_peers",
        "checkpoint": str(a.ckpt),
        "bundles": {r: str(p) for r, p in roles.items()},
        "peer_models": {k: str(v) for k, v in {**gguf, **models}.items()},
        "conversions": {
            "llama.cpp": "convert_hf_to_gguf f16, llama-quantize --pure Q8_0/Q4_0",
            "ort-genai": "builder -p int4|int8 -e cpu block_size=32 accuracy_level=4 prune_lm_head=true",
            "openvino": "optimum-cli export openvino --weight-format int4 --group-size 32 --ratio 1.0 | int8",
        },
        "threads": THREADS,
        "prefill_tokens": PREFILL,
        "decode_depth": DEPTH,
        "rounds": a.rounds,
        "results": table,
        "ratios_peer_over_ours": ratio_table(res, {r: r for r in roles}, sides),
        "episode": episode_info,
        "episode_note": (
            "step_decoder_ms: ours measured through OnnxPolicy (decoder and re-rotation), each "
            "peer measured on ours' steady exact step (N new tokens over a P-token prefix) in "
            "its own prefix-keeping way; step_ms adds vision: ours measured, a peer's composed "
            "from its vision_<side>_ms this round times the frames the step encodes"
        ),
        "fidelity": fidelity,
        "fidelity_note": "top-1 of the ten action logits vs transformers fp32, same episode",
        "host": host_description(),
        "llama_cpp": llama_info,
        "peer_versions": versions,
        "openvino_inference_precision": dict(sorted(OV_COMPILED.items())),
        "seconds": round(time.time() - t_start, 1),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The child processes of tools/gpu/check.py: one model (or the preflight) per process, so each
peak RSS and GPU memory is its own; the last line of stdout is one JSON object.

    gpumeasure.py preflight --provider cuda|cpu --work DIR
    gpumeasure.py reference|bundle --model DIR --frames-file F --provider P [--fast-action] ...
    gpumeasure.py placement --model BUNDLE --frames-file F --provider P --work DIR

`reference` and `bundle` run tools/bench_realsize.py's own `child_main` (fill the pyramid untimed,
one warm step, `--steps` timed steps, per-stage mean latency, the fast-action table), with the
policy classes it instantiates swapped for subclasses that put the model on the check's device:
the transformers reference in fp16 with SDPA on CUDA (fp32 on the CPU provider), a bundle on
CUDA then CPU with the device profile's session settings (h100, or cpu). The subclasses also keep
each step's action logits, so the parent can compare bundle and reference on the same frames.
On CUDA the reference synchronises after its vision call and after every forward, so its
per-stage times are the GPU's, not the launch queue's.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from tools import bench_realsize
from tools.common import write_video
from tools.gpu import gpuprobe

CUDA = ("CUDAExecutionProvider", "CPUExecutionProvider")
CPU = ("CPUExecutionProvider",)
PROFILE = {"cuda": "h100", "cpu": "cpu"}  # whose session settings a bundle runs with
PRECISIONS = ("fp16", "int4")

_records: list[dict[str, Any]] = []  # every step's action and logits, in order
_policies: list[Any] = []


def session_config(provider: str):
    """The device profile's session settings with the providers this check asks for: TensorRT
    (first in the h100 profile) is not in the wheel's image, and a CUDA that does not load must
    fail here instead of falling back to the CPU."""
    from memvln_edge.factory import session_config as profile_sessions
    from memvln_edge.profiles import load_profile

    cuda = provider == "cuda"
    profile = replace(load_profile(PROFILE[provider]), providers=CUDA if cuda else CPU)
    return profile_sessions(profile, strict=cuda)


def _record(out) -> None:
    _records.append({"action": int(out.action_id), "logits": [float(x) for x in out.logits]})


def patch_reference(provider: str) -> None:
    import torch

    import memvln_edge.reference as ref

    base = ref.ReferencePolicy
    cuda = provider == "cuda"

    class DeviceReference(base):  # type: ignore[misc, valid-type]
        def __init__(self, checkpoint, dtype="fp32", device="cpu", **kw):
            super().__init__(
                checkpoint, dtype="fp16" if cuda else "fp32", device="cuda" if cuda else "cpu", **kw
            )
            impl = self.model.config._attn_implementation
            if impl != "sdpa":
                self.model.set_attn_implementation("sdpa")
            if cuda:
                inner = self.model.model
                vision = inner.get_image_features

                def synced_vision(*a, **k):
                    out = vision(*a, **k)
                    torch.cuda.synchronize()
                    return out

                inner.get_image_features = synced_vision
                self.model.register_forward_hook(lambda *_: torch.cuda.synchronize())
            _policies.append(self)

        def step(self, frame):
            out = super().step(frame)
            _record(out)
            return out

    ref.ReferencePolicy = DeviceReference


def patch_bundle(provider: str) -> None:
    import memvln_edge.runtime.onnx_policy as op

    base = op.OnnxPolicy
    config = session_config(provider)

    class DeviceBundle(base):  # type: ignore[misc, valid-type]
        def __init__(self, bundle, **kw):
            kw["session"] = config
            super().__init__(bundle, **kw)
            _policies.append(self)

        def step(self, frame):
            out = super().step(frame)
            _record(out)
            return out

    op.OnnxPolicy = DeviceBundle


def measure(args: argparse.Namespace) -> dict[str, Any]:
    """bench_realsize.child_main on this device; its JSON plus logits, providers, GPU memory."""
    if args.kind == "reference":
        patch_reference(args.provider)
    else:
        patch_bundle(args.provider)
    ns = argparse.Namespace(
        kind=args.kind,
        model=args.model,
        frames_file=args.frames_file,
        fill=args.fill,
        steps=args.steps,
        chunk=args.chunk,
        fast_action=args.fast_action and args.kind == "bundle",
    )
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = bench_realsize.child_main(ns)
    if rc != 0:
        raise RuntimeError(f"bench_realsize.child_main returned {rc}")
    out = json.loads(buf.getvalue().strip().splitlines()[-1])
    policy = _policies[0]
    timed = _records[1 : 1 + args.steps]  # record 0 is the warm step
    out["logits"] = [r["logits"] for r in timed]
    cuda = args.provider == "cuda"
    if args.kind == "reference":
        import torch

        cfg = policy.model.config
        out["attn_implementation"] = {
            "model": cfg._attn_implementation,
            "text": getattr(cfg.text_config, "_attn_implementation", None),
            "vision": getattr(cfg.vision_config, "_attn_implementation", None),
        }
        out["dtype"] = policy.dtype
        out["device"] = policy.device
        if args.fast_action:
            from memvln_edge.evaluation.runner import measure_fast_action

            frames = __import__("numpy").load(args.frames_file)
            out["fast_action"] = measure_fast_action(
                policy, list(frames[-3:]), bench_realsize.INSTRUCTION
            )
        if cuda:
            out["torch_max_allocated_mb"] = torch.cuda.max_memory_allocated() / 2**20
            out["torch_max_reserved_mb"] = torch.cuda.max_memory_reserved() / 2**20
    else:
        out["providers"] = {
            "decoder": list(policy.decoder.get_providers()),
            "vision": list(policy.vision.get_providers()),
        }
        out["io_binding"] = policy.io_binding
        out["decoder_chunk"] = policy.decoder_chunk
    if cuda:
        out["gpu_memory"] = gpuprobe.gpu_memory(args.gpu_baseline_mb)
    return out


def placement_run(args: argparse.Namespace) -> dict[str, Any]:
    """Each graph's node placement over the measurement's steps (the pyramid filled, a prefill
    step, a reuse step) and a 2-token generation (the lm_head graph), from onnxruntime's
    profiler; profiling slows a run, so nothing is timed."""
    import numpy as np

    from memvln_edge.runtime.onnx_policy import FrameEntry, OnnxPolicy

    config = session_config(args.provider)
    frames = np.load(args.frames_file)
    with gpuprobe.ProfiledSessions(args.work / "profiles" / args.model.name) as prof:
        policy = OnnxPolicy(args.model, session=config, decoder_chunk=args.chunk)
        policy.reset(bench_realsize.INSTRUCTION)
        for f in frames[: args.fill]:  # as the measurement: every tier's graph runs
            policy.memory.push(FrameEntry(f))
        policy.step(frames[args.fill])
        policy.step(frames[args.fill + 1])
        if policy.can_generate:
            policy.generate_tokens(frames[-1], 2)
    graphs = prof.finish()
    return {
        "graphs": graphs,
        "warnings": gpuprobe.placement_verdict(graphs, gpu=args.provider == "cuda"),
    }


def _tiny_graph(path: Path) -> None:
    """MatMul + Softmax in float16, the smallest graph whose placement says whether CUDA runs."""
    import numpy as np
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT16, [2, 8])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT16, [2, 8])
    w = helper.make_tensor("w", TensorProto.FLOAT16, [8, 8], np.eye(8, dtype=np.float16).tobytes(), raw=True)  # fmt: skip
    nodes = [
        helper.make_node("MatMul", ["x", "w"], ["h"], name="/probe/MatMul"),
        helper.make_node("Softmax", ["h"], ["y"], name="/probe/Softmax", axis=-1),
    ]
    model = helper.make_model(
        helper.make_graph(nodes, "probe", [x], [y], [w]),
        opset_imports=[helper.make_opsetid("", 18)],
    )
    model.ir_version = 9
    onnx.save(model, str(path))


def preflight(args: argparse.Namespace) -> dict[str, Any]:
    """Versions, where onnxruntime and memvln_edge were imported from, the CUDA libraries, and a
    float16 probe graph's placement on the requested providers. torch is imported last, so it
    cannot have loaded CUDA libraries that onnxruntime would otherwise not find."""
    import numpy as np

    import memvln_edge  # before onnxruntime: telemetry off

    t0 = time.perf_counter()
    import onnxruntime as ort

    out: dict[str, Any] = {
        "python": sys.version.split()[0],
        "executable": sys.executable,
        "onnxruntime": ort.__version__,
        "onnxruntime_file": ort.__file__,
        "onnxruntime_import_s": round(time.perf_counter() - t0, 2),
        "available_providers": list(ort.get_available_providers()),
        "memvln_edge_file": memvln_edge.__file__,
        "ld_library_path": os.environ.get("LD_LIBRARY_PATH", ""),
    }
    if args.provider == "cuda":
        out["cuda_libs"] = gpuprobe.load_libs()
        out["gpu"] = gpuprobe.gpu_name()
    from memvln_edge.runtime.sessions import make_session

    config = session_config(args.provider)
    args.work.mkdir(parents=True, exist_ok=True)
    path = args.work / "probe.onnx"
    _tiny_graph(path)
    with gpuprobe.ProfiledSessions(args.work / "profiles" / "probe") as prof:
        sess = make_session(path, config)
        (y,) = sess.run(["y"], {"x": np.ones((2, 8), np.float16)})
    out["probe"] = prof.finish()["probe"]
    out["probe_ok"] = bool(np.allclose(y.astype(np.float32), 1 / 8, atol=1e-3))
    import onnx
    import torch
    import transformers

    out["torch"] = torch.__version__
    out["torch_cuda"] = torch.version.cuda
    out["torch_cuda_available"] = torch.cuda.is_available()
    if torch.cuda.is_available():
        out["torch_device"] = torch.cuda.get_device_name(0)
    out["transformers"] = transformers.__version__
    out["onnx"] = onnx.__version__
    from memvln_edge.hostinfo import host_description
    from memvln_edge.profiles import load_profile
    from memvln_export.cli import default_attention, default_int4_form

    out["host"] = host_description()
    # The bundles are the ones the GPU runs, on either provider: the attention `--profile h100`
    # picks per precision (that profile sets no pyramid resolutions, so memvln-export refuses
    # `--profile h100` itself), and the decoder chunking of the provider's own profile.
    # The int4 form is the one a CUDA profile gets by default (fp16: 4-bit MatMulNBits on
    # float16 activations, fused float16 attention), so the GPU measures what users export.
    h100 = load_profile("h100")
    out["export_int4_form"] = default_int4_form(h100)
    out["export_attention"] = {
        p: default_attention(p, h100, out["export_int4_form"]) for p in PRECISIONS
    }
    out["decoder_chunk"] = load_profile(PROFILE[args.provider]).decoder_chunk
    if args.frames_file is not None:
        out["frames"] = write_frames(args.frames_file, args.frames)
    return out


def write_frames(path: Path, n: int) -> str:
    """bench_realsize's panning video, decoded by the runtime's own video source, as .npy."""
    import numpy as np

    video = path.with_suffix(".avi")
    write_video(video, n)
    frames = bench_realsize.read_video(video)
    if len(frames) < n:
        raise RuntimeError(f"{video}: decoded {len(frames)} frames; expected {n}")
    np.save(path, frames)
    return f"{video.name}: {len(frames)} frames {frames.shape[2]}x{frames.shape[1]}, decoded by the runtime's video source"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=("preflight", "reference", "bundle", "placement"))
    p.add_argument("--provider", choices=("cuda", "cpu"), required=True)
    p.add_argument("--model", type=Path)
    p.add_argument("--frames-file", type=Path)
    p.add_argument("--work", type=Path, default=Path("/tmp/memvln-gpu-check"))
    p.add_argument("--fill", type=int, default=44)
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--chunk", type=int, default=0)
    p.add_argument("--fast-action", action="store_true")
    p.add_argument("--gpu-baseline-mb", type=float, default=None)
    p.add_argument("--frames", type=int, default=0, help="preflight: frames to write")
    args = p.parse_args(argv)
    args.kind = args.mode
    run = {"preflight": preflight, "placement": placement_run}.get(args.mode, measure)
    print(json.dumps(run(args)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

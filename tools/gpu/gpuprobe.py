"""What ran where, and how much GPU memory it took: helpers of tools/gpu/check.py.

Node placement comes from onnxruntime's own profiler: with `SessionOptions.enable_profiling` every
executed node writes a `<node>_kernel_time` event whose args name its `op_name` and the
`provider` that ran it (the same field on every provider; read back here on the CPU provider,
tests/test_gpu_tools.py). `session.get_providers()` only says which providers a session may
use; the profile says which one each node used. A CUDA session that puts a node on the CPU
provider also gets Memcpy nodes around it, counted separately.

GPU memory: torch's allocator peak for the reference; for onnxruntime, whose arena never gives
memory back, what NVML (nvidia-ml-py) or `nvidia-smi` reports for this process after the run, else
the device's used memory minus the baseline measured before the process started.
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import json
import os
import subprocess
from collections import Counter
from pathlib import Path
from typing import Any

# Ops that carry the model's arithmetic: one of these on the CPU provider of a CUDA session is a
# CPU fallback on the decision path (a defect to fix or state). Shape arithmetic (Shape, Gather,
# Concat, Unsqueeze, ... on int64) is what onnxruntime places on the CPU on purpose.
HEAVY_OPS = frozenset(
    {
        "MatMul", "MatMulNBits", "Gemm", "MatMulInteger", "MatMulIntegerToFloat",
        "DynamicQuantizeMatMul", "DynamicQuantizeLinear", "QuantizeLinear", "DequantizeLinear",
        "GroupQueryAttention", "MultiHeadAttention", "Attention", "Softmax", "Conv", "Einsum",
        "SimplifiedLayerNormalization", "SkipSimplifiedLayerNormalization", "LayerNormalization",
        "SkipLayerNormalization", "RotaryEmbedding", "Gelu", "FastGelu", "BiasGelu", "Erf",
        "Tanh", "Sigmoid",
    }
)  # fmt: skip

# Shared libraries onnxruntime-gpu's CUDA provider needs (readelf -d of
# libonnxruntime_providers_cuda.so in the 1.31.1 wheel, plus cuDNN, which it opens at run time).
CUDA_LIBS = (
    "libcuda.so.1",
    "libcudart.so.13",
    "libcublas.so.13",
    "libcublasLt.so.13",
    "libcurand.so.10",
    "libcufft.so.12",
    "libcudnn.so.9",
)


def placement(events: list[dict[str, Any]]) -> dict[str, Any]:
    """One graph's profile events -> nodes and kernel time per provider, the op types that ran on
    the CPU provider, the heavy ones among them, and the Memcpy nodes."""
    providers: dict[str, set[str]] = {}
    kernel_us: Counter[str] = Counter()
    cpu_ops: dict[str, set[str]] = {}
    memcpy: set[str] = set()
    for e in events:
        name = e.get("name", "")
        args = e.get("args") or {}
        if e.get("cat") != "Node" or not name.endswith("_kernel_time") or "provider" not in args:
            continue
        node = name[: -len("_kernel_time")]
        prov, op = args["provider"], args.get("op_name", "?")
        providers.setdefault(prov, set()).add(node)
        kernel_us[prov] += int(e.get("dur", 0))
        if op.startswith("Memcpy"):
            memcpy.add(node)
        if prov == "CPUExecutionProvider":
            cpu_ops.setdefault(op, set()).add(node)
    total = sum(kernel_us.values())
    return {
        "nodes": {p: len(v) for p, v in sorted(providers.items())},
        "kernel_ms": {p: round(v / 1000, 3) for p, v in sorted(kernel_us.items())},
        "cpu_kernel_share": (kernel_us["CPUExecutionProvider"] / total) if total else None,
        "cpu_ops": {op: len(v) for op, v in sorted(cpu_ops.items())},
        "heavy_cpu_ops": {op: len(v) for op, v in sorted(cpu_ops.items()) if op in HEAVY_OPS},
        "memcpy_nodes": len(memcpy),
    }


def placement_verdict(graphs: dict[str, dict[str, Any]], gpu: bool) -> list[str]:
    """One line per graph that runs arithmetic on the CPU provider of a GPU session."""
    if not gpu:
        return []
    out = []
    for name, g in sorted(graphs.items()):
        heavy = g.get("heavy_cpu_ops") or {}
        if heavy:
            ops = ", ".join(f"{op} x{n}" for op, n in heavy.items())
            out.append(f"{name}: CPU fallback on the decision path: {ops}")
        if not any(p != "CPUExecutionProvider" for p in g.get("nodes", {})):
            out.append(f"{name}: no node ran on a GPU provider")
    return out


class ProfiledSessions:
    """While active, every onnxruntime.InferenceSession is made with profiling on (prefix in
    `folder`) and remembered, so `finish()` can end each profile and read where its nodes ran.
    Patches the module attribute the runtime's make_session reads at call time; the runtime
    itself is unchanged."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.sessions: list[tuple[str, Any]] = []

    def __enter__(self) -> ProfiledSessions:
        import onnxruntime as ort

        self._ort, self._orig = ort, ort.InferenceSession
        registry, folder, orig = self.sessions, self.folder, ort.InferenceSession
        folder.mkdir(parents=True, exist_ok=True)

        class Profiled(orig):  # type: ignore[misc, valid-type]
            def __init__(self, path, sess_options=None, *args, **kwargs):
                opts = sess_options or ort.SessionOptions()
                opts.enable_profiling = True
                opts.profile_file_prefix = str(folder / Path(str(path)).stem)
                super().__init__(path, opts, *args, **kwargs)
                registry.append((Path(str(path)).stem, self))

        ort.InferenceSession = Profiled
        return self

    def __exit__(self, *exc) -> None:
        self._ort.InferenceSession = self._orig

    def finish(self) -> dict[str, dict[str, Any]]:
        """graph name -> placement(), with the session's providers."""
        out = {}
        for name, sess in self.sessions:
            events = json.loads(Path(sess.end_profiling()).read_text())
            out[name] = {"session_providers": list(sess.get_providers()), **placement(events)}
        return out


def load_libs(names: tuple[str, ...] = CUDA_LIBS) -> dict[str, str]:
    """Whether each shared library loads here: 'ok' or the loader's message."""
    out = {}
    for name in names:
        try:
            ctypes.CDLL(name)
            out[name] = "ok"
        except OSError as exc:
            out[name] = str(exc).split(":")[-1].strip() or "not found"
    return out


def nvidia_lib_dirs(site_dirs: list[str]) -> list[str]:
    """Folders holding the CUDA libraries of the `nvidia-*` pip packages (nvidia/cu13/lib,
    nvidia/cudnn/lib, nvidia/<component>/lib), for LD_LIBRARY_PATH: an onnxruntime installed
    into a private target cannot find them through its $ORIGIN run path."""
    found = []
    for site in site_dirs:
        for d in sorted(glob.glob(os.path.join(site, "nvidia", "**", "lib"), recursive=True)):
            if glob.glob(os.path.join(d, "lib*.so*")) and d not in found:
                found.append(d)
    return found


def parse_smi_apps(text: str, pid: int) -> float | None:
    """MiB used by `pid` in `nvidia-smi --query-compute-apps=pid,used_memory
    --format=csv,noheader,nounits` output; None when it is not listed."""
    for line in text.splitlines():
        fields = [f.strip() for f in line.split(",")]
        if len(fields) >= 2 and fields[0] == str(pid):
            with contextlib.suppress(ValueError):
                return float(fields[1])
    return None


def parse_smi_used(text: str) -> float | None:
    """MiB used on the first GPU in `--query-gpu=memory.used --format=csv,noheader,nounits`."""
    for line in text.splitlines():
        with contextlib.suppress(ValueError):
            return float(line.strip())
    return None


def _smi(query: str) -> str | None:
    try:
        proc = subprocess.run(
            ["nvidia-smi", query, "--format=csv,noheader,nounits"],
            capture_output=True,
            text=True,
            timeout=20,
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return proc.stdout if proc.returncode == 0 else None


def device_used_mb() -> float | None:
    """MiB used on GPU 0 (NVML, else nvidia-smi); None without a GPU."""
    try:
        import pynvml

        pynvml.nvmlInit()
        h = pynvml.nvmlDeviceGetHandleByIndex(0)
        return pynvml.nvmlDeviceGetMemoryInfo(h).used / 2**20
    except Exception:  # no NVML, no driver, no GPU: fall back to the CLI
        text = _smi("--query-gpu=memory.used")
        return parse_smi_used(text) if text else None


def process_used_mb(pid: int | None = None) -> float | None:
    """MiB GPU 0 holds for `pid` (this process by default); None when the driver does not list
    it (a container's PID namespace, or no GPU)."""
    pid = os.getpid() if pid is None else pid
    try:
        import pynvml

        pynvml.nvmlInit()
        h = pynvml.nvmlDeviceGetHandleByIndex(0)
        for p in pynvml.nvmlDeviceGetComputeRunningProcesses(h):
            if p.pid == pid and p.usedGpuMemory is not None:
                return p.usedGpuMemory / 2**20
        return None
    except Exception:  # no NVML: ask the CLI
        text = _smi("--query-compute-apps=pid,used_memory")
        return parse_smi_apps(text, pid) if text else None


def gpu_memory(baseline_mb: float | None) -> dict[str, float | None]:
    """This process's GPU memory now, two ways (see the module docstring)."""
    used = device_used_mb()
    return {
        "process_mb": process_used_mb(),
        "device_used_minus_baseline_mb": None
        if used is None or baseline_mb is None
        else used - baseline_mb,
    }


def gpu_name() -> dict[str, Any] | None:
    text = _smi("--query-gpu=name,driver_version,memory.total")
    if not text or not text.strip():
        return None
    name, driver, total = [f.strip() for f in text.splitlines()[0].split(",")][:3]
    return {"name": name, "driver": driver, "memory_total_mb": float(total)}

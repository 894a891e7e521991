"""What machine a measurement ran on, recorded next to every benchmark and report figure.

Speed figures of this project depend on the CPU far more than on the code: onnxruntime's int8
GEMM is several times faster with AVX512-VNNI or AMX than without, and the development machine's
CPU is not fixed across sessions. So every benchmark's JSON line and every profile report carries
``host_description()``, and a ratio is only compared with one from the same ``cpu``.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path

# CPU features that change which int8 / fp16 kernels onnxruntime and torch pick: x86, then Arm's
# int8 dot product (asimddp; a Jetson Orin's Cortex-A78AE has it) and int8 matrix multiply (i8mm).
# avx512_bf16 decides a peer's arithmetic, not ours: OpenVINO's CPU plugin computes in bfloat16
# by default where it (or AMX) is present (docs/peers.md); onnxruntime's CPU provider has no
# bfloat16 MatMul on x86.
KERNEL_FLAGS = (
    "avx2",
    "avx512f",
    "avx512bw",
    "avx512_vnni",
    "avx_vnni",
    "avx512_fp16",
    "avx512_bf16",
    "amx_tile",
    "asimddp",
    "i8mm",
)
INT8_FLAGS = {"avx512_vnni", "avx_vnni", "amx_tile", "asimddp", "i8mm"}
# x86 int8 dot products that accumulate u8 x s8 straight into int32 (no int16 pair sums)
X86_EXACT_U8S8 = {"avx512_vnni", "avx_vnni", "amx_tile"}


def _cpuinfo(path: Path) -> tuple[str, set[str]]:
    model, flags = "", set()
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return model, flags
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and not model:
            model = value.strip()
        elif key in ("flags", "Features") and not flags:
            flags = set(value.split())
    return model, flags


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> set[str]:
    """The CPU flags /proc/cpuinfo lists (empty where it cannot be read)."""
    return _cpuinfo(cpuinfo)[1]


def _usable_cores() -> int | None:
    """Cores this process may run on (affinity, so a container's limit), else os.cpu_count()."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count()


def host_description(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict:
    """CPU model, logical cores, the kernel-relevant CPU flags present, onnxruntime and providers."""
    model, flags = _cpuinfo(cpuinfo)
    info = {
        "cpu": model or platform.processor() or platform.machine(),
        "logical_cores": _usable_cores(),
        "cpu_flags": [f for f in KERNEL_FLAGS if f in flags],
        "int8_acceleration": bool(flags & INT8_FLAGS),
    }
    # set by tools/mask_cpu.py: CPUID and /proc/cpuinfo hide features this CPU has
    if os.environ.get("MEMVLN_MASK_CPU"):
        info["cpu_mask"] = os.environ["MEMVLN_MASK_CPU"]
    try:
        import onnxruntime as ort

        info["onnxruntime"] = ort.__version__
        info["providers_available"] = list(ort.get_available_providers())
    except ImportError:  # a training-only install
        info["onnxruntime"] = None
        info["providers_available"] = []
    return info


def u8s8_pairs_saturate(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """Whether onnxruntime's u8 x s8 GEMM here sums products in pairs of saturating int16 (x86
    with AVX2 / AVX-512BW but no VNNI or AMX: vpmaddubsw). True where the CPU cannot be read
    on x86 (the safe side); False on other architectures (their kernels have no such path)."""
    if platform.machine().lower() not in ("x86_64", "amd64", "i386", "i686"):
        return False
    return not cpu_flags(cpuinfo) & X86_EXACT_U8S8


def host_line(info: dict | None = None) -> str:
    """One human-readable line: 'Intel Xeon ... (2 cores; avx512f, avx512bw; no VNNI/AMX)'."""
    info = info or host_description()
    flags = ", ".join(info["cpu_flags"]) or "no listed SIMD flags"
    accel = "int8 dot-product instructions" if info["int8_acceleration"] else "no VNNI/AMX"
    mask = f"; CPUID masked to {info['cpu_mask']}" if info.get("cpu_mask") else ""
    return f"{info['cpu']} ({info['logical_cores']} cores; {flags}; {accel}{mask})"

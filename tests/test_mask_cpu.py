"""tools/mask_cpu.py: a command sees a CPU without VNNI / AVX-512, and onnxruntime dispatches so."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tools import mask_cpu

ROOT = Path(__file__).resolve().parent.parent
CPUINFO = """processor\t: 0
model name\t: AMD EPYC
flags\t\t: fpu sse2 avx2 avx512f avx512bw avx512_vnni avx_vnni avx512_bf16 amx_tile cpuid_fault

processor\t: 1
flags\t\t: fpu avx2 avx512f avx512_vnni
"""


def test_masked_cpuinfo_drops_each_profiles_flags():
    avx2 = mask_cpu.masked_cpuinfo(CPUINFO, "avx2")
    flag_lines = [line for line in avx2.splitlines() if line.startswith("flags")]
    # the key keeps its tabs, as hostinfo and lscpu parse it
    assert flag_lines == ["flags\t\t: fpu sse2 avx2 cpuid_fault", "flags\t\t: fpu avx2"]
    assert "model name\t: AMD EPYC" in avx2
    novnni = mask_cpu.masked_cpuinfo(CPUINFO, "avx512-novnni")
    assert "flags\t\t: fpu sse2 avx2 avx512f avx512bw cpuid_fault\n" in novnni
    with pytest.raises(ValueError, match="expected one of avx2, avx512-novnni"):
        mask_cpu.hidden_flags("sse", set())


def _can_mask() -> str | None:
    try:
        mask_cpu.check_host()
    except mask_cpu.MaskError as exc:
        return str(exc)
    if not (shutil.which("cc") or shutil.which("gcc")):
        return "no C compiler"
    return None


# A MatMulInteger whose u8 x s8 products overflow an int16 when summed in pairs: 2 x 255 x 127.
# onnxruntime's x86 kernel without VNNI (vpmaddubsw) saturates each pair at 32767; with VNNI
# (vpdpbusd) or AMX it accumulates exactly in int32. The result says which kernel ran.
PROBE = r"""
import json, numpy as np, onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper
from memvln_edge.hostinfo import host_description
from memvln_edge.runtime.sessions import exact_u8s8_needed
from numpy._core._multiarray_umath import __cpu_features__ as numpy_cpu
K = 64
node = helper.make_node("MatMulInteger", ["A", "B"], ["Y"])
graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("A", TensorProto.UINT8, [4, K])],
    [helper.make_tensor_value_info("Y", TensorProto.INT32, [4, 8])],
    [numpy_helper.from_array(np.full((K, 8), 127, np.int8), "B")])
model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
model.ir_version = 8
s = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
y = s.run(None, {"A": np.full((4, K), 255, np.uint8)})[0]
print(json.dumps({"y": int(y[0, 0]), "host": host_description(), "exact_u8s8": exact_u8s8_needed(),
    "numpy_avx512f": numpy_cpu["AVX512F"]}))
"""
EXACT = 255 * 127 * 64
SATURATED = 32767 * 32


def _probe(*prefix: str) -> dict:
    done = subprocess.run(
        # faulthandler on, as under pytest: its SIGSEGV handler must not take CPUID's faults
        [*prefix, sys.executable, "-X", "faulthandler", "-c", PROBE],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(_can_mask() is not None, reason=f"cannot mask CPUID here: {_can_mask()}")
@pytest.mark.parametrize("profile", mask_cpu.PROFILES)
def test_under_the_mask_onnxruntime_takes_the_kernel_without_vnni(profile, tmp_path):
    plain = _probe()
    masked = _probe(
        sys.executable, "-m", "tools.mask_cpu", "--profile", profile, "--cache", str(tmp_path), "--"
    )
    # the unmasked process uses what the CPU has
    assert plain["y"] == (EXACT if plain["host"]["int8_acceleration"] else SATURATED)
    assert "cpu_mask" not in plain["host"]
    # masked: pair-saturating u8 x s8, and the project's own host reading agrees with MLAS
    assert masked["y"] == SATURATED
    assert masked["host"]["cpu_mask"] == profile
    assert masked["host"]["int8_acceleration"] is False
    assert masked["exact_u8s8"] is True
    flags = masked["host"]["cpu_flags"]
    assert "avx512_vnni" not in flags and "avx_vnni" not in flags
    # numpy reads CPUID itself: AVX-512 gone under avx2 only
    assert masked["numpy_avx512f"] is (profile != "avx2")
    if profile == "avx2":
        assert not any(f.startswith("avx512") for f in flags)


@pytest.mark.skipif(_can_mask() is not None, reason=f"cannot mask CPUID here: {_can_mask()}")
def test_the_commands_own_faults_and_exit_status_come_through(tmp_path):
    crash = "import faulthandler, ctypes; faulthandler.enable(); ctypes.string_at(0)"
    done = subprocess.run(
        [sys.executable, "-m", "tools.mask_cpu", "--cache", str(tmp_path), "--",
         sys.executable, "-c", crash],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 128 + 11  # SIGSEGV, as without the mask
    assert "Fatal Python error: Segmentation fault" in done.stderr  # faulthandler still ran
    done = subprocess.run(
        [sys.executable, "-m", "tools.mask_cpu", "--cache", str(tmp_path), "--", "sh", "-c", "exit 3"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 3
    shim = mask_cpu.shim_path(tmp_path)
    done = subprocess.run(
        ["true"], env={**os.environ, "LD_PRELOAD": str(shim), "MEMVLN_MASK_CPU": "sse"},
        capture_output=True, text=True,
    )  # fmt: skip
    assert done.returncode == 2
    assert done.stderr.strip() == (
        "mask_cpu: MEMVLN_MASK_CPU=sse is unknown; expected avx2 or avx512-novnni"
    )


def test_mask_cpu_refuses_bad_input_in_one_line(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "tools.mask_cpu", "--cache", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2
    assert done.stderr.strip() == "error: no command given; expected `-- CMD [ARGS...]`"
    done = subprocess.run(
        [sys.executable, "-m", "tools.mask_cpu", "--profile", "sse", "--", "true"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2 and "invalid choice: 'sse'" in done.stderr

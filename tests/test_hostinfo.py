"""The machine description recorded with every benchmark and report figure."""

from memvln_edge.hostinfo import host_description, host_line

CPUINFO = """processor\t: 0
model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz
flags\t\t: fpu sse2 avx2 avx512f avx512bw avx512_fp16

processor\t: 1
model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz
flags\t\t: fpu sse2 avx2 avx512f avx512bw avx512_fp16
"""


def test_cpu_without_vnni(tmp_path):
    path = tmp_path / "cpuinfo"
    path.write_text(CPUINFO)
    info = host_description(path)
    assert info["cpu"] == "Intel(R) Xeon(R) Processor @ 2.00GHz"
    assert info["cpu_flags"] == ["avx2", "avx512f", "avx512bw", "avx512_fp16"]
    assert info["int8_acceleration"] is False
    assert isinstance(info["providers_available"], list)  # empty without onnxruntime
    line = host_line(info)
    assert "no VNNI/AMX" in line and "avx512bw" in line
    assert "cpu_mask" not in info and "masked" not in line


def test_a_masked_cpu_says_so(tmp_path, monkeypatch):
    """tools/mask_cpu.py's runs carry the mask in every JSON line and host line."""
    path = tmp_path / "cpuinfo"
    path.write_text(CPUINFO)
    monkeypatch.setenv("MEMVLN_MASK_CPU", "avx2")
    info = host_description(path)
    assert info["cpu_mask"] == "avx2"
    assert host_line(info).endswith("; no VNNI/AMX; CPUID masked to avx2)")


def test_cpu_with_amx(tmp_path):
    path = tmp_path / "cpuinfo"
    path.write_text(CPUINFO.replace("avx512_fp16", "avx512_fp16 avx512_bf16 avx512_vnni amx_tile"))
    info = host_description(path)
    assert info["int8_acceleration"] is True
    assert {"avx512_vnni", "amx_tile", "avx512_bf16"} <= set(info["cpu_flags"])
    assert "int8 dot-product instructions" in host_line(info)


def test_arm_int8_dot_product_counts(tmp_path):
    path = tmp_path / "cpuinfo"
    path.write_text("processor\t: 0\nFeatures\t: fp asimd asimddp i8mm\n")
    info = host_description(path)
    assert info["cpu_flags"] == ["asimddp", "i8mm"] and info["int8_acceleration"] is True


def test_unreadable_cpuinfo_still_describes(tmp_path):
    info = host_description(tmp_path / "missing")
    assert info["cpu"]  # falls back to platform's name, never empty
    assert info["cpu_flags"] == [] and info["int8_acceleration"] is False


def test_only_x86_without_vnni_needs_exact_u8s8(tmp_path, monkeypatch):
    from memvln_edge import hostinfo

    path = tmp_path / "cpuinfo"
    monkeypatch.setattr(hostinfo.platform, "machine", lambda: "x86_64")
    path.write_text(CPUINFO)  # AVX-512BW, no VNNI: vpmaddubsw's int16 pair sums saturate
    assert hostinfo.u8s8_pairs_saturate(path) is True
    path.write_text(CPUINFO.replace("avx512_fp16", "avx512_fp16 avx_vnni"))
    assert hostinfo.u8s8_pairs_saturate(path) is False
    assert hostinfo.u8s8_pairs_saturate(tmp_path / "missing") is True  # unreadable: the safe side
    monkeypatch.setattr(hostinfo.platform, "machine", lambda: "aarch64")
    assert hostinfo.u8s8_pairs_saturate(tmp_path / "missing") is False

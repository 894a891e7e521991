"""Run a command as if this CPU had no VNNI (or no AVX-512): the other host's kernels, natively.

    python -m tools.mask_cpu --profile avx2 -- python -m tools.bench_bundles B_smooth B_token

onnxruntime's int8 speed depends on which kernels MLAS picks from CPUID, and the development
machine's CPU changes between sessions (docs/results.md: an AVX2-only EPYC, an AVX-512 Xeon
without VNNI, an AVX-512 VNNI EPYC). A speed target set on one of them cannot wait for that host
to be drawn again. This wrapper makes the command see a CPU without the chosen features:

- CPUID: an LD_PRELOAD shim (tools/mask_cpu.c) turns on Linux's CPUID faulting for the process
  and answers each CPUID itself with the features cleared, so MLAS, numpy and torch dispatch as
  on that CPU. Checked by result, not by timing: onnxruntime's u8 x s8 MatMulInteger then sums
  in saturating int16 pairs, as it does only on x86 without VNNI (tests/test_mask_cpu.py).
- /proc/cpuinfo: bind-mounted, in a private mount namespace, by a copy without those flags, so
  memvln_edge.hostinfo (the runtime's exact-u8s8 session entry, every report's host) agrees.
- MEMVLN_MASK_CPU names the profile; hostinfo records it as `cpu_mask` in every JSON line.

What it is not: the other CPU. Its cores, caches, memory and clock stay this machine's, so a
ratio measured under the mask says which kernels cost what here, not what the other host would
time. Profiles: `avx2` (no AVX-512, AVX10, VNNI or AMX: the AVX2-only EPYC of earlier sessions;
glibc's own string functions are also told to leave AVX-512 alone, GLIBC_TUNABLES, since ld.so
reads CPUID before the shim is loaded) and `avx512-novnni` (Skylake-SP's AVX-512, F/CD/BW/DQ/VL,
kept; no VNNI, BF16, FP16, IFMA, VBMI, BITALG, VPOPCNTDQ, VP2INTERSECT, AVX10 or AMX: the
"Intel Xeon Processor @ 2.00GHz" of 2026-12-15/16, whose cpuinfo lists those flags). A SIGSEGV
handler the command installs (Python's faulthandler, pytest's) still sees its real faults.

Needs x86-64 Linux whose /proc/cpuinfo lists `cpuid_fault`, a C compiler (cc) and unshare(1)
with mount namespaces (root, or unprivileged user namespaces). The command's exit status is
passed through (128 + N when a signal N ended it); a missing prerequisite is one line and
exit 2.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SOURCE = Path(__file__).with_name("mask_cpu.c")
PROFILES = ("avx2", "avx512-novnni")
# /proc/cpuinfo flags each profile removes (the shim clears the matching CPUID bits)
_VNNI_AND_AMX = {
    "avx512_vnni",
    "avx_vnni",
    "avx_vnni_int8",
    "avx_vnni_int16",
    "avx512_bf16",
    "avx512_fp16",
    "amx_bf16",
    "amx_tile",
    "amx_int8",
    "amx_fp16",
    "avx512ifma",
    "avx512vbmi",
    "avx512_vbmi2",
    "avx512_bitalg",
    "avx512_vpopcntdq",
    "avx512_vp2intersect",
    "avx512pf",
    "avx512er",
    "amx_complex",
    "avx10",
}


def hidden_flags(profile: str, flags: set[str]) -> set[str]:
    """The cpuinfo flags of `flags` that `profile` hides."""
    if profile == "avx2":
        return {f for f in flags if f.startswith("avx512") or f in _VNNI_AND_AMX}
    if profile == "avx512-novnni":
        return flags & _VNNI_AND_AMX
    raise ValueError(f"profile {profile!r} is unknown; expected one of {', '.join(PROFILES)}")


def masked_cpuinfo(text: str, profile: str) -> str:
    """/proc/cpuinfo's text with the profile's flags removed from every `flags` line."""
    out = []
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() == "flags":
            words = value.split()
            gone = hidden_flags(profile, set(words))
            line = f"{key}: " + " ".join(w for w in words if w not in gone)
        out.append(line)
    return "\n".join(out) + "\n"


class MaskError(Exception):
    pass


def shim_path(cache: Path) -> Path:
    """The compiled shim, built once per source version into `cache`."""
    source = SOURCE.read_bytes()
    out = cache / f"mask_cpu-{hashlib.sha256(source).hexdigest()[:16]}.so"
    if out.exists():
        return out
    cc = shutil.which("cc") or shutil.which("gcc")
    if not cc:
        raise MaskError("no C compiler (cc or gcc) on PATH; expected one to build tools/mask_cpu.c")
    cache.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=cache, suffix=".so")
    os.close(fd)
    done = subprocess.run(
        [cc, "-O2", "-shared", "-fPIC", "-o", tmp, str(SOURCE)], capture_output=True, text=True
    )
    if done.returncode != 0:
        os.unlink(tmp)
        first = (done.stderr.strip().splitlines() or ["no message"])[0]
        raise MaskError(f"{cc} could not build tools/mask_cpu.c ({first})")
    os.replace(tmp, out)
    return out


def check_host(cpuinfo: Path = Path("/proc/cpuinfo")) -> None:
    if platform.system() != "Linux" or platform.machine().lower() not in ("x86_64", "amd64"):
        raise MaskError(f"this is {platform.system()} {platform.machine()}; expected x86-64 Linux")
    from memvln_edge.hostinfo import cpu_flags

    if "cpuid_fault" not in cpu_flags(cpuinfo):
        raise MaskError(
            "/proc/cpuinfo has no cpuid_fault flag; expected a CPU and kernel with CPUID faulting"
        )
    if not shutil.which("unshare") or not shutil.which("mount"):
        raise MaskError("unshare(1) and mount(8) are needed (util-linux); expected them on PATH")
    probe = subprocess.run([*_namespace(), "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        first = (probe.stderr.strip().splitlines() or [f"exit {probe.returncode}"])[0]
        raise MaskError(
            f"cannot open a private mount namespace ({first}); expected root or unprivileged "
            "user namespaces"
        )


# glibc's ifunc choices (memcpy, strlen, libm) are made by ld.so before the shim is loaded
GLIBC_AVX512 = (
    "glibc.cpu.hwcaps=-AVX512F,-AVX512CD,-AVX512BW,-AVX512DQ,-AVX512ER,-AVX512PF,-AVX512VL"
)


def _namespace() -> list[str]:
    ns = ["unshare", "--mount", "--propagation", "private"]
    if os.geteuid() != 0:
        ns.insert(1, "--map-root-user")
    return ns


def command(profile: str, argv: list[str], shim: Path, cpuinfo_copy: Path) -> tuple[list, dict]:
    """The unshare command line and environment that run argv under the mask."""
    env = dict(os.environ)
    env["MEMVLN_MASK_CPU"] = profile
    env["LD_PRELOAD"] = " ".join(p for p in (str(shim), env.get("LD_PRELOAD", "")) if p)
    if profile == "avx2":
        env["GLIBC_TUNABLES"] = ":".join(
            t for t in (env.get("GLIBC_TUNABLES", ""), GLIBC_AVX512) if t
        )
    script = 'mount --bind "$0" /proc/cpuinfo && exec "$@"'
    return [*_namespace(), "sh", "-c", script, str(cpuinfo_copy), *argv], env


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m tools.mask_cpu", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--profile", choices=PROFILES, default="avx2")
    p.add_argument(
        "--cache",
        type=Path,
        default=Path.home() / ".cache" / "memvln-edge",
        help="where the compiled shim is kept",
    )
    p.add_argument("cmd", nargs=argparse.REMAINDER, help="-- then the command to run")
    args = p.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd[:1] == ["--"] else args.cmd
    if not cmd:
        print("error: no command given; expected `-- CMD [ARGS...]`", file=sys.stderr)
        return 2
    try:
        check_host()
        shim = shim_path(args.cache)
    except MaskError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the shim's cache cannot be written
        print(
            f"error: --cache {args.cache}: {exc.strerror}; expected a writable folder",
            file=sys.stderr,
        )
        return 2
    with tempfile.TemporaryDirectory(prefix="mask-cpu-") as tmp:
        copy = Path(tmp) / "cpuinfo"
        copy.write_text(masked_cpuinfo(Path("/proc/cpuinfo").read_text(), args.profile))
        line, env = command(args.profile, cmd, shim, copy)
        try:
            rc = subprocess.run(line, env=env).returncode
        except KeyboardInterrupt:
            return 130
        return 128 - rc if rc < 0 else rc


if __name__ == "__main__":
    sys.exit(main())

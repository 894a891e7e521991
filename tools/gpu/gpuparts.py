"""The onnxruntime-gpu wheel in parts small enough for the device tool, and back.

The GPU machine's image has the CPU build of onnxruntime and no network; the device tool carries at
most 64 MiB a call, the working tree included. So `prepare` downloads the wheel here, checks it
against the sha256 the package index reports, and cuts it into parts that each fit one call beside
the working tree; `check` (on the GPU machine) verifies every part, stashes them outside the
repository as they arrive, and joins them into the wheel again, refusing any byte that differs.

    manifest.json   what the wheel is (name, size, sha256, the index's URL) and, per part,
                    its file name, size and sha256 (docs: tools/gpu/README.md)

Pure file logic and subprocess calls to pip and git; no third-party imports.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

MiB = 2**20
CALL_LIMIT = 64 * MiB  # what one device call carries, the working tree included
PART_CAP = 60 * MiB  # the bound on a part
TREE_MARGIN = 4 * MiB  # room for the tree to grow between `prepare` and the GPU session
MANIFEST = "manifest.json"
MANIFEST_KIND = "memvln-edge onnxruntime-gpu wheel in parts"
STASH = Path("/tmp/memvln-gpu-wheel")  # outside the repository: survives the tool's tree syncs


class PartsError(Exception):
    """A missing, truncated or altered part or wheel; the message is one line for the user."""


def sha256_file(path: Path, chunk: int = 4 * MiB) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def part_limit(tree_bytes: int, call_limit: int = CALL_LIMIT, margin: int = TREE_MARGIN) -> int:
    """The largest part that fits one call beside a working tree of `tree_bytes`, at most 60 MiB.
    Raises PartsError when the tree alone leaves no room."""
    room = min(PART_CAP, call_limit - tree_bytes - margin)
    if room < MiB:
        raise PartsError(
            f"the working tree is {tree_bytes / MiB:.1f} MiB; expected well under "
            f"{call_limit / MiB:.0f} MiB so that a wheel part fits one device call beside it"
        )
    return room


def split_file(path: Path, out_dir: Path, max_part: int) -> list[dict[str, Any]]:
    """Cut `path` into the fewest parts of at most `max_part` bytes, of equal size but the last
    (named NAME.partIofN in `out_dir`); returns [{name, size, sha256}] in order."""
    if max_part <= 0:
        raise ValueError(f"max_part {max_part}; expected a positive byte count")
    size = path.stat().st_size
    n = max(1, math.ceil(size / max_part))
    each = math.ceil(size / n)
    out_dir.mkdir(parents=True, exist_ok=True)
    parts = []
    with open(path, "rb") as src:
        for i in range(1, n + 1):
            name = f"{path.name}.part{i}of{n}"
            data = src.read(each)
            (out_dir / name).write_bytes(data)
            parts.append(
                {"name": name, "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
            )
    return parts


def find_part(part: dict[str, Any], dirs: list[Path]) -> Path | None:
    """The first copy of `part` in `dirs` with its size and sha256; None when there is none."""
    for d in dirs:
        p = d / part["name"]
        if p.is_file() and p.stat().st_size == part["size"] and sha256_file(p) == part["sha256"]:
            return p
    return None


def missing_parts(manifest: dict[str, Any], dirs: list[Path]) -> list[str]:
    return [p["name"] for p in manifest["parts"] if find_part(p, dirs) is None]


def stash_parts(manifest: dict[str, Any], dirs: list[Path], stash: Path = STASH) -> dict[str, list]:
    """Copy every verified part found in `dirs` into `stash` (once); report stashed and missing."""
    stash.mkdir(parents=True, exist_ok=True)
    done, missing = [], []
    for part in manifest["parts"]:
        if find_part(part, [stash]) is not None:
            done.append(part["name"])
            continue
        src = find_part(part, dirs)
        if src is None:
            missing.append(part["name"])
            continue
        tmp = stash / (part["name"] + ".tmp")
        shutil.copyfile(src, tmp)
        os.replace(tmp, stash / part["name"])
        done.append(part["name"])
    return {"stashed": done, "missing": missing}


def join_parts(manifest: dict[str, Any], dirs: list[Path], out_dir: Path) -> Path:
    """The wheel rebuilt from its parts in `out_dir`, every part's and the whole's sha256 checked.
    An existing wheel with the right sha256 is kept. Raises PartsError naming what is wrong."""
    out = out_dir / manifest["wheel"]
    if (
        out.is_file()
        and out.stat().st_size == manifest["size"]
        and sha256_file(out) == manifest["sha256"]
    ):
        return out
    missing = missing_parts(manifest, dirs)
    if missing:
        where = ", ".join(str(d) for d in dirs)
        raise PartsError(
            f"{len(missing)} of {len(manifest['parts'])} wheel parts missing or altered "
            f"({', '.join(missing)}) in {where}; expected every part carried by its own call "
            "to one warm machine (python3 -m tools.gpu.prepare prints the calls)"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    h = hashlib.sha256()
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "wb") as dst:
        for part in manifest["parts"]:
            data = find_part(part, dirs).read_bytes()  # type: ignore[union-attr]
            h.update(data)
            dst.write(data)
    if h.hexdigest() != manifest["sha256"]:
        tmp.unlink()
        raise PartsError(
            f"joined {manifest['wheel']} has sha256 {h.hexdigest()}; expected "
            f"{manifest['sha256']} (the manifest's)"
        )
    os.replace(tmp, out)
    return out


def read_manifest(path: Path) -> dict[str, Any]:
    """The parts manifest at `path`. Raises PartsError when it is absent or not one."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise PartsError(
            f"{path}: cannot be read ({exc}); expected the manifest python3 -m tools.gpu.prepare writes"
        ) from None
    if not isinstance(data, dict) or data.get("kind") != MANIFEST_KIND:
        raise PartsError(f"{path}: not a wheel-parts manifest; expected kind {MANIFEST_KIND!r}")
    return data


def tree_bytes(repo: Path) -> int:
    """Bytes the device tool sends of `repo`: tracked and untracked-but-not-ignored files."""
    out = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=repo,
        capture_output=True,
        check=True,
    ).stdout
    total = 0
    for name in {n for n in out.decode(errors="surrogateescape").split("\0") if n}:
        p = repo / name
        if p.is_file() and not p.is_symlink():
            total += p.stat().st_size
    return total


def index_hash(package: str, version: str, python: str, platform: str) -> dict[str, Any]:
    """What the package index says of the one wheel pip would pick: file URL, sha256 and
    Requires-Dist (pip's own resolver, `install --dry-run --report`; nothing is installed)."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        cmd = [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed",
               "--no-deps", "--only-binary=:all:", "--python-version", python,
               "--platform", platform, "--target", str(Path(tmp) / "t"), "--report",
               str(report), "-q", f"{package}=={version}"]  # fmt: skip
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0 or not report.is_file():
            last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            raise PartsError(
                f"pip finds no {package}=={version} for cp{python.replace('.', '')} {platform} "
                f"({last}); expected a version the index has (pip index versions {package})"
            )
        (item,) = json.loads(report.read_text())["install"]
    info = item["download_info"]
    return {
        "url": info["url"],
        "wheel": info["url"].rsplit("/", 1)[-1],
        "sha256": info["archive_info"]["hashes"]["sha256"],
        "requires_dist": item["metadata"].get("requires_dist", []),
    }


def cuda_major(requires_dist: list[str]) -> int | None:
    """The CUDA major version a wheel was built for, from its nvidia-cuda-runtime requirement."""
    for req in requires_dist:
        name, _, rest = req.partition("~=")
        if name.strip().startswith("nvidia-cuda-runtime") and rest:
            digits = rest.split(".")[0].strip()
            if digits.isdigit():
                return int(digits)
    return None


def download(package: str, version: str, python: str, platform: str, dest: Path) -> Path:
    """`pip download` of the one wheel into `dest`; returns its path."""
    cmd = [sys.executable, "-m", "pip", "download", f"{package}=={version}", "--no-deps",
           "--python-version", python, "--platform", platform, "--only-binary=:all:",
           "-d", str(dest), "-q"]  # fmt: skip
    subprocess.run(cmd, check=True)
    wheels = sorted(dest.glob(f"{package.replace('-', '_')}-{version}-*.whl"))
    if not wheels:
        raise PartsError(f"pip download wrote no {package} {version} wheel into {dest}")
    return wheels[-1]


def device_steps(manifest: dict[str, Any], folder: str, tree: int) -> str:
    """The device-tool calls that move the parts, one per call, and run the check in the last."""
    parts = manifest["parts"]
    man = f"{folder}/{MANIFEST}"
    lines = [
        f"wheel {manifest['wheel']}: {manifest['size'] / MiB:.1f} MiB, sha256 {manifest['sha256']}",
        f"{len(parts)} parts of at most {max(p['size'] for p in parts) / MiB:.1f} MiB; the "
        f"working tree is {tree / MiB:.1f} MiB, so each call carries at most "
        f"{(tree + max(p['size'] for p in parts)) / MiB:.1f} MiB of the 64 MiB limit.",
        "",
        "On the GPU session (status: can_start_another true), make these device `run` calls back "
        "to back: a machine stays warm only about 30 s after a call, and each part is stashed in "
        f"{STASH} on that machine, which a fresh machine does not have.",
        "",
    ]
    for i, part in enumerate(parts, 1):
        last = i == len(parts)
        if last:
            cmd = (
                "set -o pipefail; PYTHONUNBUFFERED=1 python3 -m tools.gpu.check --out $OUT 2>&1 "
                "| tee $OUT/check.log"
            )
        elif i == 1:  # the checkpoints and exports need no GPU: they run while the parts travel
            cmd = "python3 -m tools.gpu.check --stash --build-in-background"
        else:
            cmd = "python3 -m tools.gpu.check --stash"
        carry = json.dumps([man, f"{folder}/{part['name']}"])
        timeout = 600 if last else 120
        lines.append(f"{i}. run(command={cmd!r}, carry={carry}, timeout_s={timeout})")
    lines += [
        "",
        "Each --stash call prints the parts stashed so far and the ones still missing. Call 1 "
        "also starts the checkpoints and exports detached (setsid; log "
        "/tmp/memvln-gpu-check/build.log), which need no GPU. The last call stashes the last "
        "part, waits for that build, joins and installs the wheel, and measures (target: under "
        "8 minutes; the report is rewritten after every model, so a timeout still returns what "
        "was measured): $OUT/gpu_check.json, $OUT/gpu_check.md, $OUT/check.log and "
        "$OUT/children.log (the tail of every child's stderr).",
        "If the report lists a model skipped 'over --budget-s' and device time is left, run the "
        "last command again at once: checkpoints, bundles and the installed wheel are reused "
        "from /tmp/memvln-gpu-check. --with-4b (on calls 1 and N alike) adds the 4B geometry: "
        "only if a first run's phases_s leaves room. Then give_back.",
        "If a call finds a fresh machine (a part is reported missing that an earlier call "
        "stashed), start again from call 1.",
    ]
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# python3 -m tools.gpu.prepare (tools/gpu/prepare.py)
# --------------------------------------------------------------------------------------------

PACKAGE = "onnxruntime-gpu"
VERSION = "1.31.1"  # the issue's: CUDA 13 and cuDNN 9 (cu13), what the GPU image's libraries are
PYTHON = "3.12"  # the GPU image's interpreter
PLATFORM = "manylinux_2_28_x86_64"


def prepare_main(argv: list[str] | None = None) -> int:
    import argparse

    repo = Path(__file__).resolve().parents[2]
    p = argparse.ArgumentParser(
        prog="python3 -m tools.gpu.prepare",
        description="Download the onnxruntime-gpu wheel, split it for the device tool, print the "
        "calls that move it and run python3 -m tools.gpu.check.",
    )
    p.add_argument("--dir", type=Path, default=repo / "gpu-wheel", help="ignored folder for it")
    p.add_argument("--version", default=VERSION)
    p.add_argument("--python-version", default=PYTHON)
    p.add_argument("--platform", default=PLATFORM)
    p.add_argument("--part-mib", type=float, default=None, help="part size (default: fit a call)")
    args = p.parse_args(argv)
    try:
        folder = args.dir.resolve()
        rel = os.path.relpath(folder, repo)
        ignored = subprocess.run(["git", "check-ignore", "-q", rel], cwd=repo).returncode == 0
        if rel.startswith("..") or not ignored:
            raise PartsError(
                f"--dir {args.dir}: not an ignored folder of the repository; expected one such "
                "as gpu-wheel/ (.gitignore), which the device tool sends only when carried"
            )
        index = index_hash(PACKAGE, args.version, args.python_version, args.platform)
        major = cuda_major(index["requires_dist"])
        if major != 13:
            print(
                f"prepare: warning: {index['wheel']} requires CUDA {major}, the GPU image has "
                "CUDA 13 libraries",
                file=sys.stderr,
            )
        wheel = folder / index["wheel"]
        if not (wheel.is_file() and sha256_file(wheel) == index["sha256"]):
            print(f"prepare: downloading {index['wheel']} ...", file=sys.stderr, flush=True)
            wheel = download(PACKAGE, args.version, args.python_version, args.platform, folder)
        got = sha256_file(wheel)
        if got != index["sha256"]:
            raise PartsError(f"{wheel}: sha256 {got}; expected {index['sha256']} (the index's)")
        tree = tree_bytes(repo)
        limit = int(args.part_mib * MiB) if args.part_mib else part_limit(tree)
        if tree + limit + 64 * 1024 > CALL_LIMIT:
            raise PartsError(
                f"--part-mib {limit / MiB:.1f} with a {tree / MiB:.1f} MiB working tree is over "
                "the 64 MiB a call carries; expected a smaller part size"
            )
        for old in folder.glob(f"{wheel.name}.part*"):
            old.unlink()
        manifest = {
            "kind": MANIFEST_KIND,
            "package": PACKAGE,
            "version": args.version,
            "wheel": wheel.name,
            "url": index["url"],
            "size": wheel.stat().st_size,
            "sha256": got,
            "sha256_source": "pip install --dry-run --report (the package index's hash)",
            "cuda_major": major,
            "requires_dist": index["requires_dist"],
            "part_limit": limit,
            "parts": split_file(wheel, folder, limit),
        }
        (folder / MANIFEST).write_text(json.dumps(manifest, indent=2) + "\n")
    except PartsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(device_steps(manifest, rel, tree))
    return 0

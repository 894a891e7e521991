"""tools/gpu/check.py: the CUDA provider measured in one command (issue 15), rehearsed on the CPU.

    python3 -m tools.gpu.check --stash --build-in-background   # first transfer call on the GPU
    python3 -m tools.gpu.check --stash                         # the other transfer calls
    python3 -m tools.gpu.check --out DIR                       # the last call: everything else
    python3 -m tools.gpu.check --provider cpu --out DIR --small  # here: the same, small sizes

From the repository root. The children it starts (the background build, the measurements, the
checkpoint maker) run as scripts from the project copy in WORK/project, which their PYTHONPATH
names, so that they import that copy's packages and tools/ rather than the repository's, which
the device tool re-syncs on every call.

Phases, each timed into the report's phases_s:

    stash     verify the wheel parts carried so far (gpu-wheel/manifest.json), copy to /tmp
    install   join the parts (every sha256 checked), pip install the wheel into a private target
              without network, copy this project's packages beside it; children get
              PYTHONPATH=ort:project (so the GPU onnxruntime shadows the image's CPU one) and
              LD_LIBRARY_PATH with the nvidia-* libraries of this interpreter's site-packages
    preflight versions, import paths, a float16 probe graph's node placement, the video frames
    build     checkpoints (bench; Qwen3-VL-2B with all 28 text layers; 4B with --with-4b) and
              fp16 / int4 bundles with the text head, in parallel (--jobs); needs no GPU, so
              --build-in-background starts it detached (setsid) while the other parts travel,
              and the last call waits for it and finds its checkpoints and bundles in --work
    measure   per model, one child each: the transformers reference (fp16 + SDPA on CUDA, fp32 on
              CPU), each bundle with reuse, fast-action vs 1/5/10 tokens, node placement
    report    gpu_check.json and gpu_check.md in --out, rewritten after every model

A phase that would start after --budget-s is skipped and listed in the report. Exit status: 0 all
measured; 1 something failed or was skipped (the report says what); 2 a usage error or missing
wheel parts (one line).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import site
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from tools.gpu import gpuparts, gpuprobe, gpureport

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]

STEPS = {"full": 5, "small": 2}


def models(small: bool, with_4b: bool) -> dict[str, list[str]]:
    """name -> tools/make_checkpoint.py arguments. Small: the 2B/4B widths at 2 text / 2 vision
    layers, for the CPU rehearsal."""
    cut = ["--text-layers", "2", "--vision-layers", "2"] if small else []
    out = {"bench": ["--size", "bench"], "2b": ["--size", "2b", *cut]}
    if with_4b:
        out["4b"] = ["--size", "4b", *cut]
    return out


class Check:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.t0 = time.perf_counter()
        self.work: Path = args.work
        self.project = self.work / "project"
        self.env = dict(os.environ, ORT_DISABLE_TELEMETRY="1", PYTHONUNBUFFERED="1")
        self.results: dict[str, Any] = {
            "check": "tools/gpu/check",
            "provider": args.provider,
            "small": args.small,
            "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "command": " ".join(sys.argv),
            "phases_s": {},
            "errors": [],
            "skipped": [],
            "models": {},
        }

    # -- bookkeeping ---------------------------------------------------------------------------
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def log(self, msg: str) -> None:
        print(f"[check {self.elapsed():6.1f}s] {msg}", file=sys.stderr, flush=True)

    def over_budget(self, what: str) -> bool:
        if self.elapsed() > self.args.budget_s:
            self.results["skipped"].append(f"{what}: over --budget-s {self.args.budget_s:.0f}")
            self.log(f"skip {what}: over budget")
            return True
        return False

    def child_timeout(self) -> float:
        # Leave room to write the report before the device tool's 600 s limit.
        return max(30.0, self.args.budget_s + self.args.grace_s - self.elapsed())

    def write(self) -> None:
        self.results["elapsed_s"] = round(self.elapsed(), 1)
        if self.args.out:
            gpureport.write_reports(self.results, self.args.out)
            self.collect_logs()

    def collect_logs(self, lines: int = 60) -> None:
        """The tail of every child's stderr (and the background build's log) in one file of
        --out, so a failure on the GPU machine can be read without another call."""
        logs = sorted((self.work / "logs").glob("*.log")) + [self.work / "build.log"]
        parts = []
        for log in (p for p in logs if p.is_file()):
            tail = log.read_text(errors="replace").splitlines()[-lines:]
            if tail:
                parts.append(f"==> {log.name} <==\n" + "\n".join(tail))
        (self.args.out / "children.log").write_text("\n\n".join(parts) + "\n")

    def phase(self, name: str, t0: float) -> None:
        self.results["phases_s"][name] = round(time.perf_counter() - t0, 1)

    def run(self, cmd: list[str], what: str, env: dict | None = None) -> str | None:
        """A child's stdout, or None after recording its failure (last stderr line). Its stderr
        is kept in WORK/logs/ (onnxruntime's provider errors go there)."""
        log = self.work / "logs" / ("".join(c if c.isalnum() else "_" for c in what) + ".log")
        log.parent.mkdir(parents=True, exist_ok=True)
        try:
            proc = subprocess.run(
                cmd,
                env=env or self.env,
                capture_output=True,
                text=True,
                timeout=self.child_timeout(),
                cwd=REPO,
            )
        except subprocess.TimeoutExpired as exc:
            err = exc.stderr.decode(errors="replace") if isinstance(exc.stderr, bytes) else ""
            log.write_text(err or "")
            self.results["errors"].append(f"{what}: timed out")
            return None
        log.write_text(proc.stderr)
        if proc.returncode != 0:
            tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
            self.results["errors"].append(f"{what}: exit {proc.returncode}: {tail}")
            self.log(f"{what} failed: {tail}")
            return None
        return proc.stdout

    def child_json(self, argv: list[str], what: str) -> dict[str, Any]:
        script = self.project / "tools" / "gpu" / "gpumeasure.py"
        out = self.run([sys.executable, str(script), *argv], what)
        if out is None:
            return {"error": self.results["errors"][-1]}
        return json.loads(out.strip().splitlines()[-1])

    # -- phases --------------------------------------------------------------------------------
    def stash(self) -> dict[str, Any] | None:
        path = self.args.wheel_dir / gpuparts.MANIFEST
        if not path.is_file():
            return None
        manifest = gpuparts.read_manifest(path)
        status = gpuparts.stash_parts(manifest, [self.args.wheel_dir], self.args.stash_dir)
        status["manifest"] = manifest
        return status

    def install(self, stash: dict[str, Any] | None, wheel: bool = True) -> None:
        """The GPU wheel (required on CUDA; on the CPU only when this interpreter can take it;
        not at all for a build, which needs no GPU) and the project, each in its own target;
        the children's PYTHONPATH puts them first."""
        paths = []
        if wheel and (ort := self.install_wheel_from(stash)) is not None:
            paths.append(str(ort))
        paths.append(str(self.install_project()))
        self.env["PYTHONPATH"] = os.pathsep.join(
            paths + [p for p in [os.environ.get("PYTHONPATH")] if p]
        )
        libs = gpuprobe.nvidia_lib_dirs(site.getsitepackages())
        if libs:
            old = os.environ.get("LD_LIBRARY_PATH")
            self.env["LD_LIBRARY_PATH"] = os.pathsep.join(libs + ([old] if old else []))

    def install_wheel_from(self, stash: dict[str, Any] | None) -> Path | None:
        if stash is None or stash["missing"]:
            manifest = self.args.wheel_dir / gpuparts.MANIFEST
            why = (
                f"{manifest} not found"
                if stash is None
                else f"parts missing: {', '.join(stash['missing'])}"
            )
            if self.args.provider == "cuda":
                raise gpuparts.PartsError(
                    f"onnxruntime-gpu wheel: {why}; expected the manifest and every part carried "
                    "first (python3 -m tools.gpu.prepare prints the calls)"
                )
            self.results["wheel"] = {"installed": False, "why": why}
            return None
        manifest = stash["manifest"]
        tag = f"cp{sys.version_info.major}{sys.version_info.minor}"
        if f"-{tag}-" in manifest["wheel"]:
            return self.install_wheel(manifest)
        if self.args.provider == "cuda":
            raise gpuparts.PartsError(
                f"{manifest['wheel']} is not for this Python ({tag}); expected the GPU image's "
                "python3 (3.12)"
            )
        gpuparts.join_parts(manifest, [self.args.stash_dir], self.work / "wheel")
        self.results["wheel"] = {
            "installed": False,
            "why": f"{manifest['wheel']} is not for this Python ({tag}); joined and verified only",
        }
        return None

    def install_wheel(self, manifest: dict[str, Any]) -> Path:
        target = self.work / "site-ort"
        marker = target / ".memvln-wheel-sha256"
        if marker.is_file() and marker.read_text().strip() == manifest["sha256"]:
            self.results["wheel"] = {"installed": True, "cached": True, "target": str(target)}
            return target
        wheel = gpuparts.join_parts(manifest, [self.args.stash_dir], self.work / "wheel")
        shutil.rmtree(target, ignore_errors=True)
        self.log(f"pip install {wheel.name} -> {target}")
        subprocess.run(
            [sys.executable, "-m", "pip", "install", "-q", "--no-index", "--no-deps",
             "--no-compile", "--no-cache-dir", "--target", str(target), str(wheel)],
            check=True,
        )  # fmt: skip
        marker.write_text(manifest["sha256"] + "\n")
        self.results["wheel"] = {
            "installed": True,
            "wheel": manifest["wheel"],
            "sha256": manifest["sha256"],
            "target": str(target),
        }
        return target

    def install_project(self) -> Path:
        """This checkout's packages, under their installed names, and tools/, copied into
        WORK/project: what the children import and run. A copy, not the repository itself,
        because the device tool re-syncs the repository on every call while a background build
        reads it (and a copy needs no build backend, whatever setuptools the image has)."""
        target = self.project
        tmp = target.with_name(target.name + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        skip = shutil.ignore_patterns("__pycache__", "*.pyc")
        for src, name in (("memvln_edge", "memvln_edge"), ("export", "memvln_export"),
                          ("profiles", "memvln_profiles"), ("tools", "tools")):  # fmt: skip
            shutil.copytree(REPO / src, tmp / name, ignore=skip)
        shutil.rmtree(target, ignore_errors=True)
        os.replace(tmp, target)
        return target

    def preflight(self) -> bool:
        n = self.args.fill + 1 + self.args.steps
        res = self.child_json(
            ["preflight", "--provider", self.args.provider, "--work", str(self.work),
             "--frames-file", str(self.frames_file), "--frames", str(n)],
            "preflight",
        )  # fmt: skip
        self.results["preflight"] = res
        if "error" in res:
            return False
        self.results["frames"] = res.pop("frames", None)
        self.precisions = list(res["export_attention"])
        bad = []
        site_ort = str(self.work / "site-ort")
        if self.results.get("wheel", {}).get("installed") and not res[
            "onnxruntime_file"
        ].startswith(site_ort):
            bad.append(f"onnxruntime imported from {res['onnxruntime_file']}, not the wheel")
        if self.args.provider == "cuda":
            probe = res["probe"]
            if "CUDAExecutionProvider" not in probe["session_providers"]:
                libs = {k: v for k, v in res.get("cuda_libs", {}).items() if v != "ok"}
                log = (self.work / "logs" / "preflight.log").read_text(errors="replace")
                said = [ln.strip() for ln in log.splitlines() if "Failed to" in ln][:2]
                bad.append(
                    f"CUDA provider did not load (libraries not loading: {libs or 'none'}; "
                    f"onnxruntime said: {' | '.join(said) or 'nothing'})"
                )
            elif "CUDAExecutionProvider" not in probe["nodes"]:
                bad.append("the probe graph ran no node on the CUDA provider")
        self.results["errors"] += [f"preflight: {b}" for b in bad]
        return not bad

    def build(self, names: dict[str, list[str]]) -> None:
        """Checkpoints, then every bundle, each step in parallel across models."""
        t0 = time.perf_counter()
        ckpts = {
            name: self.work / f"ckpt_{name}{'_small' if self.args.small else ''}" for name in names
        }
        with ThreadPoolExecutor(max_workers=len(names)) as pool:
            for name, ok in zip(names, pool.map(lambda n: self.checkpoint(n, names[n], ckpts[n]), names), strict=True):  # fmt: skip
                if ok:
                    self.results["models"].setdefault(name, {})["checkpoint"] = self.geometry(ckpts[name])  # fmt: skip
        self.phase("checkpoints", t0)
        t0 = time.perf_counter()
        jobs = [
            (n, p) for n in names if (ckpts[n] / "config.json").is_file() for p in self.precisions
        ]
        threads = max(1, (os.cpu_count() or 2) // max(1, min(self.args.jobs, len(jobs))))
        with ThreadPoolExecutor(max_workers=max(1, self.args.jobs)) as pool:
            list(pool.map(lambda j: self.export(j[0], j[1], ckpts[j[0]], threads), jobs))
        self.phase("exports", t0)
        self.ckpts = ckpts

    def checkpoint(self, name: str, argv: list[str], path: Path) -> bool:
        if (path / "config.json").is_file():
            return True
        self.log(f"checkpoint {name} {' '.join(argv)}")
        cmd = [sys.executable, str(self.project / "tools" / "make_checkpoint.py"), str(path), *argv]
        return self.run(cmd + ["--overwrite"], f"checkpoint {name}") is not None

    @staticmethod
    def geometry(path: Path) -> dict[str, Any]:
        cfg = json.loads((path / "config.json").read_text())
        tc, vc = cfg.get("text_config", {}), cfg.get("vision_config", {})
        size = sum(f.stat().st_size for f in path.glob("*.safetensors"))
        return {
            "path": str(path),
            "text_layers": tc.get("num_hidden_layers"),
            "hidden": tc.get("hidden_size"),
            "vision_layers": vc.get("depth"),
            "vision_hidden": vc.get("hidden_size"),
            "safetensors_mb": round(size / 2**20, 1),
        }

    def export(self, name: str, precision: str, ckpt: Path, threads: int) -> None:
        out = self.work / f"{ckpt.name}_{precision}"
        entry = self.results["models"].setdefault(name, {}).setdefault("exports", {})
        attention = self.results["preflight"]["export_attention"][precision]
        form = self.results["preflight"].get("export_int4_form", "fp16")
        extra = ["--int4-form", form] if precision == "int4" else []
        if (out / "manifest.json").is_file():
            entry[precision] = {"cached": True, "attention": attention, "mb": _mb(out), "path": str(out)}  # fmt: skip
            return
        self.log(f"export {name} {precision} (attention {attention}, {threads} threads)")
        env = dict(self.env, OMP_NUM_THREADS=str(threads))
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "memvln_export.cli", "--ckpt", str(ckpt), "--out", str(out),
               f"--{precision}", *extra, "--attention", attention, "--text-head",
               "--no-validate", "--overwrite", "--quiet"]  # fmt: skip
        ok = self.run(cmd, f"export {name} {precision}", env) is not None
        entry[precision] = {
            "ok": ok,
            "seconds": round(time.perf_counter() - t0, 1),
            "attention": attention,
            "mb": _mb(out) if ok else None,
            "path": str(out),
        }
        self.log(f"export {name} {precision}: {entry[precision]}")

    def measure(self, name: str) -> None:
        model = self.results["models"][name]
        ckpt = self.ckpts[name]
        chunk = str(self.results["preflight"]["decoder_chunk"])
        runs = model.setdefault("runs", {})
        common = ["--provider", self.args.provider, "--frames-file", str(self.frames_file),
                  "--fill", str(self.args.fill), "--steps", str(self.args.steps),
                  "--chunk", chunk, "--work", str(self.work)]  # fmt: skip
        fast = [] if self.args.no_fast_action else ["--fast-action"]
        ref_dtype = "fp16-sdpa" if self.args.provider == "cuda" else "fp32-sdpa"
        todo = [(f"reference-{ref_dtype}", ["reference", "--model", str(ckpt), *fast])]
        for prec in self.precisions:
            if model.get("exports", {}).get(prec, {}).get("mb"):
                bundle = str(self.work / f"{ckpt.name}_{prec}")
                todo.append((f"onnx-{prec}-reuse", ["bundle", "--model", bundle, *fast]))
        for key, argv in todo:
            if self.over_budget(f"{name} {key}"):
                return
            self.log(f"measure {name} {key}")
            base = gpuprobe.device_used_mb() if self.args.provider == "cuda" else None
            extra = ["--gpu-baseline-mb", str(base)] if base is not None else []
            runs[key] = self.child_json(argv + common + extra, f"{name} {key}")
            self.write()
        placement = model.setdefault("placement", {})
        for prec in self.precisions:
            if f"onnx-{prec}-reuse" not in runs or self.over_budget(f"{name} {prec} placement"):
                continue
            self.log(f"placement {name} {prec}")
            bundle = str(self.work / f"{ckpt.name}_{prec}")
            placement[prec] = self.child_json(
                ["placement", "--model", bundle, *common], f"{name} {prec} placement"
            )
            self.write()

    # -- the build in the background ------------------------------------------------------------
    @property
    def build_pid_file(self) -> Path:
        return self.work / "build.pid"

    def build_running(self) -> int | None:
        """The pid of a background build still running, else None."""
        try:
            pid = int(self.build_pid_file.read_text())
            os.kill(pid, 0)
        except (OSError, ValueError):
            return None
        try:  # a zombie child of this process counts as finished
            if os.waitpid(pid, os.WNOHANG) != (0, 0):
                return None
        except ChildProcessError:
            pass
        return pid

    def start_background_build(self) -> dict[str, Any]:
        """`--build-only` from the project copy, in a new session (setsid): the device tool ends
        a call's processes when it returns, all but those."""
        pid = self.build_running()
        if pid is not None:
            return {"build": f"already running (pid {pid})"}
        self.install(None, wheel=False)
        argv = [sys.executable, str(self.project / "tools" / "gpu" / "check.py"), "--build-only",
                "--provider", self.args.provider, "--work", str(self.work),
                "--jobs", str(self.args.jobs), "--budget-s", "3000"]  # fmt: skip
        argv += ["--small"] * self.args.small + ["--with-4b"] * self.args.with_4b
        log = open(self.work / "build.log", "w")  # noqa: SIM115 - the child keeps it
        proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=log, stderr=log, start_new_session=True,
            cwd=self.work, env=self.env,
        )  # fmt: skip
        self.build_pid_file.write_text(str(proc.pid))
        return {"build": f"started (pid {proc.pid}), log {self.work / 'build.log'}"}

    def wait_for_build(self) -> bool:
        """Block until a background build has finished; False if it outlasts --budget-s."""
        pid = self.build_running()
        if pid is None:
            return True
        t0 = time.perf_counter()
        self.log(f"waiting for the background build (pid {pid}; {self.work / 'build.log'})")
        while self.build_running() is not None:
            if self.elapsed() > self.args.budget_s:
                self.results["errors"].append(
                    f"background build (pid {pid}) still running at --budget-s; rerun the "
                    "check once it is done (its log: WORK/build.log)"
                )
                return False
            time.sleep(2)
        self.phase("wait_for_build", t0)
        return True

    def merge_build_record(self) -> None:
        """Export times of a background build (its own report in WORK/build.json)."""
        path = self.work / "build.json"
        if not path.is_file():
            return
        built = json.loads(path.read_text())
        self.results["background_build"] = {
            "phases_s": built.get("phases_s"),
            "errors": built.get("errors"),
            # The exports' fp16 / int4 passes are onnxruntime's own converters: this one's.
            "onnxruntime": built.get("preflight", {}).get("onnxruntime"),
        }
        self.results["errors"] += [f"background build: {e}" for e in built.get("errors", [])]
        for name, model in built.get("models", {}).items():
            for prec, exp in model.get("exports", {}).items():
                mine = self.results["models"].get(name, {}).get("exports", {}).get(prec)
                if mine is not None and mine.get("cached") and "seconds" in exp:
                    mine["seconds"] = exp["seconds"]
                    mine["built_in_background"] = True

    def main(self) -> int:
        args = self.args
        t0 = time.perf_counter()
        stash = self.stash()
        self.phase("stash", t0)
        self.work.mkdir(parents=True, exist_ok=True)
        self.frames_file = self.work / "frames.npy"
        if args.stash or args.build_in_background:
            if stash is None and args.stash:
                raise gpuparts.PartsError(
                    f"{args.wheel_dir / gpuparts.MANIFEST}: not found; expected it carried with "
                    "each part"
                )
            status = {k: v for k, v in (stash or {}).items() if k != "manifest"}
            if args.build_in_background:
                status.update(self.start_background_build())
            print(json.dumps(status))
            return 0
        if args.build_only:
            return self.build_only()
        if not self.wait_for_build():
            self.write()
            return 1
        t0 = time.perf_counter()
        self.install(stash)
        self.phase("install", t0)
        t0 = time.perf_counter()
        ok = self.preflight()
        self.phase("preflight", t0)
        self.write()
        if not ok:
            self.log("preflight failed; report written")
            return 1
        names = models(args.small, args.with_4b)
        self.build(names)
        self.merge_build_record()
        self.write()
        t0 = time.perf_counter()
        for name in names:
            if name in self.results["models"] and not self.over_budget(f"{name} measurements"):
                self.measure(name)
        self.phase("measure", t0)
        self.write()
        self.log(f"report: {args.out}")
        print(json.dumps(self.summary_line()))
        return 1 if self.results["errors"] or self.results["skipped"] else 0

    def summary_line(self) -> dict[str, Any]:
        """The last line of output: steps/s and the ratio to the reference per model and run."""
        speeds = {
            f"{name}/{key}": [run.get("steps_per_s"), run.get("speedup_vs_reference")]
            for name, model in self.results["models"].items()
            for key, run in model.get("runs", {}).items()
        }
        return {
            "check": "gpu",
            "provider": self.args.provider,
            "out": str(self.args.out),
            "elapsed_s": self.results["elapsed_s"],
            "steps_per_s_and_ratio": speeds,
            "errors": self.results["errors"],
            "skipped": self.results["skipped"],
        }

    def build_only(self) -> int:
        """Checkpoints and bundles, no GPU: the background half of the check (WORK/build.json)."""
        try:
            if not (self.project / "tools").is_dir():  # run by hand, not by --build-in-background
                self.install(None, wheel=False)
            self.results["preflight"] = self.child_json(
                ["preflight", "--provider", "cpu", "--work", str(self.work)], "build plan"
            )
            if "error" not in self.results["preflight"]:
                self.precisions = list(self.results["preflight"]["export_attention"])
                self.build(models(self.args.small, self.args.with_4b))
            (self.work / "build.json").write_text(json.dumps(self.results, indent=1) + "\n")
            self.log("background build done")
        finally:
            self.build_pid_file.unlink(missing_ok=True)
        return 0


def _mb(path: Path) -> float:
    return round(sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) / 2**20, 1)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python3 -m tools.gpu.check", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--out", type=Path, help="folder for gpu_check.json / gpu_check.md")
    p.add_argument("--provider", choices=("cuda", "cpu"), default="cuda")
    p.add_argument("--small", action="store_true", help="cut 2B (2 text / 2 vision layers)")
    p.add_argument("--with-4b", action="store_true", help="also the 4B geometry")
    p.add_argument("--stash", action="store_true", help="only verify and stash carried parts")
    p.add_argument(
        "--build-in-background",
        action="store_true",
        help="stash, then start the checkpoints and exports detached (the first transfer call)",
    )
    p.add_argument("--build-only", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--work", type=Path, default=Path("/tmp/memvln-gpu-check"))
    p.add_argument("--wheel-dir", type=Path, default=REPO / "gpu-wheel")
    p.add_argument("--stash-dir", type=Path, default=gpuparts.STASH)
    p.add_argument("--steps", type=int, default=None, help="timed steps (5; --small 2)")
    p.add_argument("--fill", type=int, default=44, help="frames pushed untimed (4/8/32 pyramid)")
    p.add_argument("--jobs", type=int, default=None, help="parallel exports (cuda 4, cpu 1)")
    p.add_argument("--budget-s", type=float, default=None, help="no phase starts after (450/1200)")
    p.add_argument("--grace-s", type=float, default=100.0, help="a child may run past the budget")
    p.add_argument("--no-fast-action", action="store_true")
    args = p.parse_args(argv)
    if not (args.stash or args.build_in_background or args.build_only) and args.out is None:
        print("error: --out DIR is required (or --stash)", file=sys.stderr)
        return 2
    cuda = args.provider == "cuda"
    args.steps = args.steps or STEPS["small" if args.small else "full"]
    args.jobs = args.jobs or (4 if cuda else 1)
    args.budget_s = args.budget_s or (450.0 if cuda else 1200.0)
    check = Check(args)
    try:
        return check.main()
    except gpuparts.PartsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        if args.out:
            check.results["errors"].append(str(exc))
            check.write()
        return 2


if __name__ == "__main__":
    raise SystemExit(main())

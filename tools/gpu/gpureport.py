"""tools/gpu/check.py's report: the measured children's JSON summarised into gpu_check.json and
gpu_check.md. Pure functions over plain dicts (tests/test_gpu_tools.py).

A model's `runs` map a label (`reference-fp16-sdpa`, `onnx-int4-reuse`, ...) to the JSON line of
one child (tools/gpu/gpumeasure.py): steps_per_s, latency_ms_mean per stage, tokens, actions,
logits of the timed steps, peak RSS, GPU memory, fast_action. `summarise` adds, per bundle run,
the ratio to the reference's steps/s, action agreement and the action-logit SQNR against the
reference on the same frames, and the host share of a step (total less vision and decoder).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

REPORT_JSON = "gpu_check.json"
REPORT_MD = "gpu_check.md"


def sqnr_db(reference: list[list[float]], other: list[list[float]]) -> float | None:
    """10 log10(sum ref^2 / sum (other - ref)^2) over every step's action logits; None when the
    step counts differ or there is nothing to compare; inf when they are equal."""
    if not reference or len(reference) != len(other):
        return None
    signal = noise = 0.0
    for r, o in zip(reference, other, strict=True):
        if len(r) != len(o):
            return None
        signal += sum(x * x for x in r)
        noise += sum((x - y) ** 2 for x, y in zip(r, o, strict=True))
    if noise == 0.0:
        return math.inf
    return 10.0 * math.log10(signal / noise) if signal > 0 else None


def host_ms(latency: dict[str, float]) -> float | None:
    """A step's time outside the vision and decoder calls (assemble, preprocess, glue)."""
    if "total" not in latency:
        return None
    model = sum(v for k, v in latency.items() if k.startswith("vision") or k == "decoder")
    return latency["total"] - model


def reference_key(runs: dict[str, Any]) -> str | None:
    return next((k for k in runs if k.startswith("reference")), None)


def summarise(results: dict[str, Any]) -> dict[str, Any]:
    """`results` with each run's comparisons to its model's reference filled in (in place)."""
    for model in results.get("models", {}).values():
        runs = model.get("runs", {})
        ref = runs.get(reference_key(runs) or "", {})
        for key, run in runs.items():
            if "latency_ms_mean" in run:
                run["host_ms"] = host_ms(run["latency_ms_mean"])
            if key.startswith("reference") or "steps_per_s" not in run:
                continue
            if "steps_per_s" in ref:
                run["speedup_vs_reference"] = run["steps_per_s"] / ref["steps_per_s"]
                acts = list(zip(run.get("actions", []), ref.get("actions", []), strict=False))
                run["agreement_with_reference"] = (
                    sum(a == b for a, b in acts) / len(acts) if acts else None
                )
                run["action_logit_sqnr_db"] = sqnr_db(ref.get("logits", []), run.get("logits", []))
    return results


def _f(x: Any, digits: int = 1) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        if math.isinf(x):
            return "inf"
        return f"{x:.{digits}f}"
    return str(x)


def _gpu_mb(run: dict[str, Any]) -> str:
    mem = run.get("gpu_memory") or {}
    parts = []
    if "torch_max_allocated_mb" in run:
        parts.append(f"torch peak {_f(run['torch_max_allocated_mb'], 0)}")
    if mem.get("process_mb") is not None:
        parts.append(f"process {_f(mem['process_mb'], 0)}")
    elif mem.get("device_used_minus_baseline_mb") is not None:
        parts.append(f"device +{_f(mem['device_used_minus_baseline_mb'], 0)}")
    return ", ".join(parts) or "-"


def _speed_table(runs: dict[str, Any]) -> list[str]:
    rows = [
        "| model | steps/s | x reference | vision immediate / short / long ms | decoder ms | "
        "host ms | total ms | tokens recomputed / reused | agreement | action-logit SQNR dB | "
        "GPU MiB | peak RSS MiB |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for key, run in runs.items():
        if "error" in run:
            rows.append(f"| {key} | failed: {run['error']} |" + " |" * 10)
            continue
        lat = run.get("latency_ms_mean", {})
        vision = " / ".join(_f(lat.get(f"vision_{t}")) for t in ("immediate", "short", "long"))
        if "vision" in lat:  # the reference encodes every tier in one call
            vision = f"{_f(lat['vision'])} (all tiers)"
        rows.append(
            f"| {key} | {_f(run.get('steps_per_s'), 2)} | {_f(run.get('speedup_vs_reference'), 2)} "
            f"| {vision} | {_f(lat.get('decoder'))} | {_f(run.get('host_ms'))} "
            f"| {_f(lat.get('total'))} | {_f(run.get('tokens_recomputed'), 0)} / "
            f"{_f(run.get('tokens_reused'), 0)} | {_f(run.get('agreement_with_reference'), 2)} "
            f"| {_f(run.get('action_logit_sqnr_db'))} | {_gpu_mb(run)} "
            f"| {_f(run.get('peak_rss_mb'), 0)} |"
        )
    return rows


def _fast_table(runs: dict[str, Any]) -> list[str]:
    rows = []
    for key, run in runs.items():
        fa = run.get("fast_action")
        if not fa:
            continue
        gen = fa.get("generate_ms", {})
        rows.append(
            f"| {key} | {_f(fa.get('fast_action_ms'))} | {_f(gen.get('1'))} | {_f(gen.get('5'))} "
            f"| {_f(gen.get('10'))} | {_f(fa.get('fast_action_speedup'), 2)} |"
        )
    if not rows:
        return []
    head = [
        "| model | fast action ms | 1 token ms | 5 tokens ms | 10 tokens ms | 10 tokens / fast |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    return head + rows


def _placement_table(placement: dict[str, Any]) -> list[str]:
    rows = [
        "| bundle | graph | session providers | nodes per provider | heavy ops on CPU | "
        "all ops on CPU | Memcpy nodes | CPU share of profiled kernel time |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for bundle, res in placement.items():
        if "error" in res:
            rows.append(f"| {bundle} | failed: {res['error']} | | | | | | |")
            continue
        for graph, g in res.get("graphs", {}).items():
            provs = ", ".join(_short(p) for p in g["session_providers"])
            nodes = ", ".join(f"{_short(p)} {n}" for p, n in g["nodes"].items())
            if any(p != "CPUExecutionProvider" for p in g["session_providers"]):
                heavy = ", ".join(f"{op} {n}" for op, n in g["heavy_cpu_ops"].items()) or "none"
                ops = ", ".join(f"{op} {n}" for op, n in g["cpu_ops"].items()) or "none"
            else:
                heavy = ops = "all (no GPU provider)"
            rows.append(
                f"| {bundle} | {graph} | {provs} | {nodes or '-'} | {heavy} | {ops} | "
                f"{g['memcpy_nodes']} | {_f(g['cpu_kernel_share'], 3)} |"
            )
    return rows


def _short(provider: str) -> str:
    return provider.removesuffix("ExecutionProvider")


def markdown(results: dict[str, Any]) -> str:
    pre = results.get("preflight", {})
    lines = [
        f"# GPU check ({results.get('provider')}{', small sizes' if results.get('small') else ''})",
        "",
        f"- started {results.get('started')}, {results.get('elapsed_s')} s; "
        f"phases (s): {json.dumps(results.get('phases_s', {}))}",
        f"- GPU: {json.dumps(pre.get('gpu'))}; host: {json.dumps(pre.get('host'))}",
        f"- onnxruntime {pre.get('onnxruntime')} from {pre.get('onnxruntime_file')}; "
        f"torch {pre.get('torch')} (CUDA {pre.get('torch_cuda')}); transformers "
        f"{pre.get('transformers')}; onnx {pre.get('onnx')}; Python {pre.get('python')}",
        f"- wheel: {json.dumps(results.get('wheel'))}",
        f"- frames: {results.get('frames')}",
    ]
    if results.get("background_build"):
        lines.append(f"- background build: {json.dumps(results['background_build'])}")
    for item in results.get("errors", []):
        lines.append(f"- **error**: {item}")
    for item in results.get("skipped", []):
        lines.append(f"- skipped: {item}")
    for name, model in results.get("models", {}).items():
        lines += ["", f"## {name}", "", f"- checkpoint: {json.dumps(model.get('checkpoint'))}"]
        for prec, exp in model.get("exports", {}).items():
            lines.append(f"- export {prec}: {json.dumps(exp)}")
        runs = model.get("runs", {})
        if runs:
            lines += ["", *_speed_table(runs)]
            fast = _fast_table(runs)
            if fast:
                lines += ["", "Fast action against 1/5/10 decoded tokens (same frames):", "", *fast]
        placement = model.get("placement", {})
        if placement:
            lines += [
                "",
                "Node placement (onnxruntime profiler):",
                "",
                *_placement_table(placement),
            ]
            for bundle, res in placement.items():
                for w in res.get("warnings", []):
                    lines.append(f"- **{bundle}** {w}")
    return "\n".join(lines) + "\n"


def _json_safe(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return str(x)
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_json_safe(v) for v in x]
    return x


def write_reports(results: dict[str, Any], out_dir: Path) -> tuple[Path, Path]:
    """gpu_check.json and gpu_check.md in `out_dir`, each replaced atomically."""
    out_dir.mkdir(parents=True, exist_ok=True)
    summarise(results)
    paths = (out_dir / REPORT_JSON, out_dir / REPORT_MD)
    texts = (json.dumps(_json_safe(results), indent=1) + "\n", markdown(results))
    for path, text in zip(paths, texts, strict=True):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    return paths

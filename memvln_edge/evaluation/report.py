"""The profiler's outputs: report.json (schema in docs/report-schema.md), report.md and two plots.

``build_report`` turns an ``EvalRun`` into the report dict (pure: no I/O); ``write_report`` writes

    report.json   the full report, strict JSON (non-finite numbers are null)
    report.md     tables: speed and memory, closed-loop metrics, deltas, fidelity, fast action
    latency.png   stacked bars of the per-stage p50 latency per model
    sr.png        SR per model with its 95% bootstrap CI

Plots use matplotlib's Agg backend; without matplotlib they are skipped with a note on stderr.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from memvln_edge.evaluation import fidelity as fidelity_mod
from memvln_edge.evaluation.records import EpisodeResult, EvalRun, ModelRun
from memvln_edge.evaluation.stats import (
    DEFAULT_RESAMPLES,
    bootstrap_ci,
    mcnemar_exact,
    paired_bootstrap_ci,
    percentiles,
)
from memvln_edge.hostinfo import host_description, host_line
from memvln_edge.metrics import METRIC_KEYS, aggregate

SCHEMA_VERSION = 1
REPORT_JSON, REPORT_MD, LATENCY_PNG, SR_PNG = "report.json", "report.md", "latency.png", "sr.png"
DELTA_METRICS = ("ne", "os", "sr", "spl", "ndtw")
OTHER_STAGE = "other"  # total minus the named stages of the step (bookkeeping, Python overhead)
RSS_NOTE = (
    "peak_rss_bytes is this process's peak resident set size (ru_maxrss) after the model ran; "
    "models run in model_order, so each value includes every model before it"
)

TOP_KEYS = (
    "schema_version",
    "kind",
    "created",
    "config",
    "episodes",
    "reference",
    "model_order",
    "models",
    "per_episode",
)
MODEL_KEYS = (
    "label",
    "kind",
    "policy",
    "path",
    "precision",
    "episodes",
    "resumed_episodes",
    "decisions",
    "faults",
    "fps",
    "latency_ms",
    "tokens_recomputed_mean",
    "tokens_reused_mean",
    "peak_rss_bytes",
    "gpu_memory_bytes",
    "bundle_size_bytes",
    "metrics",
    "sr",
    "sr_ci95",
    "fast_action",
    "fast_action_speedup",
)
COMPARED_KEYS = (
    "sr_reference",
    "sr_delta",
    "sr_delta_ci95",
    "sr_mcnemar_p",
    "sr_discordant",
    "deltas",
    "fidelity",
    "action_agreement",
    "kl_mean",
    "logit_sqnr_db",
)
LATENCY_KEYS = ("p50", "p90", "p99", "mean")


# --------------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------------


def latency_summary(step_latencies: Sequence[dict[str, float]]) -> dict[str, dict[str, float]]:
    """p50/p90/p99/mean per stage over steps; a stage absent from a step counts as 0 ms there.

    Stages keep their first-seen order, then ``other`` (total minus the named stages), then
    ``total``. Empty input gives an empty dict.
    """
    stages: list[str] = []
    for lat in step_latencies:
        stages += [k for k in lat if k != "total" and k not in stages]
    if not step_latencies:
        return {}
    out = {}
    columns = {s: [float(lat.get(s, 0.0)) for lat in step_latencies] for s in stages}
    totals = [float(lat.get("total", sum(lat.values()))) for lat in step_latencies]
    named = np.sum([columns[s] for s in stages], axis=0) if stages else np.zeros(len(totals))
    columns[OTHER_STAGE] = [max(0.0, t - n) for t, n in zip(totals, named, strict=True)]
    columns["total"] = totals
    for stage, values in columns.items():
        out[stage] = {**percentiles(values), "mean": float(np.mean(values))}
    return out


def _steps(results: Sequence[EpisodeResult]) -> list:
    return [s for r in results for s in r.steps if not s.fault]


def _model_block(mrun: ModelRun, n_resamples: int, seed: int) -> dict[str, Any]:
    steps = _steps(mrun.episodes)
    latency = latency_summary([s.latency_ms for s in steps])
    mean_total = latency.get("total", {}).get("mean")
    per_ep = [r.metrics for r in mrun.episodes]
    sr_values = [m["sr"] for m in per_ep]
    fast = mrun.fast_action
    info = mrun.entry.info
    return {
        "label": mrun.entry.label,
        "kind": mrun.entry.kind,
        "policy": mrun.policy_name,
        "path": mrun.entry.path,
        "precision": info.get("precision"),
        "episodes": len(mrun.episodes),
        "resumed_episodes": mrun.resumed_episodes,
        "decisions": len(steps),
        "faults": sum(s.fault for r in mrun.episodes for s in r.steps),
        "fps": 1000.0 / mean_total if mean_total else None,
        "latency_ms": latency,
        "tokens_recomputed_mean": float(np.mean([s.tokens_recomputed for s in steps]))
        if steps
        else None,
        "tokens_reused_mean": float(np.mean([s.tokens_reused for s in steps])) if steps else None,
        "peak_rss_bytes": mrun.peak_rss_bytes,
        "gpu_memory_bytes": mrun.gpu_memory_bytes,
        "bundle_size_bytes": info.get("bundle_size_bytes"),
        "metrics": {k: v for k, v in aggregate(per_ep).items() if k in METRIC_KEYS},
        "sr": float(np.mean(sr_values)),
        "sr_ci95": list(bootstrap_ci(sr_values, n_resamples, seed=seed)),
        "fast_action": fast,
        "fast_action_speedup": fast.get("fast_action_speedup") if fast else None,
    }


def _compared_block(mrun: ModelRun, ref: ModelRun, n_resamples: int, seed: int) -> dict[str, Any]:
    ref_by_id = {r.episode_id: r.metrics for r in ref.episodes}
    ids = [r.episode_id for r in mrun.episodes]
    mine = [r.metrics for r in mrun.episodes]
    theirs = [ref_by_id[i] for i in ids]
    deltas = {}
    for k in DELTA_METRICS:
        a, b = [m[k] for m in theirs], [m[k] for m in mine]
        ci = paired_bootstrap_ci(a, b, n_resamples, seed=seed)
        deltas[k] = {"reference": float(np.mean(a)), "model": float(np.mean(b))}
        deltas[k].update({"delta": float(np.mean(b) - np.mean(a)), "ci95": list(ci)})
    test = mcnemar_exact([m["sr"] for m in theirs], [m["sr"] for m in mine])
    fid = fidelity_mod.summarize(mrun.fidelity or [])
    return {
        "sr_reference": deltas["sr"]["reference"],
        "sr_delta": deltas["sr"]["delta"],
        "sr_delta_ci95": deltas["sr"]["ci95"],
        "sr_mcnemar_p": test.p_value,
        "sr_discordant": {"reference_only": test.reference_only, "model_only": test.model_only},
        "deltas": deltas,
        "fidelity": fid,
        "action_agreement": fid["action_agreement"],
        "kl_mean": fid["kl_mean"],
        "logit_sqnr_db": fid["logit_sqnr_db"],
    }


def build_report(
    run: EvalRun, kind: str, n_resamples: int = DEFAULT_RESAMPLES, bootstrap_seed: int = 0
) -> dict[str, Any]:
    """The report dict of ``run`` (``kind`` "profile" or "eval"); see docs/report-schema.md."""
    settings = run.settings
    models: dict[str, Any] = {}
    for label, mrun in run.models.items():
        block = _model_block(mrun, n_resamples, bootstrap_seed)
        if run.reference is not None and label != run.reference:
            ref = run.models[run.reference]
            block.update(_compared_block(mrun, ref, n_resamples, bootstrap_seed))
        models[label] = block
    per_episode = {
        label: [
            {
                "episode_id": r.episode_id,
                "seed": r.seed,
                "decisions": len(r.steps),
                "stop_called": r.stop_called,
                **r.metrics,
            }
            for r in mrun.episodes
        ]
        for label, mrun in run.models.items()
    }
    return _finite(
        {
            "schema_version": SCHEMA_VERSION,
            "kind": kind,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "host": host_description(),
            "config": {
                **asdict(settings),
                "env": settings.env_spec,
                "bootstrap_resamples": n_resamples,
                "bootstrap_seed": bootstrap_seed,
                "rss_note": run.rss_note or RSS_NOTE,
            },
            "episodes": [ep.episode_id for ep in run.episodes],
            "reference": run.reference,
            "model_order": list(run.models),
            "models": models,
            "per_episode": per_episode,
        }
    )


def _finite(obj: Any) -> Any:
    """Strict JSON: NaN and infinities become null, numpy scalars become Python numbers."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def validate_report(report: dict[str, Any]) -> None:
    """Raise ValueError naming the missing keys (the schema of docs/report-schema.md)."""
    missing = [k for k in TOP_KEYS if k not in report]
    if report.get("schema_version") != SCHEMA_VERSION:
        missing.append(f"schema_version == {SCHEMA_VERSION}")
    for label, block in report.get("models", {}).items():
        keys = MODEL_KEYS + (
            COMPARED_KEYS
            if label != report.get("reference") and report.get("reference") is not None
            else ()
        )
        missing += [f"models.{label}.{k}" for k in keys if k not in block]
        for stage, lat in block.get("latency_ms", {}).items():
            missing += [
                f"models.{label}.latency_ms.{stage}.{k}" for k in LATENCY_KEYS if k not in lat
            ]
    if missing:
        raise ValueError(f"report does not match schema {SCHEMA_VERSION}: missing {missing}")


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def write_report(report: dict[str, Any], out: str | Path) -> list[Path]:
    """Write report.json, report.md and the plots into ``out``; returns the paths written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [_atomic_write(out / REPORT_JSON, json.dumps(report, indent=2, allow_nan=False))]
    written.append(_atomic_write(out / REPORT_MD, render_markdown(report)))
    try:
        import matplotlib
    except ImportError:
        print("memvln-edge: matplotlib is not installed; skipping the plots", file=sys.stderr)
        return written
    matplotlib.use("Agg")
    written.append(plot_latency(report, out / LATENCY_PNG))
    written.append(plot_sr(report, out / SR_PNG))
    return written


def _atomic_write(path: Path, text: str) -> Path:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text if text.endswith("\n") else text + "\n")
    os.replace(tmp, path)
    return path


def _fmt(value: Any, digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_fmt(v, digits) for v in value) + "]"
    return str(value)


def _mib(value: int | None) -> str:
    return "-" if value is None else f"{value / 2**20:.1f}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def render_markdown(report: dict[str, Any]) -> str:
    """report.md: one table per concern, all numbers taken from the report dict."""
    cfg, models = report["config"], report["models"]
    lines = [
        f"# memvln-edge {report['kind']} report",
        "",
        f"{len(report['episodes'])} episodes of `{cfg['env']}` (seeds {cfg['seed']}.."
        f"{cfg['seed'] + cfg['episodes'] - 1}), max {cfg['max_steps']} low-level steps, "
        f"frames {cfg['resolution']}x{cfg['resolution']}, profile `{cfg['profile']}`. "
        f"Reference: `{report['reference'] or '-'}`.",
        "",
        *([f"Host: {host_line(report['host'])}.", ""] if report.get("host") else []),
        "## Speed and memory",
        "",
    ]
    rows = []
    for label, m in models.items():
        total = m["latency_ms"].get("total", {})
        rows.append(
            [
                label,
                _fmt(m["precision"]),
                _fmt(m["fps"]),
                _fmt(total.get("p50")),
                _fmt(total.get("p90")),
                _fmt(total.get("p99")),
                _fmt(m["tokens_recomputed_mean"], 1),
                _fmt(m["tokens_reused_mean"], 1),
                _mib(m["peak_rss_bytes"]),
                _mib(m["gpu_memory_bytes"]),
                _mib(m["bundle_size_bytes"]),
            ]
        )
    lines += _table(
        [
            "model",
            "precision",
            "fps",
            "p50 ms",
            "p90 ms",
            "p99 ms",
            "recomputed",
            "reused",
            "peak RSS MiB",
            "GPU MiB",
            "size MiB",
        ],
        rows,
    )
    lines += ["", f"Peak RSS: {RSS_NOTE}.", "", "### Latency per stage (p50 / p90 / p99 ms)", ""]
    stages = list(dict.fromkeys(s for m in models.values() for s in m["latency_ms"]))
    rows = [
        [label]
        + [
            "/".join(_fmt(m["latency_ms"][s][p], 1) for p in ("p50", "p90", "p99"))
            if s in m["latency_ms"]
            else "-"
            for s in stages
        ]
        for label, m in models.items()
    ]
    lines += _table(["model", *stages], rows)
    lines += ["", "## Closed loop", ""]
    rows = [
        [label]
        + [_fmt(m["metrics"].get(k), 3) for k in DELTA_METRICS]
        + [_fmt(m["sr_ci95"], 3), _fmt(m["metrics"].get("steps"), 1)]
        for label, m in models.items()
    ]
    lines += _table(["model", *DELTA_METRICS, "SR 95% CI", "steps"], rows)
    compared = {k: m for k, m in models.items() if "sr_delta" in m}
    if compared:
        lines += [
            "",
            f"## Deltas to `{report['reference']}` (paired bootstrap 95% CI over "
            "episodes; McNemar exact p for SR)",
            "",
        ]
        rows = [
            [label]
            + [
                f"{_fmt(m['deltas'][k]['delta'], 3)} {_fmt(m['deltas'][k]['ci95'], 3)}"
                for k in DELTA_METRICS
            ]
            + [
                _fmt(m["sr_mcnemar_p"], 3),
                f"{m['sr_discordant']['reference_only']}/{m['sr_discordant']['model_only']}",
            ]
            for label, m in compared.items()
        ]
        lines += _table(
            ["model", *(f"d{k}" for k in DELTA_METRICS), "McNemar p", "ref-only/model-only"], rows
        )
        lines += ["", "## Open-loop fidelity (reference trajectories replayed)", ""]
        rows = [
            [
                label,
                _fmt(f["steps"]),
                _fmt(f["action_agreement"], 4),
                _fmt(f["kl_mean"], 5),
                _fmt(f["kl_max"], 5),
                "inf" if f["logits_identical"] else _fmt(f["logit_sqnr_db"], 1),
                _fmt(f["faults"]),
            ]
            for label, m in compared.items()
            for f in [m["fidelity"]]
        ]
        lines += _table(
            ["model", "steps", "top-1 agreement", "KL mean", "KL max", "SQNR dB", "faults"], rows
        )
    lines += ["", "## Fast action vs autoregressive decoding (ms, median over frames)", ""]
    rows = []
    for label, m in models.items():
        fa = m["fast_action"]
        if fa:
            gen = fa["generate_ms"]
            rows.append(
                [label, _fmt(fa["frames"]), _fmt(fa["fast_action_ms"], 1)]
                + [_fmt(gen.get(str(n)), 1) for n in (1, 5, 10)]
                + [_fmt(m["fast_action_speedup"])]
            )
        else:
            rows.append([label, "-", "-", "-", "-", "-", "-"])
    lines += _table(
        [
            "model",
            "frames",
            "fast action",
            "1 token",
            "5 tokens",
            "10 tokens",
            "speedup (10 tokens / fast)",
        ],
        rows,
    )
    return "\n".join(lines) + "\n"


def plot_latency(report: dict[str, Any], path: Path) -> Path:
    """Stacked bars: per-stage p50 latency (ms) per model, ``total`` left out."""
    import matplotlib.pyplot as plt

    models = report["models"]
    labels = list(models)
    stages = list(
        dict.fromkeys(s for m in models.values() for s in m["latency_ms"] if s != "total")
    )
    fig, ax = plt.subplots(figsize=(max(4.0, 1.4 * len(labels) + 2), 4.0))
    bottom = np.zeros(len(labels))
    for stage in stages:
        values = np.array([models[k]["latency_ms"].get(stage, {}).get("p50", 0.0) for k in labels])
        ax.bar(labels, values, bottom=bottom, label=stage)
        bottom += values
    ax.set_ylabel("p50 latency per stage (ms)")
    ax.set_title("Latency breakdown per decision")
    ax.legend(fontsize="small")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_sr(report: dict[str, Any], path: Path) -> Path:
    """SR per model with the 95% bootstrap CI as error bars; compared models note their delta."""
    import matplotlib.pyplot as plt

    models = report["models"]
    labels = list(models)
    sr = np.array([models[k]["sr"] for k in labels], dtype=float)
    ci = np.array([models[k]["sr_ci95"] for k in labels], dtype=float)
    err = np.clip(np.stack([sr - ci[:, 0], ci[:, 1] - sr]), 0.0, None)
    fig, ax = plt.subplots(figsize=(max(4.0, 1.4 * len(labels) + 2), 4.0))
    ax.bar(labels, sr, yerr=err, capsize=6, color="tab:blue")
    for i, k in enumerate(labels):
        if "sr_delta" in models[k]:
            lo, hi = models[k]["sr_delta_ci95"]
            ax.annotate(
                f"d={models[k]['sr_delta']:+.2f}\n[{lo:+.2f}, {hi:+.2f}]",
                (i, ci[i, 1]),
                ha="center",
                va="bottom",
                fontsize="small",
            )
    ax.set_ylim(0.0, 1.15)
    ax.set_ylabel("success rate (SR)")
    ax.set_title(f"SR over {len(report['episodes'])} episodes (95% bootstrap CI)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path

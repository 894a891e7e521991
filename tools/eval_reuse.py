"""Fidelity of approximate KV reuse on the shipped MiniWorld policy, against exact reuse.

    python -m tools.eval_reuse [--work DIR] [--env miniworld:hallway] [--episodes 100]
                               [--seed 0] [--refresh 4,8,16,0] [--precision int8]
                               [--max-steps 500] [--profile cpu]

Exports the shipped policy (memvln_edge/data/miniworld-policy) once into --work (memvln-export's
default recipe for --precision, without validation), then runs the profiler's own machinery
(memvln_edge.evaluation: run_models, build_report) with the bundle under exact reuse as the
model the others are compared with and the same bundle under approximate reuse at each
--refresh interval (0 = never) as the compared models, on the same episodes and seeds:
closed-loop SR/SPL with paired bootstrap CIs of the deltas and McNemar's exact test on SR, and
open-loop top-1 agreement, KL(exact || approximate) and logit SQNR from replaying exact reuse's
trajectories. Results are kept in --work/<env>/ (report.json, report.md), so an interrupted run
resumes. Ends with one JSON line on stdout (the per-model summary).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from memvln_edge.defaults import SHIPPED_CHECKPOINT
from memvln_edge.errors import MemVLNError
from memvln_edge.evaluation.models import bundle_entry
from memvln_edge.evaluation.records import EvalSettings
from memvln_edge.evaluation.report import build_report, write_report
from memvln_edge.evaluation.runner import run_models
from memvln_edge.profiles import load_profile
from tools.common import bundle_once, refresh_list


def entries(bundle: Path, profile: Any, refreshes: list[int]) -> list:
    """ModelEntry for exact reuse, then one per refresh interval (labels exact, approx-r4, ...)."""
    out = []
    for mode, refresh in [("exact", 1)] + [("approximate", r) for r in refreshes]:
        label = (
            "exact" if mode == "exact" else f"approx-{'r' + str(refresh) if refresh else 'never'}"
        )
        prof = replace(profile, reuse=mode, refresh=refresh)
        entry, _ = bundle_entry(str(bundle), label, prof)
        out.append(entry)
    return out


def summary(report: dict) -> dict:
    rows = {}
    for label, m in report["models"].items():
        row = {
            "episodes": m["episodes"],
            "decisions": m["decisions"],
            "sr": m["sr"],
            "spl": m["metrics"].get("spl"),
            "fps": m["fps"],
            "tokens_recomputed_mean": m["tokens_recomputed_mean"],
            "tokens_reused_mean": m["tokens_reused_mean"],
        }
        if label != report["reference"]:
            row.update(
                sr_delta=m["sr_delta"],
                sr_delta_ci95=m["sr_delta_ci95"],
                spl_delta=m["deltas"]["spl"]["delta"],
                spl_delta_ci95=m["deltas"]["spl"]["ci95"],
                sr_mcnemar_p=m["sr_mcnemar_p"],
                sr_discordant=m["sr_discordant"],
                action_agreement=m["action_agreement"],
                kl_mean=m["kl_mean"],
                logit_sqnr_db=m["logit_sqnr_db"],
            )
        rows[label] = row
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", default="runs/eval_reuse")
    parser.add_argument("--env", default="miniworld:hallway")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-steps", type=int, default=500)
    parser.add_argument("--refresh", default="4,8,16,0")
    parser.add_argument("--precision", default="int8", choices=("fp32", "int8"))
    parser.add_argument("--profile", default="cpu")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    refreshes = refresh_list(args.refresh)
    if refreshes is None:
        print(f"error: --refresh {args.refresh!r}; expected integers >= 0", file=sys.stderr)
        return 2

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    bundle = work / f"miniworld-policy-{args.precision}"
    bundle_once(SHIPPED_CHECKPOINT, bundle, args.precision, "--no-validate")
    try:
        settings = EvalSettings(
            env=args.env,
            episodes=args.episodes,
            seed=args.seed,
            max_steps=args.max_steps,
            profile=args.profile,
            fast_action_frames=0,
        ).validate()
        profile = load_profile(args.profile)
    except MemVLNError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = work / settings.env_spec.replace(":", "-")
    models = entries(bundle, profile, refreshes)
    run = run_models(settings, models, out, reference="exact", progress=not args.no_progress)
    report = build_report(run, "profile")
    for path in write_report(report, out):
        print(f"eval_reuse: wrote {path}", file=sys.stderr)
    rows = summary(report)
    for label, r in rows.items():
        extra = (
            f"  dSR {r['sr_delta']:+.3f} {r['sr_delta_ci95']}  p {r['sr_mcnemar_p']:.3f}  "
            f"agree {r['action_agreement']:.3f}  KL {r['kl_mean']:.2e}"
            if "sr_delta" in r
            else ""
        )
        print(
            f"{label:12s} SR {r['sr']:.3f} SPL {r['spl']:.3f}  recomputed "
            f"{r['tokens_recomputed_mean']:.1f} reused {r['tokens_reused_mean']:.1f}{extra}",
            file=sys.stderr,
        )
    print(
        json.dumps(
            {
                "bench": "eval_reuse",
                "machine": report["host"],
                "env": settings.env_spec,
                "episodes": args.episodes,
                "seed": args.seed,
                "precision": args.precision,
                "profile": args.profile,
                "models": rows,
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

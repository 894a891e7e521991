"""`memvln-edge eval` and `memvln-edge profile` (docs/evaluation.md).

    memvln-edge profile --reference CKPT --bundle DIR [--bundle DIR2 ...] [--compare-reference CKPT]
                        --env miniworld[:NAME] --episodes N --seed S [--max-steps M] [--profile P]
                        --out DIR [--overwrite]
    memvln-edge eval    [--bundle DIR | --reference CKPT] --env ... --episodes N --seed S --out DIR
    memvln-edge eval    --list-envs
    ... --ray [ADDRESS] [--ray-workers N] [--ray-cpus-per-worker C] [--ray-gpus-per-worker G]

With no model, both run the shipped MiniWorld policy (its default bundle; for `profile` its
checkpoint as the reference too), as `memvln-edge run` does, and say so on stderr. ``--ray``
shards the episodes over Ray actors (``memvln_edge.evaluation.sharded``) into the same
``results.jsonl``.

``memvln_edge.cli`` adds them to its parser with ``add_eval`` and ``add_profile``; each
subcommand's ``func`` returns the exit status. Bad input raises MemVLNError (the CLI prints
``error: ...`` and exits 2, naming flags where a SettingError names fields) before any model is
loaded. The models come from ``memvln_edge.evaluation.models``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from memvln_edge import defaults
from memvln_edge.errors import MemVLNError
from memvln_edge.evaluation.models import entry_from_spec
from memvln_edge.evaluation.records import EvalSettings
from memvln_edge.evaluation.report import build_report, write_report
from memvln_edge.evaluation.runner import run_models
from memvln_edge.evaluation.sharded import RayOptions, WorkerFailed, require_ray, run_models_ray
from memvln_edge.evaluation.store import RESULTS_FILE
from memvln_edge.flags import add_bundle_flags, from_args
from memvln_edge.metrics import VLNCE_MAX_STEPS
from memvln_edge.policy_spec import ReuseConfig
from memvln_edge.profiles import DeviceProfile, load_profile
from memvln_edge.sim import list_families

EXIT_INTERRUPTED = 130


# --------------------------------------------------------------------------------------------
# Arguments
# --------------------------------------------------------------------------------------------


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", default="miniworld", help="miniworld or miniworld:FAMILY (--list-envs)")
    p.add_argument("--episodes", type=int, default=10, help="number of episodes (default 10)")
    p.add_argument("--seed", type=int, default=0, help="first episode seed; seeds S..S+N-1")
    p.add_argument(
        "--max-steps",
        type=int,
        default=VLNCE_MAX_STEPS,
        help=f"low-level steps per episode, STOP included (default {VLNCE_MAX_STEPS})",
    )
    p.add_argument("--resolution", type=int, default=128, help="simulator frame side (default 128)")
    p.add_argument("--profile", default="cpu", help="device profile for bundles (default: cpu)")
    add_bundle_flags(p)
    p.add_argument(
        "--dtype",
        default="fp32",
        choices=("auto", "fp32", "bf16", "fp16"),
        help="reference dtype (default fp32)",
    )
    p.add_argument(
        "--fast-action-frames",
        type=int,
        default=3,
        help="frames for the fast-action vs autoregressive timing; 0 skips it",
    )
    p.add_argument(
        "--fast-action-repeats",
        type=int,
        default=3,
        help="timed rounds per frame for that comparison (default 3)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        metavar="N",
        help="CPU threads of every model: torch's intra-op and the bundles' onnxruntime intra-op "
        "(default: torch's and the profile's; under --ray, each worker's CPUs). The float sums "
        "split by thread: the same N gives the same logits to the last bit",
    )
    p.add_argument("--bootstrap", type=int, default=2000, help="bootstrap resamples (default 2000)")
    p.add_argument("--bootstrap-seed", type=int, default=0)
    p.add_argument("--out", help="output directory (results.jsonl, report.json/md, plots)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="discard results in --out from other settings instead of refusing",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    _add_ray(p)


def _add_ray(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("sharded over Ray (the ray extra; docs/evaluation.md)")
    g.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="run the episodes on Ray actors: a cluster's address (host:6379, ray://host:10001, "
        "auto); alone, $RAY_ADDRESS if set, else a local Ray with this machine's cores",
    )
    g.add_argument(
        "--ray-workers",
        type=int,
        default=None,
        metavar="N",
        help="actors, each holding the simulator and every model (default: as many as the "
        "cluster's CPUs and GPUs hold at the per-worker resources, at most one per episode)",
    )
    g.add_argument(
        "--ray-cpus-per-worker",
        type=float,
        default=None,
        metavar="C",
        help="CPUs each actor reserves (default 1), also its threads: torch's, and onnxruntime's "
        "where the profile leaves them to it",
    )
    g.add_argument(
        "--ray-gpus-per-worker",
        type=float,
        default=None,
        metavar="G",
        help="GPUs each actor reserves (default 0; 1 on GPU nodes, 0.5 puts two on a GPU)",
    )
    g.add_argument(
        "--ray-retries",
        type=int,
        default=None,
        metavar="R",
        help="times an episode whose worker died is run again (default 3); a new worker "
        "replaces each dead one",
    )


def add_eval(sub: Any) -> None:
    """Register `eval`: one model alone on an episode set."""
    p = sub.add_parser("eval", help="closed-loop metrics and latency of one model")
    model = p.add_mutually_exclusive_group()
    model.add_argument("--bundle", help="exported bundle directory")
    model.add_argument("--reference", metavar="CKPT", help="MemVLN checkpoint (transformers)")
    p.add_argument("--list-envs", action="store_true", help="print the env families and exit")
    _add_common(p)
    p.set_defaults(func=cmd_eval)


def add_profile(sub: Any) -> None:
    """Register `profile`: the reference and each bundle on the same episodes, with deltas."""
    p = sub.add_parser(
        "profile", help="bundles vs the reference: speed, memory, fidelity, SR deltas"
    )
    p.add_argument("--reference", metavar="CKPT", help="MemVLN checkpoint: the ground truth")
    p.add_argument("--bundle", action="append", default=[], help="bundle to compare (repeatable)")
    p.add_argument(
        "--compare-reference",
        metavar="CKPT",
        action="append",
        default=[],
        help="a checkpoint to compare as a model (repeatable; the same CKPT as "
        "--reference is a self-check: agreement 1, deltas 0)",
    )
    _add_common(p)
    p.set_defaults(func=cmd_profile)


# --------------------------------------------------------------------------------------------
# Models
# --------------------------------------------------------------------------------------------


def check_vocabulary(
    model: Path,
    model_tokens: Sequence[str],
    ckpt: Path,
    ref_tokens: Sequence[str],
    flag: str = "--bundle",
) -> None:
    """Raise MemVLNError when a compared model's action tokens differ from the reference's."""
    if tuple(model_tokens) == tuple(ref_tokens):
        return
    if len(model_tokens) != len(ref_tokens):
        detail = f"{len(model_tokens)} tokens vs {len(ref_tokens)}"
    else:
        i = next(i for i, (a, b) in enumerate(zip(model_tokens, ref_tokens, strict=True)) if a != b)
        detail = f"action {i} is {model_tokens[i]!r} there, {ref_tokens[i]!r} in the reference"
    raise MemVLNError(
        f"{flag} {model}: action vocabulary differs from the reference {ckpt}/memvln.json "
        f"action_tokens ({detail}); expected the same ten tokens in the same order"
    )


def _unique(label: str, taken: set[str]) -> str:
    out, k = label, 2
    while out in taken:
        out, k = f"{label}-{k}", k + 1
    taken.add(out)
    return out


def _reference_spec(path: str, flag: str, label: str, args: argparse.Namespace) -> dict:
    return {
        "label": label,
        "kind": "reference",
        "path": path,
        "flag": flag,
        "dtype": args.dtype,
        "threads": args.threads,
    }


def _bundle_spec(path: str, label: str, args: argparse.Namespace) -> dict:
    return {
        "label": label,
        "kind": "bundle",
        "path": path,
        "profile": args.profile,
        "reuse": args.reuse,
        "refresh": args.refresh,
        "strict": bool(args.strict_provider),
        "threads": args.threads,
    }


# --------------------------------------------------------------------------------------------
# Commands
# --------------------------------------------------------------------------------------------

RAY_FLAGS = ("ray_workers", "ray_cpus_per_worker", "ray_gpus_per_worker", "ray_retries")


def _ray_options(args: argparse.Namespace) -> RayOptions | None:
    """--ray's options, checked (and Ray's presence) before anything loads; None without it."""
    if args.ray is None:
        given = next((f for f in RAY_FLAGS if getattr(args, f) is not None), None)
        if given is not None:
            flag = "--" + given.replace("_", "-")
            raise MemVLNError(f"{flag} is a --ray option; expected it with --ray [ADDRESS]")
        return None
    require_ray()
    options = RayOptions(
        address=args.ray or None,
        workers=args.ray_workers,
        cpus_per_worker=1.0 if args.ray_cpus_per_worker is None else args.ray_cpus_per_worker,
        gpus_per_worker=0.0 if args.ray_gpus_per_worker is None else args.ray_gpus_per_worker,
        retries=3 if args.ray_retries is None else args.ray_retries,
    )
    return options.validate()


def _settings(args: argparse.Namespace) -> tuple[EvalSettings, DeviceProfile]:
    settings = EvalSettings(
        env=args.env,
        episodes=args.episodes,
        seed=args.seed,
        max_steps=args.max_steps,
        resolution=args.resolution,
        profile=args.profile,
        fast_action_frames=args.fast_action_frames,
        fast_action_repeats=args.fast_action_repeats,
    ).validate()
    if args.threads is not None and args.threads < 1:
        raise MemVLNError(f"--threads {args.threads} is not valid; expected N >= 1")
    if args.bootstrap < 1:
        raise MemVLNError(f"--bootstrap {args.bootstrap!r} is not valid; expected an integer >= 1")
    if not args.out:
        raise MemVLNError("--out is required; expected an output directory")
    return settings, from_args(ReuseConfig, args, "reuse.").over(load_profile(args.profile))


def _run(
    args: argparse.Namespace,
    kind: str,
    settings: Any,
    models: list,
    reference: str | None,
    ray: RayOptions | None,
) -> int:
    kept = f"finished episodes are kept in {Path(args.out) / RESULTS_FILE}"
    try:
        if ray is None:
            run = run_models(
                settings,
                models,
                args.out,
                reference,
                overwrite=args.overwrite,
                progress=not args.no_progress,
            )
        else:
            run = run_models_ray(
                settings,
                models,
                args.out,
                reference,
                overwrite=args.overwrite,
                progress=not args.no_progress,
                options=ray,
                name=f"memvln-edge {kind}",
            )
    except KeyboardInterrupt:
        print(f"interrupted: {kept}; rerun the same command to continue", file=sys.stderr)
        return EXIT_INTERRUPTED
    except WorkerFailed as exc:  # a bug on a worker: its traceback is above, then one line
        print(f"error: {exc}; {kept}", file=sys.stderr)
        return 1
    report = build_report(run, kind, args.bootstrap, args.bootstrap_seed)
    for path in write_report(report, args.out):
        print(f"memvln-edge {kind}: wrote {path}", file=sys.stderr)
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    """One model alone: closed-loop metrics, latency, memory, fast-action timing."""
    if args.list_envs:
        print("\n".join(list_families()))
        return 0
    settings, _ = _settings(args)
    ray = _ray_options(args)
    if not (args.bundle or args.reference):
        args.bundle = str(defaults.default_bundle())  # exported once, as `memvln-edge run` does
        print(
            f"memvln-edge eval: no model given; the shipped MiniWorld policy's default bundle "
            f"{args.bundle} (as `memvln-edge run`)",
            file=sys.stderr,
        )
    if args.reference:
        spec = _reference_spec(args.reference, "--reference", "reference", args)
    else:
        spec = _bundle_spec(args.bundle, Path(args.bundle).resolve().name, args)
    entry, _ = entry_from_spec(spec, {})
    return _run(args, "eval", settings, [entry], None, ray)


def cmd_profile(args: argparse.Namespace) -> int:
    """The reference, then each compared model, on the same episodes, with deltas and fidelity."""
    shipped = not (args.reference or args.bundle or args.compare_reference)
    if not shipped and not args.reference:
        raise MemVLNError("profile needs --reference CKPT (the model the others are compared with)")
    if not (shipped or args.bundle or args.compare_reference):
        raise MemVLNError("profile needs a model to compare; expected --bundle DIR (repeatable)")
    settings, _ = _settings(args)
    ray = _ray_options(args)
    if shipped:
        args.reference = str(defaults.default_checkpoint())
        args.bundle = [str(defaults.default_bundle())]  # exported once, as `memvln-edge run` does
        print(
            f"memvln-edge profile: no model given; the shipped MiniWorld policy {args.reference} "
            f"as the reference and its default bundle {args.bundle[0]} (as `memvln-edge run`)",
            file=sys.stderr,
        )
    cache: dict = {}
    taken = {"reference"}
    ref_spec = _reference_spec(args.reference, "--reference", "reference", args)
    ref, ref_tokens = entry_from_spec(ref_spec, cache)
    models = [ref]
    for path in args.compare_reference:
        label = _unique("reference-compare", taken)
        entry, tokens = entry_from_spec(
            _reference_spec(path, "--compare-reference", label, args), cache
        )
        check_vocabulary(
            Path(path), tokens, Path(args.reference), ref_tokens, "--compare-reference"
        )
        models.append(entry)
    for path in args.bundle:
        label = _unique(Path(path).resolve().name, taken)
        entry, tokens = entry_from_spec(_bundle_spec(path, label, args), cache)
        check_vocabulary(Path(path), tokens, Path(args.reference), ref_tokens)
        models.append(entry)
    return _run(args, "profile", settings, models, ref.label, ray)

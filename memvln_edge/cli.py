"""memvln-edge: run a MemVLN policy on a camera, a video, an image folder or a simulator.

    memvln-edge run  [--bundle DIR | --reference CKPT] [--camera DEV | --video F | --images D | --sim ENV]
                     [--instruction TEXT] [--max-steps N] [--profile P] [--sink SPEC] ...
    memvln-edge info --bundle DIR [--profile P]
    memvln-edge eval (--bundle DIR | --reference CKPT) --env miniworld[:FAMILY] --episodes N --out DIR
    memvln-edge profile --bundle DIR [--bundle DIR ...] --reference CKPT --env ... --out DIR

stdout carries only step records (JSON lines); logs and the summary go to stderr. Bad input is
one line `error: ...` and exit status 2. `run` with no model and no source runs the embedded
default (README, "CLI at a glance").
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from memvln_edge.assembler import check_instruction
from memvln_edge.defaults import DEFAULT_INSTRUCTION, ExportInterrupted
from memvln_edge.errors import MemVLNError, flagged
from memvln_edge.evaluation.commands import add_eval, add_profile
from memvln_edge.factory import make_policy
from memvln_edge.flags import FLAGS, add_bundle_flags, add_server_flags, from_args
from memvln_edge.policy_spec import PolicySpec
from memvln_edge.profiles import load_profile
from memvln_edge.runtime.info import bundle_info
from memvln_edge.runtime.loop import ControlLoop, LoopConfig, describe
from memvln_edge.serve.cli import add_serve
from memvln_edge.serve.limits import (
    DEFAULT_MAX_INSTRUCTION_TOKENS,
    check_instruction_length,
    check_limit,
    echo,
)
from memvln_edge.serve.ros2 import add_ros2  # rclpy is imported when it runs
from memvln_edge.sinks import make_sinks
from memvln_edge.sources.spec import SourceSpec, source_for


def _add_run(sub: Any) -> None:
    p = sub.add_parser("run", help="drive a policy from a frame source, one JSON record per step")
    model = p.add_mutually_exclusive_group()
    model.add_argument("--bundle", help="exported bundle directory (onnxruntime; no torch)")
    model.add_argument(
        "--reference", metavar="CKPT", help="MemVLN checkpoint run with transformers"
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--camera", help="V4L2 device (/dev/video0) or index")
    src.add_argument("--video", help="video file, read one frame per decision")
    src.add_argument("--images", help="folder of images, read in natural order")
    src.add_argument("--sim", metavar="ENV", help="simulator, e.g. miniworld or miniworld:hallway")
    src.add_argument("--rosbag", metavar="BAG", help="rosbag2 directory (with --topic; ros extra)")
    p.add_argument("--topic", help="--rosbag: the image topic, e.g. /camera/color/image_raw")
    p.add_argument(
        "--instruction",
        default=None,
        help=f"navigation instruction (default: {DEFAULT_INSTRUCTION!r})",
    )
    p.add_argument(
        "--max-instruction-tokens",
        type=int,
        default=DEFAULT_MAX_INSTRUCTION_TOKENS,
        help=f"longest --instruction, in tokens (default {DEFAULT_MAX_INSTRUCTION_TOKENS}, as "
        "`serve`)",
    )
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument(
        "--ignore-stop", action="store_true", help="record STOP and keep going (benchmarks)"
    )
    p.add_argument(
        "--profile", default="cpu", help="device profile name or .toml path (default: cpu)"
    )
    p.add_argument(
        "--sink",
        action="append",
        default=None,
        help="'-' (stdout, the default), file:PATH or udp:HOST:PORT; repeat for several. A sink "
        "that cannot deliver is a fault: STOP to the others, one line, exit 1",
    )
    p.add_argument("--on-fault", default="stop", choices=("stop", "retry"))
    p.add_argument(
        "--deadline-ms",
        type=float,
        default=None,
        help="a step slower than this is a fault (STOP). Default: the profile's deadline for a "
        "live source (--camera, --video --realtime); none for a source that waits for the "
        "policy (--video or --images replayed, --sim)",
    )
    p.add_argument(
        "--read-timeout",
        type=float,
        default=2.0,
        help="seconds to wait for a frame (positive; default 2)",
    )
    add_bundle_flags(p)
    p.add_argument(
        "--no-reuse", action="store_true", help="bundle: recompute everything every step"
    )
    p.add_argument(
        "--text-action", action="store_true", help="reference: autoregressive text actions"
    )
    p.add_argument(
        "--dtype", default="auto", choices=("auto", "fp32", "bf16", "fp16"), help="reference dtype"
    )
    p.add_argument(
        "--quantisation",
        default="none",
        choices=("none", "bnb8", "bnb4"),
        help="reference bitsandbytes",
    )
    p.add_argument(
        "--realtime",
        action="store_true",
        help="--video: replay at the file's frame rate, like a camera (and with its deadline)",
    )
    p.add_argument("--seed", type=int, default=0, help="--sim: episode seed")
    add_server_flags(p)  # run --server (no grpc import here)
    p.set_defaults(func=cmd_run)


def _add_info(sub: Any) -> None:
    p = sub.add_parser("info", help="what a bundle will run where")
    p.add_argument("--bundle", required=True)
    p.add_argument("--profile", default="cpu")
    p.set_defaults(func=cmd_info)


COMMANDS: list[Callable[[Any], None]] = [
    _add_run,
    _add_info,
    add_eval,
    add_profile,
    add_serve,
    add_ros2,
]


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad command line as one line (exit 2), not usage plus error; its
    subcommand parsers are of the same class. `--help` still prints the usage."""

    def error(self, message: str) -> None:
        self.exit(2, f"error: {self.prog}: {message}; expected `{self.prog} --help`'s usage\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="memvln-edge", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for adder in COMMANDS:
        adder(sub)
    return parser


# -- run -------------------------------------------------------------------------------------
def deadline_for(source: Any, profile: Any, override: float | None) -> float | None:
    """The step deadline: ``--deadline-ms`` if given; else the profile's for a live source (a
    camera, a realtime video), whose frames go by while the policy thinks; else none. A replayed
    file or a simulator waits for the policy, so a slow step there misses nothing."""
    if override is not None:
        return override
    return profile.deadline_ms if source.is_live else None


def cmd_run(args: Any) -> int:
    check_limit(args.max_instruction_tokens, "max_instruction_tokens", 1, 100_000)
    if args.instruction is not None:
        check_instruction(args.instruction, "--instruction")
        # The bytes now (before anything loads), the tokens once the tokenizer is loaded.
        check_instruction_length(None, args.instruction, args.max_instruction_tokens)
    source_spec = from_args(SourceSpec, args)
    # Checks the numbers (--max-steps, --deadline-ms, --read-timeout) before any model loads.
    steps = args.max_steps if args.max_steps is not None else (50 if source_spec.default else None)
    config = from_args(LoopConfig, args, instruction="", max_steps=steps)
    spec = from_args(PolicySpec, args)
    profile = load_profile(args.profile)
    policy = make_policy(spec, profile)
    source = source_for(source_spec, profile, resolution=max(policy.pyramid.resolutions))
    instruction = args.instruction
    if instruction is None:
        if source_spec.default or source_spec.sim:
            instruction = getattr(source, "instruction", None)
        instruction = instruction or DEFAULT_INSTRUCTION
    # A remote policy's server applies its own bound; a local bundle's tokenizer counts here.
    check_instruction_length(
        getattr(policy, "assembler", None), instruction, args.max_instruction_tokens
    )
    config = replace(
        config,
        instruction=instruction,
        deadline_ms=deadline_for(source, profile, args.deadline_ms),
        executor=profile.executor,
    )
    sink = make_sinks(args.sink or ["-"])
    deadline = f"{config.deadline_ms:g} ms" if config.deadline_ms is not None else "none"
    print(
        f"memvln-edge: {policy.name} on {source.name}, instruction {echo(instruction)}, "
        f"deadline {deadline}",
        file=sys.stderr,
    )
    try:
        with source:
            loop = getattr(policy, "control_loop", ControlLoop)  # RemoteLoop for --server
            summary = loop(policy, source, sink, config).run()
    finally:
        close_error = _close(sink)
    if close_error is not None and summary.exit_code == 0:
        # Every record was written, but the last ones may not have reached the disk.
        print(f"memvln-edge: fault after the run: {close_error}", file=sys.stderr)
        summary.ended = "fault"
    report = summary.as_dict()
    if hasattr(source, "episode_metrics"):
        report["episode"] = source.episode_metrics()
    warnings = list(getattr(source, "warnings", ()))
    for warning in warnings:  # a truncated video, say: the run ended early for a reason
        print(f"memvln-edge: warning: {warning}", file=sys.stderr)
    if warnings:
        report["source_warnings"] = warnings
    print("summary: " + json.dumps(report), file=sys.stderr)
    return summary.exit_code


def _close(sink: Any) -> str | None:
    """Close the sinks; a failure is returned as one line (a sink that already failed during
    the run does not fail again here)."""
    try:
        sink.close()
    except Exception as exc:
        return describe(exc)
    return None


# -- info ------------------------------------------------------------------------------------
def cmd_info(args: Any) -> int:
    print(json.dumps(bundle_info(args.bundle, args.profile), indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except MemVLNError as exc:  # a SettingError names fields: its flags instead
        print(f"error: {flagged(exc, FLAGS)}", file=sys.stderr)
        return 2
    except ExportInterrupted as exc:  # before any step: there was nothing to STOP
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    raise SystemExit(main())

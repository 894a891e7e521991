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

from memvln_edge import sources
from memvln_edge.assembler import check_instruction
from memvln_edge.bundle import Bundle
from memvln_edge.defaults import ExportInterrupted, default_bundle
from memvln_edge.errors import MemVLNError, flagged
from memvln_edge.factory import onnx_policy
from memvln_edge.profiles import DeviceProfile, load_profile
from memvln_edge.runtime import memplan
from memvln_edge.runtime.info import available_mb, bundle_info, profile_pyramid
from memvln_edge.runtime.loop import ControlLoop, LoopConfig, describe
from memvln_edge.serve.cli import add_run_options, add_serve
from memvln_edge.serve.client import remote_policy
from memvln_edge.serve.limits import (
    DEFAULT_MAX_INSTRUCTION_TOKENS,
    check_instruction_length,
    check_limit,
    echo,
)
from memvln_edge.serve.ros2 import add_ros2  # rclpy is imported when it runs
from memvln_edge.sinks import make_sinks
from memvln_edge.sources.rosbag import RosbagSource

SOURCE_FLAGS = ("camera", "video", "images", "sim", "rosbag")
DEFAULT_INSTRUCTION = "go down the hallway and stop at the red box"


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
    add_run_options(p)  # run --server (no grpc import here)
    p.set_defaults(func=cmd_run)


def add_bundle_flags(p: argparse.ArgumentParser) -> None:
    """How a bundle runs over its profile (run, eval and profile; applied by with_reuse)."""
    p.add_argument("--strict-provider", action="store_true", help="refuse to fall back to CPU")
    p.add_argument(
        "--reuse",
        choices=("exact", "approximate"),
        default=None,
        help="bundle: KV reuse across steps, exact (the unchanged prefix) or approximate (every "
        "frame still held, keys re-rotated; docs/reuse.md). Default: the profile's (exact)",
    )
    p.add_argument(
        "--refresh",
        type=int,
        default=None,
        metavar="N",
        help="--reuse approximate: an exact step every N steps (1 = all exact, 0 = never; "
        "default: the profile's refresh)",
    )


def _add_info(sub: Any) -> None:
    p = sub.add_parser("info", help="what a bundle will run where")
    p.add_argument("--bundle", required=True)
    p.add_argument("--profile", default="cpu")
    p.set_defaults(func=cmd_info)


def _add_evaluation(sub: Any) -> None:
    from memvln_edge.evaluation import commands  # it imports this module (with_reuse)

    commands.add_eval(sub)
    commands.add_profile(sub)


COMMANDS: list[Callable[[Any], None]] = [_add_run, _add_info, _add_evaluation, add_serve, add_ros2]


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
def make_policy(args: Any, profile: DeviceProfile, sessions: int = 1) -> Any:
    """The policy named on the command line (or the embedded default bundle); its memory plan
    counts `sessions` episodes' KV (a server's --max-sessions)."""
    if args.reference:
        if getattr(args, "reuse", None) or getattr(args, "refresh", None) is not None:
            raise MemVLNError(
                "--reuse/--refresh are bundle options; expected them with --bundle DIR (the "
                "reference recomputes every step)"
            )
        from memvln_edge.reference import ReferencePolicy  # torch: never on the runtime path

        return ReferencePolicy(
            args.reference,
            dtype=args.dtype,
            quantisation=args.quantisation,
            text_action=args.text_action,
        )
    if args.text_action:
        raise MemVLNError(
            "--text-action is a reference-policy mode; expected it with --reference CKPT"
        )
    profile = with_reuse(args, profile)
    bundle = args.bundle if args.bundle is not None else default_bundle()
    check_memory(bundle, profile, sessions)  # before any session loads a weight
    return onnx_policy(bundle, profile, strict=args.strict_provider, reuse=not args.no_reuse)


def with_reuse(args: Any, profile: DeviceProfile) -> DeviceProfile:
    """The profile with --reuse/--refresh over its reuse/refresh (run, eval and profile take
    both); raises MemVLNError (one line) for a combination that means nothing."""
    mode = getattr(args, "reuse", None) or profile.reuse
    refresh = getattr(args, "refresh", None)
    if refresh is not None and refresh < 0:
        raise MemVLNError(
            f"--refresh {refresh} is not valid; expected N >= 0 (an exact step every N steps; "
            "0 = never)"
        )
    if refresh is not None and mode != "approximate":
        raise MemVLNError(
            f"--refresh {refresh} is an approximate-reuse option; expected it with --reuse "
            'approximate (or a profile with reuse = "approximate")'
        )
    if mode == "approximate" and getattr(args, "no_reuse", False):
        raise MemVLNError(
            "--no-reuse and approximate reuse contradict each other; expected one of them"
        )
    return replace(profile, reuse=mode, refresh=profile.refresh if refresh is None else refresh)


def check_memory(bundle: Any, profile: Any, sessions: int = 1) -> None:
    """Refuse (one line) a bundle whose memory plan on the profile's pyramid, with `sessions`
    episodes' KV cache resident at once, exceeds the profile's memory_mb (or, without one, this
    host's available memory)."""
    b = Bundle.open(bundle, verify=False)
    plan = memplan.plan(
        memplan.bundle_shapes(b),
        memplan.bundle_weights_mb(b),
        0.0,
        profile_pyramid(b.spec.pyramid, profile),
        profile.decoder_chunk or 0,
    )
    kv = plan["kv_cache_mb"] * sessions
    total = plan["total_mb"] + kv - plan["kv_cache_mb"]
    avail = available_mb(profile)
    if avail is not None and total > avail:
        where = f"--profile {profile.name}'s memory_mb" if profile.memory_mb else "available memory"
        raise MemVLNError(
            f"--bundle {bundle}: its memory plan is {total:,.0f} MiB (weights "
            f"{plan['weights_mb']:,.0f}, KV {kv:,.0f}"
            + (f" for {sessions} sessions" if sessions > 1 else "")
            + f", activations and arena "
            f"{plan['activations_mb'] + plan['arena_mb']:,.0f}) and the {where} is {avail:,.0f} "
            "MiB; expected a smaller precision or pyramid (memvln-edge info shows the plan)"
        )


def make_source(args: Any, profile: Any, resolution: int | None = None) -> Any:
    make = sources.make_source
    if args.camera is not None:
        device: Any = int(args.camera) if args.camera.isdigit() else args.camera
        cam = profile.camera
        return make("camera", device, width=cam.width, height=cam.height, fps=cam.fps)
    if args.video is not None:
        return make("video", args.video, realtime=args.realtime)
    if args.images is not None:
        return make("images", args.images)
    if args.rosbag is not None:
        return RosbagSource(args.rosbag, topic=args.topic)
    # Frames rendered at the policy's largest tier: the resolution a sim-trained policy saw.
    return make("sim", args.sim or "miniworld", seed=args.seed, resolution=resolution)


def deadline_for(source: Any, profile: Any, override: float | None) -> float | None:
    """The step deadline: ``--deadline-ms`` if given; else the profile's for a live source (a
    camera, a realtime video), whose frames go by while the policy thinks; else none. A replayed
    file or a simulator waits for the policy, so a slow step there misses nothing."""
    if override is not None:
        return override
    return profile.deadline_ms if source.is_live else None


def cmd_run(args: Any) -> int:
    check_limit(args.max_instruction_tokens, "--max-instruction-tokens", 1, 100_000)
    if args.instruction is not None:
        check_instruction(args.instruction, "--instruction")
        # The bytes now (before anything loads), the tokens once the tokenizer is loaded.
        check_instruction_length(None, args.instruction, args.max_instruction_tokens)
    if args.realtime and args.video is None:
        raise MemVLNError("--realtime is a --video option; expected it with --video FILE")
    if args.seed < 0:  # numpy and gymnasium seeds are non-negative
        raise MemVLNError(f"--seed {args.seed} is not valid; expected an integer >= 0")
    no_source = all(getattr(args, f) is None for f in SOURCE_FLAGS)
    # Checks the numbers (--max-steps, --deadline-ms, --read-timeout) before any model loads.
    config = LoopConfig(
        instruction="",
        max_steps=args.max_steps if args.max_steps is not None else (50 if no_source else None),
        ignore_stop=args.ignore_stop,
        deadline_ms=args.deadline_ms,
        read_timeout_s=args.read_timeout,
        on_fault=args.on_fault,
    )
    profile = load_profile(args.profile)
    instruction = args.instruction
    remote = args.server is not None  # the policy runs on a memvln-edge serve
    if not remote:
        for flag, value in (
            ("--token-file", args.token_file),
            ("--server-ca", args.server_ca),
            ("--frame-format", args.frame_format != "raw"),
        ):
            if value:
                raise MemVLNError(
                    f"{flag} is a --server option; expected it with --server HOST:PORT"
                )
    policy = remote_policy(args, profile) if remote else make_policy(args, profile)
    source = make_source(args, profile, resolution=max(policy.pyramid.resolutions))
    if instruction is None:
        instruction = getattr(source, "instruction", None) if no_source or args.sim else None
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
        print(f"error: {flagged(exc)}", file=sys.stderr)
        return 2
    except ExportInterrupted as exc:  # before any step: there was nothing to STOP
        print(f"error: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    raise SystemExit(main())

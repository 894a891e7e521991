"""memvln-export: a MemVLN checkpoint -> a validated, self-describing ONNX bundle (docs/export.md).

    memvln-export --accept OUT.refused [--out DIR] [--overwrite]
    memvln-export --ckpt DIR --out DIR (--fp32|--fp16|--int8|--int4) [--block-size 32]
                  [--int4-algorithm rtn|hqq] [--keep-fp first,last,vision] [--attention eager|fused]
                  [--last-layer-attention eager|in-place|fused]
                  [--resolutions 384,192,96] [--profile NAME] [--qdq [--calibration-steps 8]]
                  [--frames DIR] [--force] [--overwrite]

Exit status: 0 written; 2 bad input or a failed parity check (one line `error: ...` on stderr,
nothing written at --out: a refused bundle is kept at OUT.refused with its parity report, and
`--accept OUT.refused` moves it to OUT with `forced: true` in its manifest); 130/143 interrupted
(nothing written at --out).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import threading
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from memvln_edge.errors import Field, MemVLNError, SettingError, flagged
from memvln_edge.profiles import load_profile
from memvln_edge.runtime.info import GPU_PROVIDERS
from memvln_export.calibrate import load_frames
from memvln_export.modules import ATTENTION_KINDS, LAST_ATTENTION_KINDS
from memvln_export.quantize import (
    BLOCK_SIZES,
    DEFAULT_SMOOTH_ALPHA,
    INT4_ALGORITHMS,
    QuantConfig,
)
from memvln_export.writer import ExportOptions, export_bundle


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line and exit 2, like every other user error
        raise MemVLNError(message)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="memvln-export", description="Export a MemVLN checkpoint to an onnxruntime bundle."
    )
    p.add_argument("--ckpt", required=True, type=Path, help="MemVLN checkpoint directory")
    p.add_argument("--out", required=True, type=Path, help="bundle directory to create")
    prec = p.add_mutually_exclusive_group(required=True)
    for name in ("fp32", "fp16", "int8", "int4"):
        prec.add_argument(f"--{name}", dest="precision", action="store_const", const=name)
    p.add_argument(
        "--block-size",
        type=int,
        default=32,
        help=f"int4 (and int8 blockwise) block size: one of {BLOCK_SIZES}",
    )
    p.add_argument(
        "--qdq",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="with --int8: static int8 in QDQ form, activation scales calibrated at export time "
        "(what TensorRT and the CUDA provider run; plain --int8 is dynamic, CPU-only). The "
        "default with a --profile on CUDA/TensorRT; --no-qdq overrides",
    )
    p.add_argument(
        "--calibration-steps",
        type=int,
        default=None,
        help="--qdq: decisions in the calibration episode (default 8)",
    )
    p.add_argument(
        "--frames",
        type=Path,
        default=None,
        help="a folder of images from the target camera or simulator: validation (and, with "
        "--qdq, calibration: the first half of the files calibrates, the second half validates) "
        "runs on them instead of smooth random scenes (tools/sim_frames.py writes MiniWorld ones)",
    )
    p.add_argument(
        "--int4-algorithm",
        default="rtn-asym",
        help=f"int4 algorithm: one of {', '.join(INT4_ALGORITHMS)} (default rtn-asym: round to "
        "nearest with a zero point per block; rtn is symmetric; hqq is half-quadratic)",
    )
    p.add_argument(
        "--int4-form",
        default=None,
        help="int4: 'mixed' (the default on CPU: the MLP in 4 bits, the attention projections "
        "and the vision graph in per-token int8), 'pure' (every MatMul in 4 bits: smallest, "
        "least faithful) or 'fp16' (the decoder's MatMuls in 4 bits on float16 activations, "
        "float16 attention and vision graph: the default for a --profile on CUDA/TensorRT, "
        "which have no kernels for dynamic int8 and fused attention in float16 only)",
    )
    p.add_argument(
        "--int4-accuracy",
        type=int,
        default=4,
        help="int4: MatMulNBits accuracy_level, 4 (default: int8 activations per block, "
        "onnxruntime's int8 kernel) or 0 (float32 compute from the dequantised weights)",
    )
    p.add_argument(
        "--attention",
        choices=ATTENTION_KINDS,
        default=None,
        help="decoder attention: one com.microsoft.GroupQueryAttention per layer (fused, the "
        "default) or the eager MatMul/Softmax ops (the default for a --profile on CUDA with a "
        "precision other than fp16: CUDA has GroupQueryAttention for float16 only)",
    )
    p.add_argument(
        "--last-layer-attention",
        choices=LAST_ATTENTION_KINDS,
        default="in-place",
        help="the last decoder layer's attention: in-place (the default: one query, the last "
        "position's, over the runtime's KV buffer as it is, returning only the new tokens' KV), "
        "eager (the same query over a copy of its past, its present a Concat of it: bundles "
        "before 2026-12-25's fourth session) or fused (GroupQueryAttention over every new "
        "position, its KV in the runtime's shared buffer: a slower long prefill; needs "
        "--attention fused and float32 compute, not --fp16)",
    )
    p.add_argument(
        "--resolutions",
        default="",
        help="comma list of extra square resolutions to write vision graphs for, besides the "
        "checkpoint's tiers (e.g. 384,192,96 for a profile that overrides the pyramid)",
    )
    p.add_argument(
        "--profile",
        default=None,
        help="also write vision graphs for this device profile's pyramid resolutions "
        "(a shipped profile name or a .toml path)",
    )
    p.add_argument("--keep-fp", default="", help="comma list of first,last,vision kept in fp32")
    p.add_argument(
        "--int8-recipe",
        default=None,
        help="dynamic --int8: 'token' (default: one activation scale per token, per-channel "
        "weights, after SmoothQuant scales folded into the norms and weights), 'smooth' (the "
        "same scales, one activation scale per tensor), 'dynamic' (plain per-tensor dynamic "
        "activations) or 'blockwise' (8-bit MatMulNBits blocks of --block-size with per-block "
        "int8 activations, after the SmoothQuant scales; slower than dynamic int8 on CPUs)",
    )
    p.add_argument(
        "--int8-weight-bits",
        type=int,
        default=None,
        help="--int8-recipe token: the decoder's weight bits, 8 (default: the full 2B geometry "
        "needs them to pass its gate) or 7 (faster on x86 CPUs without VNNI, where onnxruntime "
        "runs 8-bit weights exactly as u8 x u8, about 1.3x a decoder step; VNNI, AMX and ARM "
        "dot-product CPUs run both at full speed). The vision graph's are always 8-bit",
    )
    p.add_argument(
        "--mean-correction",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="per-token int8 vision graphs (--int8-recipe token, --int4-form mixed; default "
        "on): add the weights' rounding error times each frame's mean input row, so the error "
        "every image token shares is gone (one 8-bit error matrix per weight: the vision "
        "weights' size twice)",
    )
    p.add_argument(
        "--smooth-alpha", type=float, default=None, help="SmoothQuant migration strength (0.5)"
    )
    p.add_argument(
        "--text-head",
        action="store_true",
        help="also write lm_head.onnx, the full-vocabulary head that only the autoregressive "
        "text-action baseline uses (the decision path reads the ten action rows in the decoder)",
    )
    p.add_argument(
        "--no-validate",
        dest="validate",
        action="store_false",
        help="skip the comparison with transformers (the manifest records parity as skipped)",
    )
    p.add_argument(
        "--force", action="store_true", help="write the bundle even if a parity check fails"
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    p.add_argument(
        "--accept",
        metavar="OUT.refused",
        help="accept a bundle the parity gate refused (kept at OUT.refused): record forced: true "
        "in its manifest and move it to OUT (or --out); needs no other flag",
    )
    p.add_argument("--steps", type=int, default=6, help="validation episode length (default 6)")
    p.add_argument(
        "--validation-frames",
        default=None,
        help="frames per tier in the validation episode, e.g. 1,1,2 (default: the checkpoint's "
        "pyramid); a shorter sequence bounds a real-size validation's time, and every vision "
        "graph is still compared at its own resolution",
    )
    p.add_argument("--seed", type=int, default=0, help="validation seed")
    p.add_argument(
        "--threads", type=int, default=2, help="onnxruntime intra-op threads for validation"
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    return p


INT8_RECIPES = ("smooth", "dynamic", "blockwise", "token")
# Field -> flag where the flag is not the field dashed (memvln_edge.flags has run's table).
FLAGS = {
    "validate": "--no-validate",
    # QuantConfig's fields (export/quantize.py), checked again behind this request's own checks
    "static": "--qdq",
    "blockwise": "--int8-recipe blockwise",
    "per_token": "--int8-recipe token",
    "algorithm": "--int4-algorithm",
    "accuracy_level": "--int4-accuracy",
}


def _check(ok: bool, template: str, *parts: Any) -> None:
    if not ok:
        raise SettingError(template, *parts)


@dataclass(frozen=True)
class ExportRequest:
    """memvln-export's flags, one field each (``from_args``), checked on their own here;
    ``options()`` resolves the defaults a --profile sets and reads the files. Raises
    SettingError naming fields (the CLI names their flags)."""

    ckpt: Path
    out: Path
    precision: str
    block_size: int = 32
    qdq: bool | None = None  # None: static int8 for a --profile on CUDA/TensorRT
    calibration_steps: int | None = None  # None: 8
    frames: Path | None = None
    int4_algorithm: str = "rtn-asym"
    int4_form: str | None = None  # None: the profile's default
    int4_accuracy: int = 4
    attention: str | None = None  # None: the profile's default
    last_layer_attention: str = "in-place"
    resolutions: str = ""
    profile: str | None = None
    keep_fp: str = ""
    int8_recipe: str | None = None  # None: token
    int8_weight_bits: int | None = None  # None: 8 (the token recipe's default)
    mean_correction: bool | None = None  # None: on where the vision graph is per-token int8
    smooth_alpha: float | None = None  # None: DEFAULT_SMOOTH_ALPHA
    text_head: bool = False
    validate: bool = True
    force: bool = False
    overwrite: bool = False
    steps: int = 6
    validation_frames: str | None = None
    seed: int = 0
    threads: int = 2
    quiet: bool = False

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ExportRequest:
        return cls(**{f.name: getattr(args, f.name) for f in fields(cls)})

    def __post_init__(self) -> None:
        _check(
            self.precision == "int4" or (self.int4_form is None and self.int4_accuracy == 4),
            "{}/{} apply to --int4 only; got --{}",
            Field("int4_form"),
            Field("int4_accuracy"),
            self.precision,
        )
        recipe = self.recipe
        _check(
            recipe in INT8_RECIPES,
            "{} {!r}; expected one of {}",
            Field("int8_recipe"),
            recipe,
            ", ".join(INT8_RECIPES),
        )
        _check(
            self.int8_weight_bits is None or recipe == "token",
            "{} applies to --int8 {} token only",
            Field("int8_weight_bits"),
            Field("int8_recipe"),
        )
        _check(
            self.steps >= 2,
            "{} {}; expected at least 2 (the suffix check needs a previous step)",
            Field("steps"),
            self.steps,
        )
        _check(
            self.threads >= 1,
            "{} {}; expected a positive integer",
            Field("threads"),
            self.threads,
        )
        self.counts  # noqa: B018 - checked now
        self.extra_resolutions  # noqa: B018

    @property
    def recipe(self) -> str:
        return self.int8_recipe or "token"

    @property
    def counts(self) -> tuple[int, int, int] | None:
        """--validation-frames as three frame counts; None: the checkpoint's pyramid."""
        text = self.validation_frames
        if text is None:
            return None
        items = [x.strip() for x in text.split(",")]
        _check(
            len(items) == 3
            and all(x.isascii() and x.isdigit() for x in items)
            and int(items[0]) >= 1,
            "{} {!r}; expected three frame counts (immediate, short-term, long-term) such as "
            "1,1,2, the first at least 1",
            Field("validation_frames"),
            text,
        )
        return tuple(int(x) for x in items)  # type: ignore[return-value]

    @property
    def extra_resolutions(self) -> frozenset[int]:
        """--resolutions, each a positive multiple of 32."""
        extra: set[int] = set()
        for item in (x.strip() for x in self.resolutions.split(",")):
            if not item:
                continue
            _check(
                item.isascii() and item.isdigit() and int(item) > 0 and int(item) % 32 == 0,
                "{}: {!r} is not valid; expected positive multiples of 32 (patch 16, 2x2 "
                "merge), e.g. 384,192,96",
                Field("resolutions"),
                item,
            )
            extra.add(int(item))
        return frozenset(extra)

    def _note(self, text: str) -> None:
        if not self.quiet:
            print(f"memvln-export: {text}", file=sys.stderr)

    def options(self) -> ExportOptions:
        """The ExportOptions these flags ask for: the --profile's defaults resolved (each one
        said on stderr), the checkpoint directory checked and --frames decoded. Raises
        MemVLNError (one line)."""
        profile = load_profile(self.profile) if self.profile is not None else None
        qdq = self.qdq if self.qdq is not None else default_qdq(self.precision, profile)
        if qdq and self.qdq is None:
            self._note(
                f"--profile {self.profile} runs on CUDA/TensorRT, which have no kernels for "
                "dynamic int8: exporting static int8 (--qdq; pass --no-qdq to override)"
            )
        int4_form = self.int4_form or default_int4_form(profile)
        if self.int4_form is None and int4_form != "mixed" and self.precision == "int4":
            self._note(
                f"--profile {self.profile} runs on CUDA/TensorRT, which have no kernels for "
                "dynamic int8: exporting --int4-form fp16 (every decoder MatMul 4-bit "
                "MatMulNBits computing in float16, vision in float16; pass --int4-form mixed to "
                "override)"
            )
        keep = frozenset(k.strip() for k in self.keep_fp.split(",") if k.strip())
        per_token = self.recipe == "token" and self.precision == "int8" and not qdq
        quant = QuantConfig(
            self.precision,
            self.block_size,
            self.int4_algorithm,
            keep,
            static=qdq,
            smooth_alpha=self._smooth_alpha(qdq),
            blockwise=self.recipe == "blockwise",
            per_token=per_token,
            int8_weight_bits=self.int8_weight_bits or (8 if per_token else 7),
            int4_form=int4_form,
            accuracy_level=self.int4_accuracy,
        )
        _check(
            not self.mean_correction or quant.per_token_vision,
            "{} applies to per-token int8 vision graphs only (--int8 with --int8-recipe token, "
            "or --int4 with --int4-form mixed, without --keep-fp vision)",
            Field("mean_correction"),
        )
        quant = dataclasses.replace(
            quant,
            mean_correction=quant.per_token_vision and self.mean_correction is not False,
        ).validate()
        _check(
            qdq or self.calibration_steps is None,
            "{} applies to --int8 {} only",
            Field("calibration_steps"),
            Field("qdq"),
        )
        calibration_steps = 8 if self.calibration_steps is None else self.calibration_steps
        _check(
            calibration_steps >= 2,
            "{} {}; expected at least 2 (the suffix case needs a previous step)",
            Field("calibration_steps"),
            calibration_steps,
        )
        _check(
            self.block_size == 32 or self.precision == "int4" or quant.blockwise,
            "{} {} applies to --int4 and --int8 {} blockwise only; got --{}",
            Field("block_size"),
            self.block_size,
            Field("int8_recipe"),
            self.precision,
        )
        _check(
            self.ckpt.is_dir(),
            "{} {}: not a directory; expected a MemVLN checkpoint directory",
            Field("ckpt"),
            self.ckpt,
        )
        extra = self.extra_resolutions | self._profile_resolutions(profile)
        images = None
        if self.frames is not None:  # last of the checks: it decodes every image
            images = load_frames(self.frames)
            _check(
                not qdq or len(images) >= 2,
                "{} {}: {} image; expected at least 2 with {} (the first half of the files "
                "calibrates, the second half validates)",
                Field("frames"),
                self.frames,
                len(images),
                Field("qdq"),
            )
        attention = self.attention or default_attention(self.precision, profile, quant.int4_form)
        if self.attention is None and attention != "fused":
            self._note(
                f"--profile {self.profile} runs on CUDA, whose GroupQueryAttention is "
                f"float16-only: exporting this {self.precision} bundle with --attention eager "
                "(pass --attention fused to override)"
            )
        _check(
            self.last_layer_attention != "fused"
            or (attention == "fused" and not quant.computes_in_half),
            "{} fused needs {} fused and float32 compute; got --attention {}{}",
            Field("last_layer_attention"),
            Field("attention"),
            attention,
            " and float16 compute" if quant.computes_in_half else "",
        )
        return ExportOptions(
            self.ckpt,
            self.out,
            quant,
            force=self.force,
            overwrite=self.overwrite,
            steps=self.steps,
            seed=self.seed,
            threads=self.threads,
            attention=attention,
            last_layer_attention=self.last_layer_attention,
            extra_resolutions=tuple(sorted(extra)),
            calibration_steps=calibration_steps,
            frames=images,
            frames_source=f"{len(images)} images from {self.frames}" if images else "synthetic",
            text_head=self.text_head,
            validate=self.validate,
            validation_counts=self.counts,
        )

    def _smooth_alpha(self, qdq: bool) -> float | None:
        """SmoothQuant's alpha for dynamic int8 (the default recipe), None otherwise."""
        if self.precision != "int8" or qdq:
            _check(
                self.int8_recipe is None and self.smooth_alpha is None,
                "{}/{} apply to dynamic --int8 only",
                Field("int8_recipe"),
                Field("smooth_alpha"),
            )
            return None
        if self.recipe not in ("smooth", "blockwise", "token"):
            return None
        return DEFAULT_SMOOTH_ALPHA if self.smooth_alpha is None else self.smooth_alpha

    def _profile_resolutions(self, profile: Any) -> frozenset[int]:
        if profile is None:
            return frozenset()
        _check(
            profile.pyramid is not None and profile.pyramid.resolutions is not None,
            "{} {}: sets no pyramid resolutions; expected a profile with a [pyramid] resolutions "
            "override (the checkpoint's tiers are always exported)",
            Field("profile"),
            self.profile,
        )
        return frozenset(profile.pyramid.resolutions)


def default_qdq(precision: str, profile) -> bool:
    """Static int8 for an --int8 export to a profile whose providers include CUDA/TensorRT: their
    kernel registries have QuantizeLinear/DequantizeLinear but nothing for dynamic int8."""
    on_gpu = profile is not None and any(p in GPU_PROVIDERS for p in profile.providers)
    return on_gpu and precision == "int8"


def default_int4_form(profile) -> str:
    """mixed (per-token int8 attention and vision), except for a profile on CUDA/TensorRT,
    whose kernel registries have MatMulNBits but nothing for dynamic int8: fp16 (4-bit
    MatMulNBits on float16 activations, float16 GroupQueryAttention and vision), the form
    onnxruntime-genai's CUDA int4 models take."""
    on_gpu = profile is not None and any(p in GPU_PROVIDERS for p in profile.providers)
    return "fp16" if on_gpu else "mixed"


def default_attention(precision: str, profile, int4_form: str | None = None) -> str:
    """fused, except for a profile whose providers include CUDA/TensorRT and a precision whose
    attention would be float32 there (onnxruntime's CUDA GroupQueryAttention is float16/bfloat16
    only, so a fused fp32/int8/int4 decoder would run its attention on the CPU provider); the
    fp16 int4 form computes in float16, so its attention is fused there too."""
    on_gpu = profile is not None and any(p in GPU_PROVIDERS for p in profile.providers)
    half = precision == "fp16" or (precision == "int4" and int4_form == "fp16")
    return "eager" if on_gpu and not half else "fused"


# The signal main() was interrupted by. The interrupt its handler raises can be lost: Python
# ignores an exception raised inside a weakref callback or finaliser (it prints "Exception
# ignored in ..."), and torch's exporter wraps one raised mid-trace in an error of its own. So
# main() also raises it again at the export's next stage, and reads a wrapped one as this.
_signalled: int | None = None


def _terminate(signum, _frame):
    # SIGTERM and SIGINT unwind so the temp dir is removed before exiting.
    global _signalled
    _signalled = signum
    raise KeyboardInterrupt(f"signal {signum}")


def _accept_main(argv: list[str]) -> int:
    """memvln-export --accept OUT.refused [--out DIR] [--overwrite]."""
    from memvln_export.writer import accept_refused

    p = _Parser(prog="memvln-export --accept", description="Accept a refused bundle.")
    p.add_argument("--accept", required=True, type=Path, help="the OUT.refused directory")
    p.add_argument("--out", type=Path, default=None, help="where it goes (default: OUT)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    try:
        args = p.parse_args(argv)
        out = accept_refused(args.accept, args.out, args.overwrite)
    except MemVLNError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"out": str(out), "accepted": str(args.accept), "forced": True}))
    return 0


def export_options(argv: list[str]) -> ExportOptions:
    """memvln-export's command line (not --accept) as the options it would export with, after
    every check it makes first; MemVLNError names a bad argument. For a tool that plans an
    export without running it (tools/bench_export.py)."""
    try:
        return ExportRequest.from_args(build_parser().parse_args(argv)).options()
    except SettingError as exc:
        raise flagged(exc, FLAGS) from None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if any(a == "--accept" or a.startswith("--accept=") for a in argv):
        return _accept_main(argv)
    try:
        args = build_parser().parse_args(argv)
        opts = ExportRequest.from_args(args).options()
    except MemVLNError as exc:
        print(f"error: {flagged(exc, FLAGS)}", file=sys.stderr)
        return 2
    global _signalled
    _signalled = None
    signals = (signal.SIGTERM, signal.SIGINT) if _main_thread() else ()
    # a SIGINT its parent set to be ignored (nohup, `cmd &`) stays ignored
    signals = [s for s in signals if s == signal.SIGTERM or signal.getsignal(s) != signal.SIG_IGN]
    previous = {s: signal.signal(s, _terminate) for s in signals}
    try:

        def stage(msg: str) -> None:
            if _signalled is not None:  # an interrupt something swallowed: stop here
                raise KeyboardInterrupt(f"signal {_signalled}")
            if not args.quiet:
                print(f"memvln-export: {msg}", file=sys.stderr, flush=True)

        result = export_bundle(opts, on_stage=stage)
    except MemVLNError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # disk full, permissions: the temp dir is already gone
        print(
            f"error: writing {opts.out} failed ({exc.strerror or exc}); nothing was written",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print(f"error: interrupted; nothing was written at {opts.out}", file=sys.stderr)
        return 128 + (_signalled or signal.SIGINT)
    except Exception:
        if _signalled is None:
            raise  # a bug: its traceback
        # the interrupt, wrapped by a library (torch's exporter, mid-trace)
        print(f"error: interrupted; nothing was written at {opts.out}", file=sys.stderr)
        return 128 + _signalled
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    parity = result.parity
    print(
        json.dumps(
            {
                "out": str(result.out),
                "precision": opts.quant.precision,
                "seconds": round(result.seconds, 2),
                "parity_passed": parity.get("passed"),
                "forced": parity.get("forced", False),
            }
        )
    )
    return 0


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


if __name__ == "__main__":
    sys.exit(main())

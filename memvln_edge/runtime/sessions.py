"""onnxruntime sessions as a device profile asks for them.

Provider order comes from the profile (e.g. TensorRT, CUDA, CPU). A requested provider that this
onnxruntime build does not have is reported once on stderr and skipped, so the session falls back
to the next one (ultimately CPU); with strict=True it is refused instead, as one line.

onnxruntime's telemetry is turned off by importing ``memvln_edge`` (its ``__init__``), which has
to happen before onnxruntime is first imported; no session option can turn it off later. A
process that imported onnxruntime first is told so once, when its first session is made.
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass
from pathlib import Path

import memvln_edge
from memvln_edge.errors import MemVLNError, one_line

GRAPH_OPTIMIZATION = ("disable", "basic", "extended", "all")
EXECUTION_ORDER = ("default", "priority")
_warned: set[str] = set()


@dataclass(frozen=True)
class SessionConfig:
    providers: tuple[str, ...] = ("CPUExecutionProvider",)
    intra_op_threads: int = 0  # 0 = onnxruntime's default (all cores)
    inter_op_threads: int = 0
    graph_optimization: str = "all"
    strict: bool = False
    # onnxruntime's CPU arena keeps every buffer size a run asked for; off, buffers go back to
    # the allocator after each run (export validation: many shapes, memory before speed)
    cpu_mem_arena: bool = True
    # onnxruntime's node order: "priority" runs a node when its consumers are near, which keeps
    # fewer unfolded weight Casts alive at once (a float16 graph on the CPU with graph
    # optimisation off: export validation of fp16 bundles)
    execution_order: str = "default"


def available_providers() -> list[str]:
    import onnxruntime as ort

    return list(ort.get_available_providers())


def resolve_providers(requested: tuple[str, ...], strict: bool = False) -> list[str]:
    """The requested providers this build has, in order, CPU always last as the fallback."""
    have = available_providers()
    missing = [p for p in requested if p not in have]
    if missing and strict:
        raise MemVLNError(
            f"provider(s) {missing} are not available in this onnxruntime build "
            f"(available: {have}); expected one of those, or drop --strict-provider to fall back"
        )
    for p in missing:
        if p not in _warned:
            _warned.add(p)
            print(f"memvln-edge: provider {p} is not available here; falling back", file=sys.stderr)
    chosen = [p for p in requested if p in have]
    if "CPUExecutionProvider" not in chosen:
        chosen.append("CPUExecutionProvider")
    return chosen


# onnxruntime's session config entry for exact u8 x s8 MatMuls on x86 CPUs without VNNI (above).
EXACT_U8S8 = ("session.x64quantprecision", "1")


@functools.cache
def exact_u8s8_needed() -> bool:
    """Whether sessions here get EXACT_U8S8 (memvln_edge.hostinfo.u8s8_pairs_saturate)."""
    from memvln_edge.hostinfo import u8s8_pairs_saturate

    return u8s8_pairs_saturate()


def make_session(path: Path, config: SessionConfig):
    """An InferenceSession for one graph. Raises MemVLNError if the graph cannot be loaded."""
    import onnxruntime as ort

    _warn_if_telemetry_is_on()
    if config.graph_optimization not in GRAPH_OPTIMIZATION:
        raise MemVLNError(
            f"graph_optimization {config.graph_optimization!r} is unknown; expected one of {', '.join(GRAPH_OPTIMIZATION)}"
        )
    if config.execution_order not in EXECUTION_ORDER:
        raise MemVLNError(
            f"execution_order {config.execution_order!r} is unknown; expected one of {', '.join(EXECUTION_ORDER)}"
        )
    opts = ort.SessionOptions()
    opts.execution_order = {
        "default": ort.ExecutionOrder.DEFAULT,
        "priority": ort.ExecutionOrder.PRIORITY_BASED,
    }[config.execution_order]
    opts.intra_op_num_threads = config.intra_op_threads
    opts.inter_op_num_threads = config.inter_op_threads
    opts.graph_optimization_level = {
        "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }[config.graph_optimization]
    opts.log_severity_level = 3
    opts.enable_cpu_mem_arena = config.cpu_mem_arena
    # 8-bit int8 weights (the per-token recipe) on an x86 CPU without VNNI: onnxruntime runs
    # u8 x s8 MatMuls whose weights leave -64..63 as u8 x u8, so its int16 pair sums cannot
    # saturate. Only there: with VNNI or AMX the u8 x s8 kernel is exact already, and the entry
    # still moves such MatMuls to the u8 x u8 kernel (measured 1.6x the per-token decoder's
    # prefill on an AVX-512 VNNI EPYC: docs/export.md).
    if exact_u8s8_needed():
        opts.add_session_config_entry(*EXACT_U8S8)
    providers = resolve_providers(config.providers, config.strict)
    if any(p in GPU_PROVIDERS for p in providers):
        _preload_gpu_libraries(ort)
    try:
        session = ort.InferenceSession(str(path), sess_options=opts, providers=providers)
    except Exception as exc:  # onnxruntime raises its own exception types for bad graphs
        first = one_line(exc)
        raise MemVLNError(
            f"{path}: cannot be loaded by onnxruntime ({first}); expected a valid ONNX graph"
        ) from None
    check_session_providers(session, providers, config.strict, path)
    return session


GPU_PROVIDERS = ("CUDAExecutionProvider", "TensorrtExecutionProvider")


def _preload_gpu_libraries(ort) -> None:
    """onnxruntime-gpu >= 1.21 can load the CUDA and cuDNN libraries of the nvidia-* pip wheels
    itself (`preload_dlls`); without that, a machine whose CUDA comes from pip (no system CUDA
    on the loader path) gets a session that silently runs on the CPU. Once per process."""
    if "preload" in _warned or not hasattr(ort, "preload_dlls"):
        return
    _warned.add("preload")
    try:
        ort.preload_dlls()
    except Exception as exc:  # best effort: the provider check below reports what it caused
        print(f"memvln-edge: onnxruntime.preload_dlls() failed ({exc})", file=sys.stderr)


def check_session_providers(session, requested: list[str], strict: bool, path: Path) -> None:
    """A provider that this build has can still fail to initialise (missing CUDA or cuDNN
    libraries, no device): onnxruntime then drops it from the session without an error. Refuse
    that with strict, report it once otherwise."""
    got = list(session.get_providers())
    dropped = [p for p in requested if p not in got]
    if not dropped:
        return
    message = (
        f"{path.name}: provider(s) {dropped} are in this onnxruntime build but the session could "
        f"not use them and runs on {got}; expected their libraries (CUDA, cuDNN, TensorRT) and a "
        "device to be present (docs/install.md)"
    )
    if strict:
        raise MemVLNError(message + ", or drop --strict-provider to fall back")
    key = "dropped:" + ",".join(dropped)
    if key not in _warned:
        _warned.add(key)
        print(f"memvln-edge: {message}; falling back", file=sys.stderr)


def _warn_if_telemetry_is_on() -> None:
    if memvln_edge.ONNXRUNTIME_LOADED_FIRST and "telemetry" not in _warned:
        _warned.add("telemetry")
        print(
            "memvln-edge: onnxruntime was imported before memvln_edge, so its telemetry is on "
            "and will look up mobile.events.data.microsoft.com; set ORT_DISABLE_TELEMETRY=1 in "
            "the environment or import memvln_edge first",
            file=sys.stderr,
        )

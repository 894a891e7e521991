"""`memvln-edge info`: what a bundle will run where, before anything runs."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from memvln_edge.bundle import Bundle
from memvln_edge.hostinfo import host_description
from memvln_edge.memory import tokens_per_frame, visual_token_budget
from memvln_edge.profiles import load_profile
from memvln_edge.runtime import memplan
from memvln_edge.runtime.install_hint import install_hint
from memvln_edge.runtime.sessions import (
    available_providers,
    exact_u8s8_needed,
    resolve_providers,
)
from memvln_edge.sizes import RELEASED
from memvln_edge.spec import PyramidConfig


def _bytes_of(root: Path, names: list[str]) -> int:
    return sum((root / n).stat().st_size for n in names if (root / n).is_file())


GPU_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider")


def placement_warnings(
    precision: str,
    attention: str | None,
    providers: list[str],
    methods: frozenset[str] | set[str] = frozenset(),
    half_compute: bool = False,
) -> list[str]:
    """Nodes that a CUDA/TensorRT profile will still run on the CPU provider, from onnxruntime's
    CUDA kernel registry (contrib_ops/cuda/cuda_contrib_kernels.cc, onnxruntime 1.2x-1.3x):
    GroupQueryAttention is registered for float16/bfloat16 only, and dynamic int8 quantisation
    (DynamicQuantizeLinear, DynamicQuantizeMatMul, MatMulIntegerToFloat) has no CUDA kernels;
    MatMulNBits and SimplifiedLayerNormalization have float32 and float16 ones. TensorRT takes no
    contrib op and hands them to CUDA. Static QDQ int8 (`methods` holds "static_int8_qdq") uses
    the ONNX QuantizeLinear/DequantizeLinear ops, which CUDA implements for int8: it stays on
    the GPU, as int8 math under TensorRT and as DequantizeLinear + float MatMul under CUDA alone.
    `half_compute`: the decoder computes in float16 whatever its weights (the fp16 int4 form).
    Not verifiable on this project's CPU-only machines."""
    if not any(p in GPU_PROVIDERS for p in providers):
        return []
    out = []
    if attention == "fused" and precision != "fp16" and not half_compute:
        out.append(
            f"GroupQueryAttention in this {precision} bundle is float32, which onnxruntime's CUDA "
            "provider does not implement (float16/bfloat16 only): the decoder's attention will "
            "run on the CPU provider; for a CUDA device export --fp16, or --attention eager"
        )
    static = "static_int8_qdq" in methods
    if static and "TensorrtExecutionProvider" not in providers:
        out.append(
            "static int8 (QDQ) without TensorRT: the CUDA provider runs DequantizeLinear and a "
            "float MatMul per weight (int8 storage, no int8 math); list TensorRT first for int8 "
            "kernels"
        )
    if (precision == "int8" and not static) or "per_token_int8" in methods:
        out.append(
            "dynamic int8 MatMuls (DynamicQuantizeMatMul, MatMulIntegerToFloat) have no CUDA "
            "kernels: they will run on the CPU provider; for a CUDA device export --int8 --qdq "
            "(static int8), --fp16 or --int4 (MatMulNBits has CUDA kernels)"
        )
    return out


def cpu_kernel_notes(graphs: dict[str, tuple[str, int | None]], exact_u8s8: bool) -> list[str]:
    """What this CPU's int8 kernels make of the bundle's per-token int8 graphs: on x86 without
    VNNI or AMX (`exact_u8s8`, memvln_edge.runtime.sessions.exact_u8s8_needed) 8-bit weights
    run on onnxruntime's exact u8 x u8 kernel, slower than the u8 x s8 one 7-bit weights keep.
    `graphs`: name -> (quantisation method, weight bits or None)."""
    slow = [n for n, (method, bits) in graphs.items() if method == "per_token_int8" and bits == 8]
    if not exact_u8s8 or not slow:
        return []
    return [
        f"this CPU has no int8 dot-product instructions (VNNI/AMX): the 8-bit weights of "
        f"{', '.join(sorted(slow))} run on onnxruntime's exact u8 x u8 kernel (a step measured "
        "1.20-1.30x the per-tensor recipe's on such CPUs, 1.06x with VNNI: docs/export.md, "
        '"Without VNNI"); export --int8-weight-bits 7 is faster here where the checkpoint '
        "passes its gate with it"
    ]


def bundle_info(bundle_dir: str | Path, profile_name: str = "cpu") -> dict[str, Any]:
    """A JSON-able description: providers, graphs, precisions, token budget, memory estimate.

    `memory_plan` is memvln_edge.runtime.memplan's plan of this bundle on the profile's pyramid
    and chunking; `fits` plans each released size (2B/4B/8B) at each precision against the
    profile's `memory_mb` (or this host's available memory).
    """
    bundle = Bundle.open(bundle_dir)
    profile = load_profile(profile_name)
    spec = bundle.spec
    pyramid = profile_pyramid(spec.pyramid, profile)
    d = bundle.dims
    visual = visual_token_budget(pyramid, d.patch_size, d.merge_size)
    mem = memplan.plan(
        memplan.bundle_shapes(bundle),
        memplan.bundle_weights_mb(bundle),
        _bytes_of(bundle.root, [bundle.manifest.embeddings.file]) / 2**20,
        pyramid,
        profile.decoder_chunk or 0,
    )
    seq_tokens = mem["sequence_tokens"]
    graphs = {}
    for name, g in bundle.manifest.graphs.items():
        files = [g.file] + [f.file for f in g.external_data]
        graphs[name] = {
            "file": g.file,
            "kind": g.kind,
            "precision": g.precision,
            "quantisation": g.quantisation.as_dict()
            if hasattr(g.quantisation, "as_dict")
            else g.quantisation,
            "size_mb": _bytes_of(bundle.root, files) / 2**20,
        }
    weights = (
        sum(v["size_mb"] for v in graphs.values())
        + _bytes_of(bundle.root, [bundle.manifest.embeddings.file]) / 2**20
    )
    return {
        "bundle": str(bundle.root),
        "precision": bundle.precision,
        "profile": profile.name,
        "providers": {
            "requested": list(profile.providers),
            "available": available_providers(),
            "chosen": resolve_providers(tuple(profile.providers)),
        },
        # What to install when a requested provider is missing (None when none is).
        "install_hint": install_hint(list(profile.providers), available_providers()),
        "graphs": graphs,
        "pyramid": pyramid.as_dict(),
        "tokens_per_frame": {
            str(r): tokens_per_frame(r, d.patch_size, d.merge_size) for r in pyramid.resolutions
        },
        "visual_tokens": visual,
        "sequence_tokens_estimate": seq_tokens,
        "deadline_ms": profile.deadline_ms,
        "placement_warnings": placement_warnings(
            bundle.precision,
            bundle.manifest.optimizer.get("attention"),
            list(profile.providers),
            {g.quantisation.method for g in bundle.manifest.graphs.values()},
            half_compute=any(
                g.quantisation.options.get("compute") == "float16"
                for g in bundle.manifest.graphs.values()
                if g.kind == "decoder"
            ),
        ),
        "host": host_description(),
        "cpu_kernel_notes": cpu_kernel_notes(
            {
                name: (g.quantisation.method, g.quantisation.options.get("weight_bits"))
                for name, g in bundle.manifest.graphs.items()
            },
            exact_u8s8_needed(),
        ),
        "session": {
            "threads": {"intra_op": profile.threads.intra_op, "inter_op": profile.threads.inter_op},
            "graph_optimization": profile.graph_optimization,
            "io_binding": profile.io_binding,
            "decoder_chunk": profile.decoder_chunk,
        },
        "memory_estimate_mb": {
            "weights": weights,
            "kv_cache": mem["kv_cache_mb"],
            "total": mem["total_mb"],
        },
        "memory_plan": mem,
        "memory_available_mb": available_mb(profile),
        "fits": size_fits(profile, pyramid),
    }


def profile_pyramid(pyramid: PyramidConfig, profile) -> PyramidConfig:
    """The bundle's pyramid with the profile's overrides applied."""
    if profile.pyramid is None:
        return pyramid
    o = profile.pyramid
    return PyramidConfig(
        o.counts or pyramid.counts,
        o.resolutions or pyramid.resolutions,
        o.variant or pyramid.variant,
        pyramid.long_term_sampling,
    )


def available_mb(profile) -> float | None:
    """The profile's device memory for the model (`memory_mb`), else what this host has free."""
    if getattr(profile, "memory_mb", None):
        return float(profile.memory_mb)
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def size_fits(profile, pyramid) -> dict[str, dict[str, Any]]:
    """For each released size and precision: the planned MiB and whether it fits the profile."""
    avail = available_mb(profile)
    out: dict[str, dict[str, Any]] = {}
    for size, config in RELEASED.items():
        out[size] = {}
        for precision in memplan.BYTES_PER_PARAM:
            total = memplan.size_plan(config, precision, pyramid, profile.decoder_chunk or 0)[
                "total_mb"
            ]
            out[size][precision] = {
                "planned_mb": total,
                "fits": None if avail is None else total <= avail,
            }
    return out

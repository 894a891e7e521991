"""Precision passes over the traced fp32 graphs: fp32 (copy), fp16, int8, int4.

    fp32  the traced graph as is
    fp16  onnxruntime.transformers.float16 (weights and most ops in fp16; norms, softmax, rotary
          angles, masks and the DeepStack gather stay fp32; graph I/O stays float32)
    int8  onnxruntime.quantization.quantize_dynamic: per-channel QInt8 weights of every MatMul
          with a constant weight, activations quantised per call (MatMulConstBOnly, so the
          attention score/value products stay fp32). Weights use 7 bits (reduce_range): the
          activations are uint8, and an x86 CPU without VNNI multiplies u8 x s8 pairs into
          saturating int16 sums (pmaddubsw: 2 x 255 x 127 > 32767), which 7-bit weights cannot
          overflow. Measured on the shipped policy on a CPU without VNNI: prefill action logits
          28.0 dB with 8-bit weights (the one-token check failed its 20 dB gate), 41.5 dB with
          7-bit ones (docs/export.md). A bundle is exported once and runs on any CPU.
    int8 --int8-recipe blockwise  onnxruntime's MatMulNBitsQuantizer with 8 bits: symmetric
          int8 weights in blocks of --block-size (32) along K, and accuracy_level 4, so the kernel
          quantises the activations per row and per block too (one scale per 32 values, not per
          tensor: an outlier channel costs only its own block), after the SmoothQuant scales.
          The robust recipe for checkpoints with activation outliers; slower than dynamic int8
          on CPUs (docs/export.md), so not the default
    int8 --qdq (static) onnxruntime.quantization.quantize_static, QDQ format: per-channel
          symmetric QInt8 weights and per-tensor symmetric QInt8 activation scales fixed from a
          calibration episode (memvln_export.calibrate, MinMax), QuantizeLinear/DequantizeLinear
          around every weight MatMul and no other (nodes_to_quantize): what TensorRT builds int8 engines from
          and the CUDA provider runs; zero points are 0 as TensorRT requires
    int4  onnxruntime's MatMulNBitsQuantizer: 4-bit symmetric block-wise weights (block 16..256,
          default 32); algorithm "rtn" (round to nearest, onnxruntime's DEFAULT quantiser) or
          "hqq" (half-quadratic, needs torch: export-time only)

Layers kept in fp32 (`keep_fp`): "first" / "last" = the first / last decoder layer, "vision" =
every vision graph. The pruned 10-row action head is always kept in fp32: it is tiny and it is
the decision.
"""

from __future__ import annotations

import contextlib
import logging
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnx

from memvln_edge.bundle import Quantisation
from memvln_edge.errors import Field, SettingError
from memvln_export.trace import TracedGraph, quiet_loggers

KEEP_FP_CHOICES = ("first", "last", "vision")
INT4_ALGORITHMS = ("rtn", "rtn-asym", "hqq")
# int4 forms: "mixed" = the MLP projections in 4 bits, the attention projections and every vision
# MatMul in per-token int8 (memvln_export.pertoken); "pure" = every MatMul in 4 bits; "fp16" =
# the decoder's MLP in 4 bits and its attention projections in 8-bit blocks (MatMulNBits bits=8),
# all computing in float16 (float16 activations and scales, float16 GroupQueryAttention, the
# norms and index math kept float32 as in --fp16), and the vision graph in float16: the form of
# onnxruntime-genai's CUDA int4 models, with 8-bit attention (4-bit attention cost 5 dB).
INT4_FORMS = ("mixed", "pure", "fp16")
ATTENTION_PROJECTIONS = ("/q_proj/", "/k_proj/", "/v_proj/", "/o_proj/")
MLP_PROJECTIONS = ("/gate_proj/", "/up_proj/", "/down_proj/")
# `mixed` also keeps these decoder layers' MLPs in per-token int8: at the full 2B depth the first
# layer's 4-bit MLP cost the most of any (29.6 -> 22.1 dB on the residual stream). Simulated
# there (tools.sim_quant, docs/export.md), the last hidden state rose 8.5 -> 10.3 dB with layer
# 0's MLP at 8 bits and to 11.5 dB with layers 0 and 1 (the last layer's added nothing), for
# 3 x H x I / 2 more bytes a layer (19 MB at 2B).
MIXED_INT8_MLP_LAYERS = (0, 1)
# MatMulNBits accuracy_level: 0 computes in float32 from the dequantised blocks, 4 quantises the
# activations to int8 per block (what onnxruntime-genai's CPU int4 and llama.cpp's Q4_0 do).
ACCURACY_LEVELS = (0, 4)
BLOCK_SIZES = (16, 32, 64, 128, 256)
ALWAYS_FP_PREFIXES = ("/action_head/",)
# Ops whose fp16 rounding costs parity (reductions, exponentials, trigonometry, index math).
FP16_KEEP_OPS = (
    "Softmax",
    "ReduceMean",
    "ReduceSum",
    "Pow",
    "Sqrt",
    "Reciprocal",
    "Cos",
    "Sin",
    "LayerNormalization",
    "SimplifiedLayerNormalization",
    "CumSum",
    "Range",
    "Erf",
)


DEFAULT_SMOOTH_ALPHA = 0.5  # dynamic int8's default recipe: SmoothQuant (memvln_export.smooth)


@dataclass(frozen=True)
class QuantConfig:
    """What precision pass to apply; validate() raises SettingError naming the bad field."""

    precision: str = "fp32"
    block_size: int = 32
    algorithm: str = "rtn-asym"
    keep_fp: frozenset[str] = field(default_factory=frozenset)
    static: bool = False  # int8 only: static QDQ from a calibration episode
    # int8 only: SmoothQuant migration strength (memvln_export.smooth); None = plain dynamic int8
    smooth_alpha: float | None = None
    # int8 only: 8-bit block-wise MatMulNBits with per-block int8 activations instead of
    # per-tensor dynamic activations (the "blockwise" recipe)
    blockwise: bool = False
    # int8 only: one activation scale per token (row) instead of one per tensor
    # (memvln_export.pertoken; the "token" recipe)
    per_token: bool = False
    int8_weight_bits: int = 7  # the "token" recipe's decoder weights (vision: always 8)
    int4_form: str = "mixed"
    accuracy_level: int = 4  # int4 only (MatMulNBits accuracy_level)
    # per-token int8 vision graphs (token's, int4 mixed's): each MatMul also adds its weights'
    # rounding error times the frame's mean input row (memvln_export.pertoken)
    mean_correction: bool = False

    @property
    def per_token_vision(self) -> bool:
        """The vision graph is per-token int8: the token recipe's, or int4 mixed's."""
        mixed = self.precision == "int4" and self.int4_form == "mixed"
        return "vision" not in self.keep_fp and (self.per_token or mixed)

    @property
    def computes_in_half(self) -> bool:
        """The decoder computes in float16: --fp16, or --int4's fp16 form."""
        return self.precision == "fp16" or (self.precision == "int4" and self.int4_form == "fp16")

    def validate(self) -> QuantConfig:
        """This config, or SettingError naming fields (memvln-export names them as its flags:
        export/cli.py FLAGS)."""

        def check(ok: bool, template: str, *parts: object) -> None:
            if not ok:
                raise SettingError(template, *parts)

        int8_only = "{} applies to int8 exports only; got precision {!r}"
        p = self.precision
        check(p in QUANTISERS, "{} {!r} is unknown; expected one of " + ", ".join(QUANTISERS),
              Field("precision"), p)  # fmt: skip
        check(not self.static or p == "int8", int8_only, Field("static"), p)
        if self.smooth_alpha is not None:
            check(p == "int8", int8_only, Field("smooth_alpha"), p)
            check(0.0 < self.smooth_alpha < 1.0, "{} {}; expected a number in (0, 1)",
                  Field("smooth_alpha"), self.smooth_alpha)  # fmt: skip
        for name in ("blockwise", "per_token"):
            check(
                not getattr(self, name) or (p == "int8" and not self.static),
                "{} applies to dynamic int8 only; got precision {!r}{}",
                Field(name), p, " with static" if self.static else "",
            )  # fmt: skip
        check(not (self.blockwise and self.per_token), "{} and {} exclude each other",
              Field("blockwise"), Field("per_token"))  # fmt: skip
        check(self.block_size in BLOCK_SIZES, "{} {}; expected a power of two 16..256 ({})",
              Field("block_size"), self.block_size, ", ".join(map(str, BLOCK_SIZES)))  # fmt: skip
        check(self.algorithm in INT4_ALGORITHMS, "{} {!r}; expected one of {}",
              Field("algorithm"), self.algorithm, ", ".join(INT4_ALGORITHMS))  # fmt: skip
        check(self.int8_weight_bits in (7, 8), "{} {}; expected 7 or 8",
              Field("int8_weight_bits"), self.int8_weight_bits)  # fmt: skip
        check(self.int8_weight_bits == 7 or self.per_token, "{} applies to {} only",
              Field("int8_weight_bits"), Field("per_token"))  # fmt: skip
        check(self.int4_form in INT4_FORMS, "{} {!r}; expected one of {}",
              Field("int4_form"), self.int4_form, ", ".join(INT4_FORMS))  # fmt: skip
        check(self.accuracy_level in ACCURACY_LEVELS, "{} {}; expected one of {}",
              Field("accuracy_level"), self.accuracy_level,
              ", ".join(map(str, ACCURACY_LEVELS)))  # fmt: skip
        check(not self.mean_correction or self.per_token_vision,
              "{} applies to per-token int8 vision graphs only", Field("mean_correction"))  # fmt: skip
        bad = sorted(self.keep_fp - set(KEEP_FP_CHOICES))
        check(not bad, "{} {}; expected a comma list of {}",
              Field("keep_fp"), ",".join(bad), ", ".join(KEEP_FP_CHOICES))  # fmt: skip
        return self


def weight_matmuls(model: onnx.ModelProto) -> list[str]:
    """Names of MatMul nodes whose second input is a constant weight (what quantisers touch)."""
    inits = {i.name for i in model.graph.initializer}
    return [n.name for n in model.graph.node if n.op_type == "MatMul" and n.input[1] in inits]


def kept_prefixes(graph: TracedGraph, keep_fp: frozenset[str], num_layers: int) -> tuple[str, ...]:
    if graph.kind == "vision":
        return ("/",) if "vision" in keep_fp else ()
    if graph.kind != "decoder":
        return ()
    prefixes = list(ALWAYS_FP_PREFIXES)
    if "first" in keep_fp:
        prefixes.append("/layers.0/")
    if "last" in keep_fp:
        prefixes.append(f"/layers.{num_layers - 1}/")
    return tuple(prefixes)


def split_nodes(model: onnx.ModelProto, prefixes: tuple[str, ...]) -> tuple[list[str], list[str]]:
    """(quantised, kept) among the weight MatMuls."""
    names = weight_matmuls(model)
    kept = [n for n in names if n.startswith(prefixes)]
    return [n for n in names if n not in kept], kept


def quantize_graph(
    src: Path,
    dst: Path,
    graph: TracedGraph,
    config: QuantConfig,
    num_layers: int,
    calibration: list[dict] | None = None,
) -> tuple[str, Quantisation]:
    """Write `dst` from the fp32 `src`; return (graph precision, what was done).
    `calibration`: the graph's recorded input feeds, required by static int8."""
    with _quiet_onnxruntime():
        return _quantize_graph(src, dst, graph, config, num_layers, calibration)


@contextlib.contextmanager
def _quiet_onnxruntime():
    """onnxruntime's quantisers log one INFO line per node, and quantize_dynamic warns once per
    graph to "consider pre-processing" (advice for static calibration that does not apply)."""
    root_level = logging.getLogger().level
    import onnxruntime.quantization.matmul_nbits_quantizer  # noqa: F401  (its import calls basicConfig(INFO))

    logging.getLogger().setLevel(root_level)
    with quiet_loggers(("onnxruntime.quantization.matmul_nbits_quantizer", "onnxruntime", "")):
        yield


def _quantize_graph(
    src: Path,
    dst: Path,
    graph: TracedGraph,
    config: QuantConfig,
    num_layers: int,
    calibration: list[dict] | None,
) -> tuple[str, Quantisation]:
    prefixes = kept_prefixes(graph, config.keep_fp, num_layers)
    if config.precision == "fp32" or prefixes == ("/",):
        _copy_graph(src, dst, graph.external_data)
        kept = ("all",) if prefixes == ("/",) else ()
        return "fp32", Quantisation(kept_fp=kept)
    if config.precision == "int4" and config.int4_form == "mixed" and graph.kind == "vision":
        # a ViT in 4 bits: ~10 dB
        return "int8", _int8_per_token(src, dst, graph, prefixes, 8, config.mean_correction)
    if config.precision == "int4" and config.int4_form == "fp16" and graph.kind == "vision":
        return "fp16", _fp16(src, dst, graph, config, prefixes)
    if config.static:
        if not calibration:  # the writer calibrates every graph it traced: a bug, not input
            raise RuntimeError(f"static int8 needs calibration feeds for {graph.name}")
        return "int8", _int8_static(src, dst, graph, prefixes, calibration)
    return config.precision, QUANTISERS[config.precision](src, dst, graph, config, prefixes)


def _copy_graph(src: Path, dst: Path, external: bool) -> None:
    if not external:
        shutil.copyfile(src, dst)
        return
    model = onnx.load(str(src))
    _save(model, dst, external)


def _save(model: onnx.ModelProto, dst: Path, external: bool) -> None:
    if external:
        onnx.save(
            model,
            str(dst),
            save_as_external_data=True,
            all_tensors_to_one_file=True,
            location=dst.name + ".data",
            size_threshold=1024,
        )
    else:
        onnx.save(model, str(dst))


# onnxruntime's fp16 converter declares a table behind a blocked root-scope Gather (the vision
# position table, 9.4 MB at 2B/4B) float16, with a Cast to float32 before the Gather, but leaves its
# data float32. Stored as the float16 it is declared (a bf16 checkpoint's values are exact in
# float16 unless below its normal range), the fp16 bundle stays the size of its checkpoint. Only
# tables that Gathers read: the float32 weights of --keep-fp layers (MatMuls) stay float32.
HALF_STORED_MIN_BYTES = 2**20
_GATHERS = ("Gather", "GatherND", "GatherElements")


def _store_half(model: onnx.ModelProto) -> list[str]:
    """Store as float16 the large float32 tables the fp16 converter declared float16 and only
    Gathers read (through its Casts); returns their names."""
    from onnx import TensorProto, numpy_helper

    g = model.graph
    declared = {v.name for v in g.value_info if v.type.tensor_type.elem_type == TensorProto.FLOAT16}
    users: dict[str, list] = {}
    for node in g.node:
        for name in node.input:
            users.setdefault(name, []).append(node)

    def readers(name: str) -> list:
        out = []
        for node in users.get(name, []):
            out += readers(node.output[0]) if node.op_type == "Cast" else [node]
        return out

    stored = []
    for init in g.initializer:
        if init.data_type != TensorProto.FLOAT or init.name not in declared:
            continue
        if 4 * int(np.prod(init.dims)) < HALF_STORED_MIN_BYTES:
            continue
        found = readers(init.name)
        if not found or any(n.op_type not in _GATHERS for n in found):
            continue
        half = numpy_helper.to_array(init).astype(np.float16)
        init.CopyFrom(numpy_helper.from_array(half, init.name))
        stored.append(init.name)
    return stored


def _half_block_list(model: onnx.ModelProto, prefixes: tuple[str, ...], kept: list[str]) -> list:
    """The nodes the fp16 converter leaves in float32: the kept layers and, for every graph,
    the nodes directly under the graph root (no module scope), which build masks, M-RoPE angles
    and the DeepStack gather: positions up to thousands do not survive fp16."""
    root = [n.name for n in model.graph.node if n.name.count("/") == 1]
    block = kept + [n.name for n in model.graph.node if n.name.startswith(prefixes)] + root
    return sorted(set(block))


def _to_half(model: onnx.ModelProto | Path, block: list[str]) -> onnx.ModelProto:
    """float16 compute with float32 graph inputs/outputs, FP16_KEEP_OPS and `block` in float32.
    Given a path, the converter infers types on the file (onnx's infer_shapes_path, which
    reads no external data) and loads the result once; given a model, it infers on the loaded
    model, which serialises it and parses the result: three copies of its weights at once."""
    from onnxruntime.transformers.float16 import DEFAULT_OP_BLOCK_LIST, convert_float_to_float16

    if isinstance(model, Path):
        model = str(model)

    return convert_float_to_float16(
        model,
        keep_io_types=True,
        op_block_list=list(DEFAULT_OP_BLOCK_LIST) + list(FP16_KEEP_OPS),
        node_block_list=block,
    )


def _fp16(
    src: Path, dst: Path, graph: TracedGraph, config: QuantConfig, prefixes: tuple[str, ...]
) -> Quantisation:
    nodes = onnx.load(str(src), load_external_data=False)  # names only: no weights read
    quantised, kept = split_nodes(nodes, prefixes)
    block = _half_block_list(nodes, prefixes, kept)
    del nodes
    model = _to_half(src, block)
    stored = _store_half(model)
    _save(model, dst, graph.external_data)
    return Quantisation(
        method="fp16",
        weight_type="float16",
        quantised_nodes=tuple(quantised),
        kept_fp=tuple(kept),
        options={
            "keep_io_types": True,
            "op_block_list": list(FP16_KEEP_OPS),
            **({"fp16_stored_fp32_tables": stored} if stored else {}),
        },
    )


def _int8(
    src: Path, dst: Path, graph: TracedGraph, config: QuantConfig, prefixes: tuple[str, ...]
) -> Quantisation:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    if config.blockwise:
        return _nbits(src, dst, graph, config, prefixes, bits=8, accuracy_level=4)
    if config.per_token:
        vision = graph.kind == "vision"
        bits = 8 if vision else config.int8_weight_bits
        return _int8_per_token(src, dst, graph, prefixes, bits, vision and config.mean_correction)
    model = onnx.load(str(src), load_external_data=False)
    quantised, kept = split_nodes(model, prefixes)
    # quantize_dynamic also rewrites a Gemm with a constant weight (the action head's) into an
    # int8 MatMul: the kept prefixes exclude every node under them, not only MatMuls.
    excluded = kept + [n.name for n in model.graph.node if prefixes and n.name.startswith(prefixes)]
    del model
    options = {"MatMulConstBOnly": True, "reduce_range": True}
    quantize_dynamic(
        str(src),
        str(dst),
        op_types_to_quantize=["MatMul"],
        per_channel=True,
        reduce_range=True,  # 7-bit weights: no int16 saturation on CPUs without VNNI (above)
        weight_type=QuantType.QInt8,
        nodes_to_exclude=sorted(set(excluded)),
        use_external_data_format=graph.external_data,
        extra_options={"MatMulConstBOnly": True},
    )
    return Quantisation(
        method="dynamic_int8",
        weight_type="int8",
        per_channel=True,
        quantised_nodes=tuple(quantised),
        kept_fp=tuple(kept),
        options=options,
    )


def _int8_per_token(
    src: Path,
    dst: Path,
    graph: TracedGraph,
    prefixes: tuple[str, ...],
    bits: int = 8,
    mean_correction: bool = False,
) -> Quantisation:
    from memvln_export import pertoken

    model = onnx.load(str(src))
    quantised, kept = split_nodes(model, prefixes)
    pertoken.rewrite(model, quantised, bits, mean_correction)
    correction = {"mean_correction": pertoken.MEAN_CORRECTION} if mean_correction else {}
    _save(model, dst, graph.external_data)
    return Quantisation(
        method="per_token_int8",
        weight_type="int8",
        per_channel=True,
        quantised_nodes=tuple(quantised),
        kept_fp=tuple(kept),
        options={
            "activations": "uint8 per token (row-wise absmax, zero point 128)",
            "weight_bits": bits,
            **correction,
        },
    )


class _Feeds:
    """onnxruntime's CalibrationDataReader protocol over recorded feeds (get_next, then None)."""

    def __init__(self, feeds: list[dict]) -> None:
        self._feeds = list(feeds)
        self._i = 0

    def get_next(self) -> dict | None:
        if self._i >= len(self._feeds):
            return None
        self._i += 1
        return self._feeds[self._i - 1]


def _int8_static(
    src: Path, dst: Path, graph: TracedGraph, prefixes: tuple[str, ...], feeds: list[dict]
) -> Quantisation:
    from onnxruntime.quantization import (
        CalibrationDataReader,
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )

    class Reader(_Feeds, CalibrationDataReader):
        pass

    model = onnx.load(str(src), load_external_data=False)
    quantised, kept = split_nodes(model, prefixes)
    del model
    if not quantised:  # nodes_to_quantize=[] would mean "every node" to onnxruntime
        _copy_graph(src, dst, graph.external_data)
        return Quantisation(kept_fp=tuple(kept) or ("all",))
    options = {
        "ActivationSymmetric": True,  # zero point 0: TensorRT's int8 QDQ requirement
        "WeightSymmetric": True,
    }
    quantize_static(
        str(src),
        str(dst),
        Reader(feeds),
        quant_format=QuantFormat.QDQ,
        op_types_to_quantize=["MatMul"],
        per_channel=True,
        reduce_range=False,
        activation_type=QuantType.QInt8,
        weight_type=QuantType.QInt8,
        # Exactly the weight MatMuls: onnxruntime's QDQ MatMul ignores MatMulConstBOnly, and
        # would otherwise put int8 Q/DQ on attention's QK^T and softmax x V too.
        nodes_to_quantize=quantised,
        use_external_data_format=graph.external_data,
        # MinMax: the augmented graph returns one ReduceMin/ReduceMax pair per tensor and feed,
        # so every feed counts at little memory (onnxruntime's CalibMaxIntermediateOutputs would
        # discard the feeds collected before each flush: not set).
        calibrate_method=CalibrationMethod.MinMax,
        extra_options=options,
    )
    return Quantisation(
        method="static_int8_qdq",
        weight_type="int8",
        per_channel=True,
        quantised_nodes=tuple(quantised),
        kept_fp=tuple(kept),
        options={
            **options,
            "activation_type": "int8",
            "reduce_range": False,
            "nodes": "weight MatMuls only (nodes_to_quantize)",
            "calibrate_method": "minmax",
            "calibration_feeds": len(feeds),
        },
    )


def _layer_of(node: str) -> int | None:
    """The decoder layer a node name belongs to (`/layers.3/up_proj/MatMul` -> 3), else None."""
    m = re.match(r"/layers\.(\d+)/", node)
    return int(m.group(1)) if m else None


def _int4(
    src: Path, dst: Path, graph: TracedGraph, config: QuantConfig, prefixes: tuple[str, ...]
) -> Quantisation:
    return _nbits(src, dst, graph, config, prefixes, bits=4, accuracy_level=config.accuracy_level)


def _nbits(
    src: Path,
    dst: Path,
    graph: TracedGraph,
    config: QuantConfig,
    prefixes: tuple[str, ...],
    bits: int,
    accuracy_level: int,
) -> Quantisation:
    """MatMulNBits: `bits`-bit symmetric block-wise weights. accuracy_level 0 computes in
    float32 from the dequantised blocks; 4 quantises the activations to int8 per block."""
    from onnxruntime.quantization import matmul_nbits_quantizer as nbits

    from memvln_export import pertoken

    model = onnx.load(str(src))
    quantised, kept = split_nodes(model, prefixes)
    as_int8: list[str] = []
    int8_mlps: list[str] = []
    if bits == 4 and config.int4_form == "mixed":
        int8_mlps = [
            n
            for n in quantised
            if any(p in n for p in MLP_PROJECTIONS) and _layer_of(n) in MIXED_INT8_MLP_LAYERS
        ]
        as_int8 = [n for n in quantised if any(p in n for p in ATTENTION_PROJECTIONS)] + int8_mlps
        pertoken.rewrite(model, as_int8, pertoken.WEIGHT_BITS)
    level = accuracy_level or None  # 0 is the op's default: not written
    algorithm = config.algorithm if bits == 4 else "rtn"
    if algorithm == "hqq":
        algo = nbits.HQQWeightOnlyQuantConfig(
            block_size=config.block_size, bits=4, op_types_to_quantize=("MatMul",)
        )
    else:
        algo = nbits.DefaultWeightOnlyQuantConfig(
            block_size=config.block_size,
            is_symmetric=algorithm == "rtn",
            bits=bits,
            accuracy_level=level,
            op_types_to_quantize=("MatMul",),
        )
    block = _half_block_list(model, prefixes, kept) if config.int4_form == "fp16" else []
    as_8bit: list[str] = []
    if block and bits == 4:  # the fp16 form: the attention projections in 8-bit blocks
        as_8bit = [n for n in quantised if any(p in n for p in ATTENTION_PROJECTIONS)]
        eight = nbits.DefaultWeightOnlyQuantConfig(
            block_size=config.block_size,
            is_symmetric=True,
            bits=8,
            accuracy_level=level,
            op_types_to_quantize=("MatMul",),
        )
        others = [n for n in quantised if n not in as_8bit]
        first = nbits.MatMulNBitsQuantizer(model, nodes_to_exclude=kept + others, algo_config=eight)
        first.process()
        model = first.model.model
    quantizer = nbits.MatMulNBitsQuantizer(model, nodes_to_exclude=kept, algo_config=algo)
    quantizer.process()
    out = quantizer.model.model
    if block:  # the fp16 form: MatMulNBits (and everything else) on float16 activations
        out = _to_half(out, block)
    if level is not None:  # HQQ's config takes no accuracy_level: set it on the nodes
        for node in out.graph.node:
            if node.op_type == "MatMulNBits":
                attrs = [a for a in node.attribute if a.name != "accuracy_level"]
                del node.attribute[:]
                node.attribute.extend([*attrs, onnx.helper.make_attribute("accuracy_level", level)])
    _save(out, dst, graph.external_data)
    options: dict = {"symmetric": algorithm == "rtn", "accuracy_level": accuracy_level}
    if as_int8:
        options["int4_form"] = "mixed"
        options["per_token_int8_nodes"] = len(as_int8)
        if int8_mlps:
            options["per_token_int8_mlp_layers"] = sorted({_layer_of(n) for n in int8_mlps})
    if block:
        options["int4_form"] = "fp16"
        options["compute"] = "float16"
        options["op_block_list"] = list(FP16_KEEP_OPS)
        if as_8bit:
            options["int8_block_nodes"] = len(as_8bit)
    return Quantisation(
        method="matmul_nbits",
        weight_type=f"int{bits}",
        block_size=config.block_size,
        algorithm=algorithm,
        quantised_nodes=tuple(quantised),
        kept_fp=tuple(kept),
        options=options,
    )


QUANTISERS = {"fp32": None, "fp16": _fp16, "int8": _int8, "int4": _int4}

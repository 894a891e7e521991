"""Per-token int8: dynamic activation scales per row, per-channel weight scales (W8A8, SmoothQuant's
per-token setting), in standard ONNX ops.

Every MatMul with a constant weight W [K, N] becomes, for an activation X [..., K]:

    X ─> max(ReduceMax, -ReduceMin)(-1) ─> ×1/127 ─> Max(tiny) ─> s [..., 1] (once per X: the
    X ─> Div(s) ─> QuantizeLinear(1, 128) ─> Xq uint8 [..., K]              q/k/v and gate/up
                                                                             projections share it)
    Xq, Wq ─> MatMulIntegerToFloat(a_zero_point 128, b_scale w_scale [N]) ─> ×s ─> Y [..., N]

Xq holds round(X / s) + 128 in 1..255: symmetric per row, with a scalar zero point so the
MatMulInteger kernels run it (a per-row zero point is in the spec but not in onnxruntime's CPU
kernel). Weights are symmetric 8-bit per output channel (-127..127). On x86 CPUs without VNNI
onnxruntime's u8 x s8 kernel sums pairs in saturating int16 (2 x 255 x 127 > 32767); on exactly
those CPUs the runtime sets onnxruntime's `session.x64quantprecision`, which (for weights outside
-64..63) runs such a MatMul as u8 x u8 without saturation, at some cost in speed. With VNNI or
AMX the u8 x s8 kernel is exact and the entry is not set (it would still pick the slower
kernel). int8 x int8 activations would avoid the offset, but onnxruntime has no fast s8 x s8
kernel on those CPUs (measured 4-60x slower: docs/export.md).

Mean correction (`mean_correction`, the per-token vision graphs' default): every row of a
frame shares the weights' rounding error on the frame's mean input row, E @ mean(X) with
E = W - dequantised W. Per-token activation noise differs from row to row and the decoder's
attention over hundreds of image tokens averages it out; that shared part does not, and at the
full 2B depth it was what the int8 vision graph cost the decoder (tools/sim_quant.py,
docs/export.md). So each corrected MatMul also computes, per frame,

    X ─> mean(rows) ─> row quantiser ─> MatMulIntegerToFloat(E in 8 bits) ─> ×s ─> + Y

one row per frame against an error matrix as large as the int8 weight (the graph's weights
twice on disk and in memory, a few per cent of its time). Where the MatMul's output goes
straight into a bias Add (nn.Linear), the correction is added to the bias instead (one row per
frame), so Y is not read and written an extra time.

One scale per token instead of one per tensor: a prefill mixes visual tokens and text tokens whose
magnitudes differ by orders, and the inputs of o_proj and down_proj are not normalised, so one
large row no longer costs every other row its resolution. The kernel is the same MatMulInteger
as per-tensor dynamic int8; the extra work is a row-wise max and a multiply over the output.
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import helper, numpy_helper

# What `mean_correction` adds, as the manifest records it (docs/export.md, "Mean correction").
MEAN_CORRECTION = (
    "+ (W - dequantised W) x the input's mean over its rows (per frame), the error matrix in "
    "8 bits per channel"
)
WEIGHT_BITS = 8  # symmetric weights (see the module docstring)
ACT_QMAX = 127
ACT_ZERO_POINT = 128
_TINY = 1e-20  # an all-zero row gets a scale that divides it to zeros, not NaN


def quantize_weight(w: np.ndarray, bits: int = WEIGHT_BITS) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric per-output-channel `bits`-bit: (int8 [K, N], float32 scales [N])."""
    qmax = 2 ** (bits - 1) - 1
    absmax = np.abs(w).max(axis=0).astype(np.float32)
    scale = np.where(absmax > 0, absmax / qmax, 1.0).astype(np.float32)
    q = np.clip(np.rint(w / scale), -qmax, qmax).astype(np.int8)
    return q, scale


def _row_quantiser(x: str, tag: str, c: dict[str, str]) -> list[onnx.NodeProto]:
    """Nodes quantising `x` per row (last axis): uint8 `{tag}/q`, float scale `{tag}/scale_safe`.
    The row's absmax is max(max x, -min x): two reads of X and no X-sized |X| written (Abs then
    ReduceMax cost 2.6x as much on onnxruntime's CPU kernels)."""
    names = {
        k: f"{tag}/{k}" for k in ("hi", "lo", "neg_lo", "max", "scale", "scale_safe", "div", "q")
    }
    return [
        helper.make_node(
            "ReduceMax", [x, c["axes"]], [names["hi"]], keepdims=1, name=f"{tag}/ReduceMax"
        ),
        helper.make_node(
            "ReduceMin", [x, c["axes"]], [names["lo"]], keepdims=1, name=f"{tag}/ReduceMin"
        ),
        helper.make_node("Neg", [names["lo"]], [names["neg_lo"]], name=f"{tag}/NegMin"),
        helper.make_node(
            "Max", [names["hi"], names["neg_lo"]], [names["max"]], name=f"{tag}/AbsMax"
        ),
        helper.make_node("Mul", [names["max"], c["inv_qmax"]], [names["scale"]], name=f"{tag}/Scale"),
        helper.make_node(
            "Max", [names["scale"], c["tiny"]], [names["scale_safe"]], name=f"{tag}/ScaleSafe"
        ),
        helper.make_node("Div", [x, names["scale_safe"]], [names["div"]], name=f"{tag}/Div"),
        helper.make_node(
            "QuantizeLinear", [names["div"], c["one"], c["zp"]], [names["q"]],
            name=f"{tag}/QuantizeLinear",
        ),
    ]  # fmt: skip


def _row_mean(x: str, mean: str, tag: str, c: dict[str, str]) -> list[onnx.NodeProto]:
    """`mean` = the mean of `x` [..., R, K] over its rows, keepdims, as ones[1, R] @ X / R: one
    GEMV per frame. ReduceMean over axis -2 computes the same (to float rounding), but
    onnxruntime's CPU kernel takes a slow path when the leading dimension is 1 (one frame:
    10.2 ms against 0.25 ms for [1, 1024, 4096]; four frames: 1.7 ms either way)."""
    n = {k: f"{tag}/mean_{k}" for k in ("rows", "shape", "ones", "sum", "rows_f")}
    one = helper.make_tensor("one", onnx.TensorProto.FLOAT, [1], [1.0])
    return [
        helper.make_node("Shape", [x], [n["rows"]], start=-2, end=-1, name=f"{tag}/MeanRows"),
        helper.make_node("Concat", [c["one_dim"], n["rows"]], [n["shape"]], axis=0,
                         name=f"{tag}/MeanShape"),
        helper.make_node("ConstantOfShape", [n["shape"]], [n["ones"]], value=one,
                         name=f"{tag}/MeanOnes"),
        helper.make_node("MatMul", [n["ones"], x], [n["sum"]], name=f"{tag}/MeanSum"),
        helper.make_node("Cast", [n["rows"]], [n["rows_f"]], to=onnx.TensorProto.FLOAT,
                         name=f"{tag}/MeanCount"),
        helper.make_node("Div", [n["sum"], n["rows_f"]], [mean], name=f"{tag}/Mean"),
    ]  # fmt: skip


def _fold_into_bias(nodes: list[onnx.NodeProto], consts: set[str]) -> list[onnx.NodeProto]:
    """Where a corrected MatMul's only consumer adds a constant bias (every nn.Linear with a
    bias: MatMul then Add), add the correction to the bias instead, one row per frame, so the
    output is read and written once (Y + (err + b)) instead of twice ((Y + err) + b). The sum
    is reassociated, nothing else changes."""
    consumers: dict[str, list[onnx.NodeProto]] = {}
    for node in nodes:
        for name in node.input:
            consumers.setdefault(name, []).append(node)
    folded: dict[int, list[onnx.NodeProto]] = {}  # id(bias Add) -> its two replacements
    dropped: set[int] = set()
    for node in nodes:
        if not node.name.endswith("/MeanCorrect"):
            continue
        y = node.output[0]
        users = consumers.get(y, [])
        if len(users) != 1 or users[0].op_type != "Add":
            continue
        add = users[0]
        bias = [i for i in add.input if i != y]
        if len(bias) != 1 or bias[0] not in consts:
            continue
        main, err = node.input
        folded[id(add)] = [
            helper.make_node("Add", [err, bias[0]], [y + "/err_bias"], name=node.name + "Bias"),
            helper.make_node("Add", [main, y + "/err_bias"], [add.output[0]], name=add.name),
        ]
        dropped.add(id(node))
    out: list[onnx.NodeProto] = []
    for node in nodes:
        if id(node) not in dropped:
            out += folded.get(id(node), [node])
    return out


def rewrite(
    model: onnx.ModelProto,
    nodes: list[str],
    weight_bits: int = WEIGHT_BITS,
    mean_correction: bool = False,
) -> onnx.ModelProto:
    """Replace the named weight MatMuls of `model` by the per-token int8 form, in place (the
    graph's topological order is kept: each replacement sits where its MatMul was).
    `mean_correction`: also add the weights' rounding error times the input's mean over its
    rows (MEAN_CORRECTION below)."""
    g = model.graph
    inits = {i.name: i for i in g.initializer}
    wanted = set(nodes)
    consts = {
        "axes": np.array([-1], np.int64),
        "inv_qmax": np.array(1.0 / ACT_QMAX, np.float32),
        "tiny": np.array(_TINY, np.float32),
        "one": np.array(1.0, np.float32),
        "zp": np.array(ACT_ZERO_POINT, np.uint8),
        "one_dim": np.array([1], np.int64),
    }
    prefix = "/pertoken/"
    new_inits = [numpy_helper.from_array(v, prefix + k) for k, v in consts.items()]
    c = {k: prefix + k for k in consts}
    quantised: dict[str, tuple[str, str]] = {}  # activation -> (uint8 name, row scale name)
    means: dict[str, tuple[str, str]] = {}  # activation -> its quantised mean row (the same)
    out_nodes: list[onnx.NodeProto] = []
    used_weights: dict[str, int] = {}
    for node in g.node:
        if node.op_type == "MatMul" and node.input[1] in inits:
            used_weights[node.input[1]] = used_weights.get(node.input[1], 0) + 1
    for node in g.node:
        if node.name not in wanted:
            out_nodes.append(node)
            continue
        x, wname = node.input[0], node.input[1]
        base = node.name.rsplit("/", 1)[0] + "/pertoken"
        if x not in quantised:
            tag = f"{base}/{len(quantised)}"
            out_nodes += _row_quantiser(x, tag, c)
            quantised[x] = (f"{tag}/q", f"{tag}/scale_safe")
            if mean_correction:
                mean = f"{tag}/mean"
                out_nodes += _row_mean(x, mean, tag, c)
                out_nodes += _row_quantiser(mean, f"{tag}/mean", c)
                means[x] = (f"{tag}/mean/q", f"{tag}/mean/scale_safe")
        xq, xs = quantised[x]
        w = numpy_helper.to_array(inits[wname]).astype(np.float32)
        wq, ws = quantize_weight(w, weight_bits)
        wq_name, ws_name = wname + "_pertoken_int8", wname + "_pertoken_scale"
        new_inits += [numpy_helper.from_array(wq, wq_name), numpy_helper.from_array(ws, ws_name)]
        used_weights[wname] -= 1
        y = node.output[0]
        if mean_correction:
            # E = W - dequantised W, itself in 8 bits per channel: its own rounding leaves
            # 1/254 of the first error, so the mean's product is as good as a 15-bit weight's.
            eq, es = quantize_weight(w - wq.astype(np.float32) * ws, WEIGHT_BITS)
            eq_name, es_name = wname + "_pertoken_err_int8", wname + "_pertoken_err_scale"
            new_inits += [
                numpy_helper.from_array(eq, eq_name),
                numpy_helper.from_array(es, es_name),
            ]
            mq, ms = means[x]
            out_nodes += [
                helper.make_node(
                    "MatMulIntegerToFloat", [mq, eq_name, c["one"], es_name, c["zp"]],
                    [y + "/err_col"], name=node.name + "ErrIntegerToFloat",
                    domain="com.microsoft",
                ),
                helper.make_node(
                    "Mul", [y + "/err_col", ms], [y + "/err"], name=node.name + "/ErrRowScale"
                ),
            ]  # fmt: skip
            y_main = y + "/main"
        else:
            y_main = y
        out_nodes += [
            # com.microsoft.MatMulIntegerToFloat: MatMulInteger, Cast and the column scales in
            # one kernel (onnxruntime's CPU provider; the standard ops computed the same, with
            # two more passes over the output)
            helper.make_node(
                "MatMulIntegerToFloat",
                [xq, wq_name, c["one"], ws_name, c["zp"]],
                [y + "/col"],
                name=node.name + "IntegerToFloat",
                domain="com.microsoft",
            ),
            helper.make_node("Mul", [y + "/col", xs], [y_main], name=node.name + "/RowScale"),
        ]
        if mean_correction:
            out_nodes.append(
                helper.make_node("Add", [y_main, y + "/err"], [y], name=node.name + "/MeanCorrect")
            )
    missing = wanted - {n.name for n in g.node}
    if missing:  # a bug in the caller, not user input
        raise RuntimeError(f"per-token int8: no such MatMul nodes: {sorted(missing)[:3]}")
    if mean_correction:
        out_nodes = _fold_into_bias(out_nodes, {i.name for i in [*g.initializer, *new_inits]})
    keep = [i for i in g.initializer if used_weights.get(i.name, 1) > 0]
    del g.node[:]
    g.node.extend(out_nodes)
    del g.initializer[:]
    g.initializer.extend(keep + new_inits)
    if not any(o.domain == "com.microsoft" for o in model.opset_import):
        model.opset_import.append(helper.make_opsetid("com.microsoft", 1))
    return model

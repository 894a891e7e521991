"""Per-token int8 (memvln_export.pertoken): the rewritten graph against numpy, on the CPU."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from memvln_export import pertoken


def _two_matmuls(w1: np.ndarray, w2: np.ndarray) -> onnx.ModelProto:
    """x -> MatMul(w1), x -> MatMul(w2): two weight MatMuls sharing one activation (q/k/v)."""
    k = w1.shape[0]
    graph = helper.make_graph(
        [
            helper.make_node("MatMul", ["x", "w1"], ["y1"], name="/layers.0/q_proj/MatMul"),
            helper.make_node("MatMul", ["x", "w2"], ["y2"], name="/layers.0/k_proj/MatMul"),
        ],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, "L", k])],
        [
            helper.make_tensor_value_info("y1", TensorProto.FLOAT, [1, "L", w1.shape[1]]),
            helper.make_tensor_value_info("y2", TensorProto.FLOAT, [1, "L", w2.shape[1]]),
        ],
        [numpy_helper.from_array(w1, "w1"), numpy_helper.from_array(w2, "w2")],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])


def _sqnr(ref: np.ndarray, x: np.ndarray) -> float:
    return float(10 * np.log10((ref**2).sum() / ((ref - x) ** 2).sum()))


def _run(model: onnx.ModelProto, x: np.ndarray) -> list[np.ndarray]:
    import onnxruntime as ort

    from memvln_edge.runtime.sessions import EXACT_U8S8, exact_u8s8_needed

    opts = ort.SessionOptions()
    if exact_u8s8_needed():  # as the runtime's sessions do
        opts.add_session_config_entry(*EXACT_U8S8)
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    return sess.run(None, {"x": x})


def test_the_rewrite_computes_per_token_int8_and_shares_the_activation_quantiser():
    rng = np.random.default_rng(0)
    w1 = (rng.standard_normal((64, 48)) * 0.02).astype(np.float32)
    w2 = (rng.standard_normal((64, 32)) * 0.02).astype(np.float32)
    x = rng.standard_normal((1, 20, 64)).astype(np.float32)
    x[0, :5] *= 50  # a few tokens far above the rest (visual tokens beside text ones)
    x[0, 7] = 0.0  # an all-zero row: zeros out, not NaN
    model = pertoken.rewrite(
        _two_matmuls(w1, w2), ["/layers.0/q_proj/MatMul", "/layers.0/k_proj/MatMul"]
    )
    onnx.checker.check_model(model)
    ops = [n.op_type for n in model.graph.node]
    assert ops.count("MatMulIntegerToFloat") == 2 and "MatMul" not in ops
    assert ops.count("QuantizeLinear") == 1  # one quantiser for the shared input
    assert {i.name for i in model.graph.initializer}.isdisjoint({"w1", "w2"})  # fp32 copies gone
    y1, y2 = _run(model, x)
    # The same arithmetic in numpy: row scales, 8-bit symmetric weights per column.
    s = np.maximum(np.abs(x).max(-1, keepdims=True) / 127, 1e-20)
    xq = np.rint(x / s)
    for w, y in ((w1, y1), (w2, y2)):
        wq, ws = pertoken.quantize_weight(w)
        expect = (xq @ wq.astype(np.float32)) * ws * s
        np.testing.assert_allclose(y, expect, rtol=1e-5, atol=1e-6)
        assert np.all(y[0, 7] == 0)
        ref = x.astype(np.float64) @ w.astype(np.float64)
        # Per token, the small rows keep their own resolution: each row is near 8-bit accurate.
        small = _sqnr(ref[0, 5:], y[0, 5:].astype(np.float64))
        assert small > 30, small


def test_per_token_beats_one_scale_per_tensor_on_mixed_token_scales():
    """The reason for the recipe: with rows 50x apart, one activation scale per tensor leaves
    the small rows a few levels; per-token keeps them. (Control: the per-tensor SQNR of the
    small rows is computed the same way and must be far lower.)"""
    rng = np.random.default_rng(1)
    w = (rng.standard_normal((64, 48)) * 0.02).astype(np.float32)
    x = rng.standard_normal((1, 20, 64)).astype(np.float32)
    x[0, :5] *= 50
    model = pertoken.rewrite(_two_matmuls(w, w[:, :32].copy()), ["/layers.0/q_proj/MatMul"])
    y = _run(model, x)[0]
    ref = x.astype(np.float64) @ w.astype(np.float64)
    lo, hi = min(x.min(), 0), max(x.max(), 0)  # DynamicQuantizeLinear: one uint8 scale
    scale = (hi - lo) / 255
    zp = np.rint(-lo / scale)
    per_tensor = (np.clip(np.rint(x / scale) + zp, 0, 255) - zp) * scale
    tensor_sqnr = _sqnr(ref[0, 5:], (per_tensor @ w)[0, 5:])
    token_sqnr = _sqnr(ref[0, 5:], y[0, 5:].astype(np.float64))
    assert token_sqnr > tensor_sqnr + 15, (token_sqnr, tensor_sqnr)


def test_an_unknown_node_name_is_a_bug_not_silence():
    rng = np.random.default_rng(2)
    w = (rng.standard_normal((8, 8)) * 0.02).astype(np.float32)
    with pytest.raises(RuntimeError, match="no such MatMul"):
        pertoken.rewrite(_two_matmuls(w, w), ["/layers.0/v_proj/MatMul"])


def test_mean_correction_adds_the_weights_error_on_each_frames_mean_row():
    """x [frames, L, K] whose rows share a large per-frame component (image tokens of one
    frame): the corrected graph is the plain one plus E @ mean (E = W - dequantised W, itself
    8-bit per channel), computed exactly so in numpy; and it removes the error every row shares,
    so the output's error drops well below the uncorrected graph's (the control)."""
    rng = np.random.default_rng(3)
    w1 = (rng.standard_normal((64, 48)) * 0.02).astype(np.float32)
    w2 = (rng.standard_normal((64, 32)) * 0.02).astype(np.float32)
    common = rng.standard_normal((2, 1, 64)) * 3  # one shared row per frame
    x = (common + 0.3 * rng.standard_normal((2, 20, 64))).astype(np.float32)
    nodes = ["/layers.0/q_proj/MatMul", "/layers.0/k_proj/MatMul"]

    def graph(mean_correction: bool) -> onnx.ModelProto:
        g = _two_matmuls(w1, w2)
        g.graph.input[0].CopyFrom(
            helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, "L", 64])
        )
        return pertoken.rewrite(g, nodes, mean_correction=mean_correction)

    corrected, plain = graph(True), graph(False)
    onnx.checker.check_model(corrected)
    ops = [n.op_type for n in corrected.graph.node]
    names = [n.name for n in corrected.graph.node]
    assert sum(nm.endswith("/Mean") for nm in names) == 1  # one mean (and quantiser) for x
    assert ops.count("QuantizeLinear") == 2 and ops.count("MatMulIntegerToFloat") == 4
    y_corr, y_plain = _run(corrected, x), _run(plain, x)
    mean = x.mean(axis=1, keepdims=True)
    ms = np.maximum(np.abs(mean).max(-1, keepdims=True) / 127, 1e-20)
    mq = np.rint(mean / ms)
    for w, yc, yp in zip((w1, w2), y_corr, y_plain, strict=True):
        wq, ws = pertoken.quantize_weight(w)
        eq, es = pertoken.quantize_weight(w - wq.astype(np.float32) * ws)
        np.testing.assert_allclose(
            yc, yp + (mq @ eq.astype(np.float32)) * es * ms, rtol=1e-4, atol=1e-5
        )
        ref = x.astype(np.float64) @ w.astype(np.float64)
        err_plain = yp - ref
        err_corr = yc - ref
        # the error all rows of a frame share (its mean over the rows) is what the correction
        # removes: at least 10x smaller in power, and the total error smaller too
        shared = lambda e: float((e.mean(axis=1) ** 2).sum())  # noqa: E731
        assert shared(err_corr) < shared(err_plain) / 10, (shared(err_corr), shared(err_plain))
        assert _sqnr(ref, yc) > _sqnr(ref, yp) + 1


def test_mean_correction_goes_into_a_following_bias_add():
    """MatMul then Add(bias) (an nn.Linear): the correction joins the bias, one row per frame,
    instead of a second pass over the output; the result is the unfolded sum's, reassociated.
    A MatMul whose output is not a bias Add keeps its own correction Add."""
    rng = np.random.default_rng(4)
    k, n = 64, 48
    w = (rng.standard_normal((k, n)) * 0.02).astype(np.float32)
    b = (rng.standard_normal(n) * 0.1).astype(np.float32)
    x = (rng.standard_normal((2, 1, k)) * 3 + rng.standard_normal((2, 20, k))).astype(np.float32)

    def graph(biased: bool) -> onnx.ModelProto:
        nodes = [
            helper.make_node("MatMul", ["x", "w"], ["mm" if biased else "y"], name="/fc1/MatMul")
        ]
        if biased:
            nodes.append(helper.make_node("Add", ["mm", "b"], ["y"], name=""))
        g = helper.make_graph(
            nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [2, "L", k])],
            [helper.make_tensor_value_info("y", TensorProto.FLOAT, [2, "L", n])],
            [numpy_helper.from_array(w, "w"), numpy_helper.from_array(b, "b")],
        )  # fmt: skip
        model = helper.make_model(g, opset_imports=[helper.make_opsetid("", 18)])
        return pertoken.rewrite(model, ["/fc1/MatMul"], mean_correction=True)

    folded, unfolded = graph(True), graph(False)
    onnx.checker.check_model(folded)
    names = [nd.name for nd in folded.graph.node]
    assert not any(nm.endswith("/MeanCorrect") for nm in names)
    assert "/fc1/MatMul/MeanCorrectBias" in names
    assert [nd.op_type for nd in folded.graph.node].count("Add") == 2  # err + b, then Y + that
    assert any(nm.endswith("/MeanCorrect") for nm in (nd.name for nd in unfolded.graph.node))
    (y_folded,), (y_unfolded,) = _run(folded, x), _run(unfolded, x)
    np.testing.assert_allclose(y_folded, y_unfolded + b, rtol=1e-5, atol=1e-5)


def test_mean_correction_is_refused_where_no_vision_graph_is_per_token():
    from memvln_edge.errors import SettingError
    from memvln_export.quantize import QuantConfig

    QuantConfig("int8", per_token=True, mean_correction=True).validate()
    QuantConfig("int4", int4_form="mixed", mean_correction=True).validate()
    for bad in (
        QuantConfig("int8", smooth_alpha=0.5, mean_correction=True),
        QuantConfig("int4", int4_form="fp16", mean_correction=True),
        QuantConfig("int8", per_token=True, keep_fp=frozenset({"vision"}), mean_correction=True),
    ):
        with pytest.raises(SettingError, match="mean_correction"):
            bad.validate()

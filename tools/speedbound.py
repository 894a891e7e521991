"""The speed bound: onnxruntime's kernel rates on single-op graphs, and the floor they put
under a step (docs/results.md, "How far 5x is from this CPU's kernels").

The rates are measured on graphs built like the bundles' own: a 1024x2048x2048 fp32 MatMul,
DynamicQuantizeLinear + MatMulInteger groups as quantize_dynamic writes the int8 decoder, and one
GroupQueryAttention node with the decoder's attributes. `speed_bound` turns them into the least
time a measured model's steps could take with these kernels (tools/bench_runtime.py); the FLOP
counts follow the graphs export/modules.py builds. Timings here are for benchmarks, never tests.
"""

from __future__ import annotations

import time

import numpy as np
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper


def session(graph, opsets: dict[str, int]):
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid(d, v) for d, v in opsets.items()]
    )
    # Default threads (all cores), as OnnxPolicy's sessions and gemm_gflops use.
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])


def run_times(sess, feeds: dict, repeats: int) -> list[float]:
    """Seconds of each of `repeats` runs after one warm-up."""
    sess.run(None, feeds)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        sess.run(None, feeds)
        times.append(time.perf_counter() - t0)
    return times


def best_s(sess, feeds: dict, repeats: int) -> float:
    """Fastest of `repeats` runs: a floor wants the kernel's best rate."""
    return min(run_times(sess, feeds, repeats))


def gemm_gflops(repeats: int = 10, best: bool = False) -> float:
    """onnxruntime CPU fp32 MatMul rate on a 1024x2048 @ 2048x2048 product: the median run's,
    or with `best` the fastest run's (for speed_bound, which wants the kernel's best rate)."""
    m, k, n = 1024, 2048, 2048
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["a", "b"], ["c"])],
        "gemm",
        [
            helper.make_tensor_value_info("a", TensorProto.FLOAT, [m, k]),
            helper.make_tensor_value_info("b", TensorProto.FLOAT, [k, n]),
        ],
        [helper.make_tensor_value_info("c", TensorProto.FLOAT, [m, n])],
    )
    sess = session(graph, {"": 17})
    a = np.random.default_rng(0).standard_normal((m, k), dtype=np.float32)
    b = np.random.default_rng(1).standard_normal((k, n), dtype=np.float32)
    times = run_times(sess, {"a": a, "b": b}, repeats)
    return 2 * m * k * n / float(np.min(times) if best else np.median(times)) / 1e9


def decoder_flops(dims, new_tokens: int, total_tokens: int, intermediate: int) -> float:
    """Dense FLOPs of one decoder call: projections + MLP per new token, attention over total.

    The last layer (export/modules.py, DecoderLayer with last_only) computes K/V for every new
    token but its q/o projections, attention and MLP for the last position only: the eager
    last layer's work. A fused last layer (optimizer.last_layer_attention) also computes every
    position's query and attention row, which this count leaves out (a lower bound still).
    """
    kv = 2 * dims.hidden_size * 2 * dims.num_kv_heads * dims.head_dim
    rest = sum(2 * k * sum(ns) for k, ns in decoder_groups(dims, intermediate).values()) - kv
    nh, hd = dims.num_heads, dims.head_dim

    def layer(queries: int) -> float:
        return new_tokens * kv + queries * rest + 2 * 2 * queries * total_tokens * nh * hd

    last = layer(1) if dims.num_deepstack < dims.num_layers else layer(new_tokens)
    return (dims.num_layers - 1) * layer(new_tokens) + last


def causal_attention_flops(dims, new_tokens: int, past_tokens: int) -> float:
    """QK^T and PV FLOPs of one layer when each new query sees only the past and its causal prefix.

    Query i (0-based) of the new tokens attends to past_tokens + i + 1 keys.
    """
    keys = new_tokens * past_tokens + new_tokens * (new_tokens + 1) / 2
    return 2 * 2 * keys * dims.num_heads * dims.head_dim


def decoder_groups(dims, intermediate: int) -> dict[str, tuple[int, tuple[int, ...]]]:
    """One decoder layer's int8 weight MatMuls as (K, (N, ...)) groups that share a quantised input.

    As quantize_dynamic writes them into the int8 bundles: q, k and v read one
    DynamicQuantizeLinear of the normed hidden state, gate and up another, o and down one each.
    """
    h, q, kv = dims.hidden_size, dims.num_heads * dims.head_dim, dims.num_kv_heads * dims.head_dim
    return {
        "qkv": (h, (q, kv, kv)),
        "o": (q, (h,)),
        "gate_up": (h, (intermediate, intermediate)),
        "down": (intermediate, (h,)),
    }


def int8_group_graph(m: int, k: int, ns: tuple[int, ...], seed: int = 0):
    """DynamicQuantizeLinear of an [m, k] input feeding one MatMulInteger per N (int8 weights,
    per-column zero points and scales) + Cast + scale Mul: the int8 bundles' pattern, which
    onnxruntime fuses to MatMulIntegerToFloat (DynamicQuantizeMatMul for a group of one)."""
    rng = np.random.default_rng(seed)
    nodes = [helper.make_node("DynamicQuantizeLinear", ["a"], ["aq", "a_scale", "a_zp"])]
    inits, outputs = [], []
    for i, n in enumerate(ns):
        inits += [
            numpy_helper.from_array(rng.integers(-63, 64, (k, n), dtype=np.int8), f"w{i}"),
            numpy_helper.from_array(np.zeros(n, dtype=np.int8), f"w{i}_zp"),
            numpy_helper.from_array(rng.uniform(0.005, 0.02, n).astype(np.float32), f"w{i}_scale"),
        ]
        nodes += [
            helper.make_node("Mul", ["a_scale", f"w{i}_scale"], [f"s{i}"]),
            helper.make_node("MatMulInteger", ["aq", f"w{i}", "a_zp", f"w{i}_zp"], [f"y{i}"]),
            helper.make_node("Cast", [f"y{i}"], [f"f{i}"], to=TensorProto.FLOAT),
            helper.make_node("Mul", [f"f{i}", f"s{i}"], [f"c{i}"]),
        ]
        outputs.append(helper.make_tensor_value_info(f"c{i}", TensorProto.FLOAT, None))
    graph = helper.make_graph(
        nodes,
        "int8_group",
        [helper.make_tensor_value_info("a", TensorProto.FLOAT, [m, k])],
        outputs,
        inits,
    )
    return graph


def int8_group_s(m: int, k: int, ns: tuple[int, ...], repeats: int = 10) -> float:
    """Best time of one int8 group (int8_group_graph) on an [m, k] input, seconds."""
    graph = int8_group_graph(m, k, ns)
    sess = session(graph, {"": 18})
    a = np.random.default_rng(1).standard_normal((m, k), dtype=np.float32)
    return best_s(sess, {"a": a}, repeats)


def gqa_graph(dims, new_tokens: int, past_tokens: int):
    """One GroupQueryAttention node with the decoder's attributes and I/O layout."""
    nh, kvh, hd = dims.num_heads, dims.num_kv_heads, dims.head_dim
    f, i32 = TensorProto.FLOAT, TensorProto.INT32
    return helper.make_graph(
        [
            helper.make_node(
                "GroupQueryAttention",
                ["q", "k", "v", "past_k", "past_v", "seqlens_k", "total"],
                ["out", "present_k", "present_v"],
                domain="com.microsoft",
                num_heads=nh,
                kv_num_heads=kvh,
                scale=hd**-0.5,
            )
        ],
        "gqa",
        [
            helper.make_tensor_value_info("q", f, [1, new_tokens, nh * hd]),
            helper.make_tensor_value_info("k", f, [1, new_tokens, kvh * hd]),
            helper.make_tensor_value_info("v", f, [1, new_tokens, kvh * hd]),
            helper.make_tensor_value_info("past_k", f, [1, kvh, past_tokens, hd]),
            helper.make_tensor_value_info("past_v", f, [1, kvh, past_tokens, hd]),
            helper.make_tensor_value_info("seqlens_k", i32, [1]),
            helper.make_tensor_value_info("total", i32, []),
        ],
        [helper.make_tensor_value_info(n, f, None) for n in ("out", "present_k", "present_v")],
    )


def gqa_feeds(dims, new_tokens: int, past_tokens: int, seed: int = 0) -> dict:
    nh, kvh, hd = dims.num_heads, dims.num_kv_heads, dims.head_dim
    rng = np.random.default_rng(seed)
    total = past_tokens + new_tokens
    return {
        "q": rng.standard_normal((1, new_tokens, nh * hd), dtype=np.float32),
        "k": rng.standard_normal((1, new_tokens, kvh * hd), dtype=np.float32),
        "v": rng.standard_normal((1, new_tokens, kvh * hd), dtype=np.float32),
        "past_k": rng.standard_normal((1, kvh, past_tokens, hd), dtype=np.float32),
        "past_v": rng.standard_normal((1, kvh, past_tokens, hd), dtype=np.float32),
        "seqlens_k": np.array([total - 1], dtype=np.int32),
        "total": np.array(total, dtype=np.int32),
    }


def gqa_gflops(dims, new_tokens: int, past_tokens: int, repeats: int = 5) -> float:
    """Best rate of onnxruntime's GroupQueryAttention at the step's shape, on full score rows.

    The CPU kernel computes every query's row over all past + new keys and masks afterwards, so
    the FLOPs counted are those of the full rows: the rate the kernel really achieves.
    """
    sess = session(gqa_graph(dims, new_tokens, past_tokens), {"": 18, "com.microsoft": 1})
    best = best_s(sess, gqa_feeds(dims, new_tokens, past_tokens), repeats)
    full_rows = 2 * 2 * new_tokens * (past_tokens + new_tokens) * dims.num_heads * dims.head_dim
    return full_rows / best / 1e9


def decoder_floor_ms(
    dims,
    intermediate: int,
    new_tokens: int,
    past_tokens: int,
    group_gflops: dict[str, float],
    attn_gflops: float,
) -> float:
    """Lower bound on one decoder call's time at the given kernel rates.

    Only the int8 weight MatMul groups (decoder_groups, each at `group_gflops[name]`) and causal
    attention (the masked half skipped, at `attn_gflops`) cost anything; norms, RoPE, DeepStack
    adds, activations and the head are free; the last layer, like DecoderLayer(last_only=True),
    pays K/V for every new token and nothing else (at the qkv group's rate).
    """
    groups = decoder_groups(dims, intermediate)

    def ms(flops: float, gflops: float) -> float:
        return flops / (gflops * 1e9) * 1e3

    layer = sum(ms(2 * new_tokens * k * sum(ns), group_gflops[g]) for g, (k, ns) in groups.items())
    layer += ms(causal_attention_flops(dims, new_tokens, past_tokens), attn_gflops)
    kv = 2 * dims.num_kv_heads * dims.head_dim
    last = ms(2 * new_tokens * dims.hidden_size * kv, group_gflops["qkv"])
    if dims.num_deepstack >= dims.num_layers:
        last = layer
    return (dims.num_layers - 1) * layer + last


def vision_frame_work(dims, vision_config: dict, resolution: int) -> tuple[list, float]:
    """One frame through the vision tower: its int8 weight MatMuls as (M, K, N), and attention FLOPs.

    Patch embedding, `depth` blocks (qkv, proj, fc1, fc2 and bidirectional attention over the
    frame's patches), then the merger and one DeepStack merger per deepstack index (fc1, fc2 on
    the 2x2-merged tokens), as export/modules.py builds them. Each MatMul has its own input.
    """
    h, inter = vision_config["hidden_size"], vision_config["intermediate_size"]
    out, depth = vision_config["out_hidden_size"], vision_config["depth"]
    mergers = 1 + len(vision_config.get("deepstack_visual_indexes", []))
    patches = (resolution // dims.patch_size) ** 2
    merged, wide = patches // dims.merge_size**2, h * dims.merge_size**2
    block = [(patches, h, 3 * h), (patches, h, h), (patches, h, inter), (patches, inter, h)]
    matmuls = [(patches, dims.patch_dim, h), *depth * block]
    matmuls += mergers * [(merged, wide, wide), (merged, wide, out)]
    return matmuls, depth * 2 * 2 * patches * patches * h


def speed_bound(
    dims,
    intermediate: int,
    vision_config: dict,
    immediate_resolution: int,
    reference_ms: float,
    rows: list,
    gemm_fp32_gflops: float,
) -> dict:
    """An estimate of the most this runtime's kernels allow here, for one measured model's steps.

    The floor of a step is the decoder's (decoder_floor_ms, with that step's own recomputed and
    reused tokens) plus the one piece of vision no reuse can avoid: the new frame at the
    immediate resolution, its int8 MatMuls at their measured times and its attention at the
    fp32 MatMul rate (the bundles' vision attention is fp32 MatMul/Softmax; assumed no faster
    than the large fp32 GEMM). Frames that change tier, preprocessing, the sequence assembly and
    every elementwise op count as free. Each int8 group's rate is the best of one call's mean
    token count and 512- and 256-row chunks. Given twice: with decoder attention at
    GroupQueryAttention's measured rate, and, for an attention kernel this runtime does not have
    (flash-style, fp32), at the fp32 MatMul rate.
    """
    news = [r.tokens_recomputed for r in rows]
    pasts = [r.tokens_reused for r in rows]
    new, past = round(float(np.mean(news))), round(float(np.mean(pasts)))
    group_rates: dict[str, float] = {}
    for name, (k, ns) in decoder_groups(dims, intermediate).items():
        group_rates[name] = max(
            2 * m * k * sum(ns) / int8_group_s(m, k, ns) / 1e9
            for m in sorted({new, min(new, 512), min(new, 256)})
        )
    attn = gqa_gflops(dims, new, past)
    faster_attn = max(attn, gemm_fp32_gflops)

    def decoder(attn_rate: float) -> float:
        return float(
            np.mean(
                [
                    decoder_floor_ms(dims, intermediate, n, p, group_rates, attn_rate)
                    for n, p in zip(news, pasts, strict=True)
                ]
            )
        )

    matmuls, vision_attn = vision_frame_work(dims, vision_config, immediate_resolution)
    times: dict[tuple[int, int, int], float] = {}
    for m, k, n in matmuls:
        if (m, k, n) not in times:
            times[(m, k, n)] = int8_group_s(m, k, (n,))
    vision = 1e3 * (sum(times[s] for s in matmuls) + vision_attn / (gemm_fp32_gflops * 1e9))
    floor, floor_fast = decoder(attn), decoder(faster_attn)
    decoder_ms = float(np.mean([r.latency_ms["decoder"] for r in rows]))
    total_ms = float(np.mean([r.latency_ms["total"] for r in rows]))
    return {
        "new_tokens_mean": float(np.mean(news)),
        "past_tokens_mean": float(np.mean(pasts)),
        "int8_group_gflops": group_rates,
        "int8_vision_gflops": {
            f"{m}x{k}x{n}": 2 * m * k * n / t / 1e9 for (m, k, n), t in times.items()
        },
        "gqa_gflops_full_rows": attn,
        "gemm_fp32_gflops": gemm_fp32_gflops,
        "decoder_floor_ms": floor,
        "decoder_floor_ms_attention_at_fp32_gemm_rate": floor_fast,
        "vision_floor_ms_new_frame": vision,
        "decoder_measured_ms": decoder_ms,
        "non_decoder_measured_ms": total_ms - decoder_ms,
        "max_speedup": reference_ms / (floor + vision),
        "max_speedup_attention_at_fp32_gemm_rate": reference_ms / (floor_fast + vision),
        "max_speedup_decoder_only": reference_ms / floor,
    }

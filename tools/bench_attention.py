"""One decoder layer's attention through each onnxruntime CPU attention kernel, at the bench shapes.

    python -m tools.bench_attention [--new 1622] [--past 380] [--heads 8] [--kv-heads 4]
                                    [--head-dim 64] [--repeats 5]

NEW queries after PAST cached tokens (the bench checkpoint's step, as tools/profile_decoder.py
feeds it), through: GroupQueryAttention (what the bundles use), the ONNX opset-23 `Attention` op
with is_causal and past KV, and MultiHeadAttention without a mask. Each output is checked
against NumPy: the first two against causal attention over past + new keys (query i sees the
past and new keys 0..i), MultiHeadAttention against bidirectional attention, since it has no
mask that expresses this one (it cannot replace the others; it shows what a maskless kernel
costs). Random inputs; median of --repeats runs after one warm-up. Ends with ONE JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from onnx import TensorProto, helper

from memvln_edge.hostinfo import host_description
from tools.speedbound import gqa_feeds, gqa_graph, run_times, session


def reference(q, k, v, past: int, causal: bool) -> np.ndarray:
    """[heads, new, hd] queries over [kv_heads, past + new, hd] keys and values."""
    rep = q.shape[0] // k.shape[0]
    k, v = np.repeat(k, rep, 0), np.repeat(v, rep, 0)
    scores = q @ k.transpose(0, 2, 1) / np.sqrt(q.shape[-1])
    if causal:
        new = q.shape[1]
        scores[:, np.arange(past + new)[None, :] > past + np.arange(new)[:, None]] = -np.inf
    p = np.exp(scores - scores.max(-1, keepdims=True))
    return (p / p.sum(-1, keepdims=True)) @ v


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for name, default in (("new", 1622), ("past", 380), ("heads", 8), ("kv-heads", 4)):
        parser.add_argument(f"--{name}", type=int, default=default)
    parser.add_argument("--head-dim", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    if min(args.new, args.heads, args.kv_heads, args.head_dim, args.repeats) < 1 or args.past < 0:
        print(f"error: sizes must be >= 1 (--past >= 0); got {vars(args)}", file=sys.stderr)
        return 2
    if args.heads % args.kv_heads:
        print(
            f"error: --heads {args.heads} is not a multiple of --kv-heads {args.kv_heads}",
            file=sys.stderr,
        )
        return 2
    new, past, nh, kvh, hd = args.new, args.past, args.heads, args.kv_heads, args.head_dim
    dims = type("Dims", (), {"num_heads": nh, "num_kv_heads": kvh, "head_dim": hd})
    feeds = gqa_feeds(dims, new, past)
    q = feeds["q"].reshape(new, nh, hd).transpose(1, 0, 2)
    k = np.concatenate([feeds["past_k"][0], feeds["k"].reshape(new, kvh, hd).transpose(1, 0, 2)], 1)
    v = np.concatenate([feeds["past_v"][0], feeds["v"].reshape(new, kvh, hd).transpose(1, 0, 2)], 1)
    causal = reference(q, k, v, past, causal=True)
    results = {}

    def record(name, sess, inputs, to_heads, want) -> None:
        out = to_heads(sess.run(None, inputs)[0])
        times = run_times(sess, inputs, args.repeats)
        results[name] = {
            "ms": float(np.median(times)) * 1e3,
            "max_abs_error": float(np.abs(out - want).max()),
        }

    flat = lambda o: o.reshape(new, nh, hd).transpose(1, 0, 2)  # noqa: E731
    record(
        "GroupQueryAttention",
        session(gqa_graph(dims, new, past), {"": 18, "com.microsoft": 1}),
        feeds,
        flat,
        causal,
    )
    f = TensorProto.FLOAT
    four = {
        "q": q[None].copy(),
        "k": feeds["k"].reshape(1, new, kvh, hd).transpose(0, 2, 1, 3).copy(),
        "v": feeds["v"].reshape(1, new, kvh, hd).transpose(0, 2, 1, 3).copy(),
        "past_k": feeds["past_k"],
        "past_v": feeds["past_v"],
    }
    attention = helper.make_graph(
        [
            helper.make_node(
                "Attention",
                ["q", "k", "v", "", "past_k", "past_v"],
                ["out", "present_k", "present_v"],
                is_causal=1,
                scale=hd**-0.5,
            )
        ],
        "attention23",
        [helper.make_tensor_value_info(n, f, list(a.shape)) for n, a in four.items()],
        [helper.make_tensor_value_info(n, f, None) for n in ("out", "present_k", "present_v")],
    )
    record(
        "Attention (opset 23, is_causal)",
        session(attention, {"": 23}),
        four,
        lambda o: o[0],
        causal,
    )
    # MultiHeadAttention: one K/V head per query head, no mask, so bidirectional.
    rep = nh // kvh
    keys = np.repeat(k, rep, 0).transpose(1, 0, 2).reshape(1, past + new, nh * hd)
    values = np.repeat(v, rep, 0).transpose(1, 0, 2).reshape(1, past + new, nh * hd)
    mha = helper.make_graph(
        [
            helper.make_node(
                "MultiHeadAttention",
                ["q", "k", "v"],
                ["out"],
                domain="com.microsoft",
                num_heads=nh,
                scale=hd**-0.5,
            )
        ],
        "mha",
        [
            helper.make_tensor_value_info("q", f, [1, new, nh * hd]),
            helper.make_tensor_value_info("k", f, [1, past + new, nh * hd]),
            helper.make_tensor_value_info("v", f, [1, past + new, nh * hd]),
        ],
        [helper.make_tensor_value_info("out", f, None)],
    )
    record(
        "MultiHeadAttention (no mask: bidirectional)",
        session(mha, {"": 18, "com.microsoft": 1}),
        {"q": feeds["q"], "k": keys, "v": values},
        flat,
        reference(q, k, v, past, causal=False),
    )
    for name, r in results.items():
        print(
            f"{name:45s} {r['ms']:8.1f} ms  max |error| {r['max_abs_error']:.1e}", file=sys.stderr
        )
    summary = {
        "bench": "attention",
        "machine": host_description(),
        "new": new,
        "past": past,
        "heads": nh,
        "kv_heads": kvh,
        "head_dim": hd,
        "repeats": args.repeats,
        "kernels": results,
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

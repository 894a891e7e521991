"""The last decoder layer's forms side by side: the same recipe's bundles exported with
--last-layer-attention eager (one query, its past copied), in-place (one query over the KV
buffer as it is) or fused (GroupQueryAttention, its KV in place); one process, taking turns, no
profiler.

    python -m tools.bench_last_layer --pair int8=BASE_BUNDLE,OTHER_BUNDLE [--pair int4=...]
        [--shapes 1:2300,545:1457,1588:414,2300:0] [--capacity 0] [--rounds 6] [--threads 2]

Each shape NEW:PAST is one decoder call of NEW tokens over PAST cached ones (random inputs,
every new token visual, the KV in the runtime's arena as OnnxPolicy holds it), the defaults
being the one-token step after the paper pyramid's sequence, approximate reuse's and exact
reuse's steady steps on the 2B cut, and a full prefill. ``--capacity``: the arena's room in
tokens (0: NEW + PAST; OnnxPolicy's is the pyramid's whole sequence, which an in-place last
layer reads in full, its unused positions masked). Every round times each bundle once (a
one-token call 20 times), the order reversed every other round; the JSON line gives per pair
and shape the OTHER/BASE time ratio per round as median [min, max] (``<other>_over_<base>``,
the forms as the manifests name them) and each side's median ms.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pair", action="append", default=[], metavar="NAME=BASE,OTHER")
    ap.add_argument("--shapes", default="1:2300,545:1457,1588:414,2300:0")
    ap.add_argument("--capacity", type=int, default=0)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    problems = [] if a.pair else ["--pair NAME=BASE,OTHER is required"]
    a.pairs = {}
    for p in a.pair:
        name, _, paths = p.partition("=")
        parts = paths.split(",")
        if not name or len(parts) != 2:
            problems.append(f"--pair {p!r}: expected NAME=BASE_BUNDLE,OTHER_BUNDLE")
            continue
        missing = [x for x in parts if not (Path(x) / "manifest.json").exists()]
        problems += [f"--pair {name}: {x} is not a bundle (no manifest.json)" for x in missing]
        a.pairs[name] = tuple(Path(x) for x in parts)
    try:
        a.shape_list = [tuple(int(v) for v in s.split(":")) for s in a.shapes.split(",")]
        bad = [s for s in a.shape_list if len(s) != 2 or s[0] < 1 or s[1] < 0]
        problems += [f"--shapes {s}: expected NEW>=1:PAST>=0" for s in bad]
    except ValueError:
        problems.append(f"--shapes {a.shapes!r}: expected NEW:PAST,NEW:PAST,...")
    if a.rounds < 1 or a.threads < 1 or a.capacity < 0:
        problems.append("--rounds and --threads must be >= 1, --capacity >= 0")
    if problems:
        print(f"error: {'; '.join(problems)}", file=sys.stderr)
        raise SystemExit(2)
    return a


def main(argv: list[str] | None = None) -> int:
    a = parse(argv)
    import memvln_edge  # noqa: F401 - before onnxruntime (telemetry off)
    from memvln_edge.bundle import Bundle
    from memvln_edge.errors import MemVLNError
    from memvln_edge.hostinfo import host_description
    from memvln_edge.runtime.decoder import DecoderRunner, KVArena, last_layer_fused
    from memvln_edge.runtime.sessions import SessionConfig, make_session

    rng = np.random.default_rng(0)
    runners, forms = {}, {}
    for name, paths in a.pairs.items():
        for tag, path in zip(("base", "other"), paths, strict=True):
            try:
                b = Bundle.open(path)
            except MemVLNError as exc:  # a corrupt or incompatible bundle: one line
                print(f"error: --pair {name}: {exc}", file=sys.stderr)
                return 2
            config = SessionConfig(intra_op_threads=a.threads, inter_op_threads=1)
            r = DecoderRunner(make_session(b.graph_path("decoder"), config))
            r.share_kv(last_layer_fused(b.manifest.optimizer))
            forms[(name, tag)] = b.manifest.optimizer.get("last_layer_attention", "eager")
            runners[(name, tag)] = (b, r)
        if forms[(name, "base")] == forms[(name, "other")]:
            print(f"error: --pair {name}: both last layers are {forms[(name, 'base')]}; "
                  "expected bundles exported with different --last-layer-attention",
                  file=sys.stderr)  # fmt: skip
            return 2
    results = {}
    for new, past in a.shape_list:
        reps = 20 if new == 1 else 1
        feeds = {}
        for key, (b, r) in runners.items():
            d = b.dims
            arena = KVArena(r, max(a.capacity, past + new))
            for i in range(d.num_layers):
                k = rng.standard_normal((1, d.num_kv_heads, past, d.head_dim), dtype=np.float32)
                arena.put(i, 0, k, k)
            emb = rng.standard_normal((new, d.hidden_size), dtype=np.float32) * 0.1
            deep = rng.standard_normal((d.num_deepstack, new, d.hidden_size), dtype=np.float32)
            pos = np.tile(np.arange(past, past + new)[None], (3, 1))
            feeds[key] = (arena, emb, pos, np.ones(new, bool), deep * 0.1)

        def call(key, feeds=feeds, reps=reps, past=past) -> float:
            _, r = runners[key]
            arena, emb, pos, vis, deep = feeds[key]
            t0 = time.perf_counter()
            for _ in range(reps):
                arena.length = past
                r.prefill_in(arena, emb, pos, vis, deep)
            return (time.perf_counter() - t0) * 1000.0 / reps

        for key in runners:  # warm-up
            call(key)
        ms: dict = {k: [] for k in runners}
        for rd in range(a.rounds):
            for key in list(runners)[:: -1 if rd % 2 else 1]:
                ms[key].append(call(key))
        row = {}
        for name in a.pairs:
            base, other = ms[(name, "base")], ms[(name, "other")]
            ratio = [o / b for o, b in zip(other, base, strict=True)]
            fb, fo = forms[(name, "base")], forms[(name, "other")]
            row[name] = {
                f"{fo}_over_{fb}": {
                    "median": float(np.median(ratio)),
                    "min": min(ratio),
                    "max": max(ratio),
                },  # fmt: skip
                f"{fb}_ms": float(np.median(base)),
                f"{fo}_ms": float(np.median(other)),
            }
        results[f"{new}:{past}"] = row
        print(f"new {new} past {past}: {json.dumps(row)}", file=sys.stderr, flush=True)
    pairs = {n: [str(p) for p in ps] for n, ps in a.pairs.items()}
    line = {"bench": "bench_last_layer", "pairs": pairs, "capacity": a.capacity, "rounds": a.rounds,
            "threads": a.threads, "results": results, "host": host_description()}  # fmt: skip
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Vision-graph parity of a quantised bundle vs its fp32 twin, on simulator frames vs white noise.

    python -m tools.check_vision_quant --fp32 B32 --quant B8 [--env miniworld:rooms]

Why it exists: quantised parity depends on the input distribution. It prints the SQNR (dB) of
image_embeds and deepstack_embeds per tier resolution for MiniWorld frames and for white-noise
frames of the same size, ending with one JSON line.
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def sqnr_db(ref: np.ndarray, x: np.ndarray) -> float:
    return float(
        10
        * np.log10((ref.astype(np.float64) ** 2).sum() / ((ref - x).astype(np.float64) ** 2).sum())
    )


def main(argv: list[str] | None = None) -> int:
    import onnxruntime as ort

    from memvln_edge.actions import LowLevel
    from memvln_edge.bundle import Bundle
    from memvln_edge.preprocess import preprocess_frame
    from memvln_edge.sim import make_env, make_episodes
    from memvln_edge.vision_tables import vision_tables

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fp32", required=True)
    parser.add_argument("--quant", required=True)
    parser.add_argument("--env", default="miniworld:rooms")
    parser.add_argument("--episodes", type=int, default=3)
    args = parser.parse_args(argv)
    ref, quant = Bundle.open(args.fp32), Bundle.open(args.quant)
    side = max(ref.spec.pyramid.resolutions)
    env, family = make_env(args.env, side)
    sim_frames = []
    for ep in make_episodes(family, range(args.episodes)):
        sim_frames.append(env.reset(ep))
        for a in (1, 1, 2, 1, 3, 1):
            sim_frames.append(env.step(LowLevel(a)).frame)
    env.close()
    rng = np.random.default_rng(0)
    noise = [rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for _ in sim_frames]
    out: dict[str, dict[str, float]] = {}
    s_ref, s_q = (
        ort.InferenceSession(str(b.graph_path("vision")), providers=["CPUExecutionProvider"])
        for b in (ref, quant)
    )
    d = ref.dims
    for res in sorted(set(ref.spec.pyramid.resolutions)):
        tables = vision_tables(res, d.patch_size, d.merge_size, d.vision_positions)
        for name, frames in (("sim", sim_frames), ("white_noise", noise)):
            pv = np.stack([preprocess_frame(f, res, ref.geometry)[0] for f in frames]).astype(
                np.float32
            )
            feeds = {"pixel_values": pv, **tables}
            a, b = s_ref.run(None, feeds), s_q.run(None, feeds)
            out[f"vision_{res}.{name}"] = {
                "image_embeds_db": sqnr_db(a[0], b[0]),
                "deepstack_embeds_db": sqnr_db(a[1], b[1]),
            }
            print(
                f"vision_{res} {name:11s} image_embeds {out[f'vision_{res}.{name}']['image_embeds_db']:5.1f} dB",
                flush=True,
            )
    print(
        json.dumps(
            {"fp32": args.fp32, "quant": args.quant, "precision": quant.precision, "sqnr": out}
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

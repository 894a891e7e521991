"""Calibration for static int8 (`memvln-export --int8 --qdq`): what each graph sees on an episode.

Static QDQ int8 fixes every activation scale at export time and stores QuantizeLinear /
DequantizeLinear pairs around each weight MatMul: the form TensorRT builds int8 engines from and
onnxruntime's CUDA provider has kernels for (dynamic int8 computes its scales per call, with
DynamicQuantizeLinear / MatMulIntegerToFloat, which have no CUDA kernels).

The scales come from the traced fp32 graphs run on a calibration episode built exactly as the
export-time validation episode (`memvln_export.validate`): the shared assembler, preprocessing and
pyramid, every decoder case (prefill, suffix after the reusable prefix with truncated past KV, one
appended token), the vision graph at every tier resolution. The episode's seed is the validation seed + CALIBRATION_SEED_OFFSET,
so the frames that set the scales are not the frames that check parity. Frames are smooth random
scenes by default. With `--frames DIR` (images from the deployment's own camera or simulator, in
natural file-name order) calibration takes the first half of the files and validation the second
half: disjoint, and from the same distribution if the folder mixes its scenes across both halves
(`tools/sim_frames.py` names files by episode seed first, so each half holds whole episodes of
every family). Each episode draws its half in a seeded random order. That matters: scales fitted to one input distribution
clip another (shipped policy, scales from MiniWorld frames judged on smooth random scenes: vision
18 dB, below the 20 dB gate; docs/export.md).
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np

from memvln_edge import bundle as B
from memvln_edge.checkpoint import Checkpoint
from memvln_edge.errors import MemVLNError
from memvln_edge.preprocess import preprocess_frame
from memvln_edge.runtime.decoder import DecoderRunner
from memvln_edge.sources.images import list_images
from memvln_edge.vision_tables import vision_tables
from memvln_export.modules import checkpoint_dims
from memvln_export.parts import vision_positions
from memvln_export.trace import TracedGraph
from memvln_export.validate import INSTRUCTION_WORDS, Episode, open_session

CALIBRATION_SEED_OFFSET = 1000


def vision_feeds(ckpt: Checkpoint, resolution: int, pixel_values: np.ndarray) -> dict:
    """vision.onnx's feeds for a batch [frames, patches, D] of resolution-px frames: the patches
    and the resolution's tables, computed by the runtime's own code."""
    g = ckpt.vision
    positions = vision_positions(checkpoint_dims(ckpt)[1])
    tables = vision_tables(resolution, g.patch_size, g.merge_size, positions)
    return {"pixel_values": pixel_values, **tables}


def load_frames(directory: str | Path) -> list[np.ndarray]:
    """RGB uint8 frames of every image in `directory`; MemVLNError naming the problem."""
    from PIL import Image, UnidentifiedImageError

    path = Path(directory)
    if not path.is_dir():
        raise MemVLNError(f"--frames {path}: not a directory; expected a folder of images")
    files = list_images(path)
    if not files:
        raise MemVLNError(f"--frames {path}: no .png/.jpg/.jpeg files; expected at least one image")
    frames = []
    for f in files:
        try:
            with Image.open(f) as im:
                frames.append(np.asarray(im.convert("RGB"), dtype=np.uint8))
        except (UnidentifiedImageError, OSError, Image.DecompressionBombError) as exc:
            raise MemVLNError(f"--frames {f}: not a readable image ({exc})") from None
    return frames


def calibration_feeds(
    ckpt: Checkpoint,
    staging: Path,
    embed_file: Path,
    graphs: list[TracedGraph],
    steps: int,
    seed: int,
    images: list[np.ndarray] | None = None,
    threads: int = 2,
    extra_resolutions: tuple[int, ...] = (),
) -> tuple[dict[str, list[dict[str, np.ndarray]]], int]:
    """({graph name: the input feeds it received over the calibration episode}, frames drawn).

    A resolution that only a profile adds (not a tier of the checkpoint's pyramid, so the
    episode never feeds it) gets `steps` extra frames, two per feed."""
    from memvln_export.streamref import streamed_hf_model

    seed = seed + CALIBRATION_SEED_OFFSET
    sessions = {g.name: open_session(staging / g.file, threads) for g in graphs}
    runner = DecoderRunner(sessions["decoder"])
    embed = B.export_embeddings(embed_file.parent)
    # The model is only the reference policy's carrier: build_inputs uses its memory, assembler
    # and tokenizer; every value below comes from the fp32 ONNX graphs.
    ep = Episode(ckpt, streamed_hf_model(ckpt), seed, images)
    feeds: dict[str, list[dict[str, np.ndarray]]] = {g.name: [] for g in graphs}
    next_frame = ep.frame

    ep.policy.reset(" ".join(random.Random(seed).choices(INSTRUCTION_WORDS, k=8)) + ".")
    prev_seq, prev_present = None, None
    for _ in range(steps):
        inputs, seq = ep.policy.build_inputs(next_frame())
        image: list = [None] * len(seq.frames)
        deep: list = [None] * len(seq.frames)
        for res, (idx, batch) in ep.tier_batches(seq, inputs).items():
            vision = vision_feeds(ckpt, res, batch)
            feeds["vision"].append(vision)
            emb, ds = sessions["vision"].run(None, vision)
            for j, i in enumerate(idx):
                image[i], deep[i] = emb[j], ds[j]
        embeds = embed[seq.input_ids].astype(np.float32)
        embeds[seq.visual_mask] = np.concatenate(image)
        deepstack = np.concatenate(deep, axis=1)
        calls = [runner.feeds(embeds, seq.position_ids, seq.visual_mask, deepstack)]
        cp = seq.common_prefix(prev_seq)
        if prev_present is not None and 0 < cp < len(seq):
            v0 = int(seq.visual_mask[:cp].sum())
            past = [(k[:, :, :cp], v[:, :, :cp]) for k, v in prev_present]
            suffix = (
                embeds[cp:],
                seq.position_ids[:, cp:],
                seq.visual_mask[cp:],
                deepstack[:, v0:],
            )
            calls.append(runner.feeds(*suffix, past))
        outs = [runner.run(f) for f in calls]
        feeds["decoder"] += calls
        if "lm_head" in feeds:
            feeds["lm_head"] += [
                {"last_hidden_state": o.last_hidden.astype(np.float32)} for o in outs
            ]
        present = outs[0].presents  # the full-sequence KV
        tok = ep.action_ids[int(np.argmax(outs[-1].action_logits[0]))]
        feeds["decoder"].append(runner.token_feeds(embed[[tok]], seq.next_position, present))
        prev_seq, prev_present = seq, present
    own = set(ckpt.spec.pyramid.resolutions)
    # Tiers the short episode never reached, and profile-only resolutions.
    for res in sorted(own | set(extra_resolutions)):
        for _ in range(1 if res in own else max(1, steps // 2)):
            pairs = [preprocess_frame(next_frame(), res, ckpt.vision) for _ in range(2)]
            feeds["vision"].append(vision_feeds(ckpt, res, np.stack([p for p, _ in pairs])))
    return feeds, ep.frames_drawn

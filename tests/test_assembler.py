"""The shared assembler against transformers' own Qwen3-VL code (the ground truth)."""

import numpy as np
import pytest

from memvln_edge.assembler import SequenceAssembler
from memvln_edge.checkpoint import load_checkpoint
from memvln_edge.memory import select_frames
from memvln_edge.preprocess import preprocess_frame
from memvln_edge.spec import PyramidConfig


@pytest.fixture(scope="module")
def ckpt(tiny_ckpt):
    return load_checkpoint(tiny_ckpt)


@pytest.fixture(scope="module")
def hf_model(ckpt):
    from memvln_edge.reference import load_hf_model

    return load_hf_model(ckpt)


def random_pyramid(rng):
    res = sorted(rng.choice([32, 64, 96, 128, 160], size=3, replace=True).tolist(), reverse=True)
    counts = [int(rng.integers(1, 4)), int(rng.integers(0, 4)), int(rng.integers(0, 6))]
    variant = str(rng.choice(["ascending", "descending", "u_shaped"]))
    return PyramidConfig(tuple(counts), tuple(res), variant)


@pytest.mark.parametrize("seed", range(6))
def test_position_ids_equal_get_rope_index(ckpt, hf_model, seed):
    import torch

    rng = np.random.default_rng(seed)
    pyramid = random_pyramid(rng)
    asm = SequenceAssembler(
        ckpt.tokenizer, ckpt.spec.with_pyramid(pyramid), ckpt.vision, ckpt.special
    )
    prompt = asm.begin(f"walk to the {rng.choice(['red', 'blue'])} box and stop {seed}")
    seq = asm.assemble(prompt, select_frames(int(rng.integers(1, 30)), pyramid))
    grids = torch.tensor([f.grid_thw for f in seq.frames])
    ids = torch.from_numpy(seq.input_ids)[None]
    mm_types = (ids == ckpt.special.image).int()
    ref, delta = hf_model.model.get_rope_index(
        ids, mm_token_type_ids=mm_types, image_grid_thw=grids
    )
    np.testing.assert_array_equal(seq.position_ids, ref[:, 0].numpy())
    assert seq.next_position == int(ref.max()) + 1
    assert seq.num_visual == sum(f.end - f.start for f in seq.frames)
    assert seq.num_visual == sum(g[1] * g[2] // 4 for g in (f.grid_thw for f in seq.frames))


@pytest.mark.parametrize("side", [32, 96, 128])
def test_preprocessing_equals_hf_image_processor(ckpt, side):
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    rng = np.random.default_rng(side)
    image = rng.integers(0, 256, (75, 133, 3), dtype=np.uint8)
    ours, grid = preprocess_frame(image, side, ckpt.vision)
    from memvln_edge.preprocess import resize_frame

    proc = Qwen2VLImageProcessorPil(
        patch_size=16,
        merge_size=2,
        temporal_patch_size=2,
        image_mean=[0.5] * 3,
        image_std=[0.5] * 3,
        size={"shortest_edge": 32 * 32, "longest_edge": 1024 * 1024},
    )
    theirs = proc(images=[resize_frame(image, side)], return_tensors="np")
    assert tuple(theirs["image_grid_thw"][0]) == grid
    np.testing.assert_allclose(ours, theirs["pixel_values"], atol=1e-6)


def test_common_prefix_finds_unchanged_frames(ckpt):
    pyramid = PyramidConfig((2, 2, 4), (96, 64, 32))
    asm = SequenceAssembler(
        ckpt.tokenizer, ckpt.spec.with_pyramid(pyramid), ckpt.vision, ckpt.special
    )
    prompt = asm.begin("go to the red box")
    a = asm.assemble(prompt, select_frames(9, pyramid))
    b = asm.assemble(prompt, select_frames(10, pyramid))
    n = b.common_prefix(a)
    # The head and the long-tier frames that stayed in place are shared; the new frame is not.
    head = len(prompt.head_ids)
    assert head < n < len(b)
    np.testing.assert_array_equal(a.input_ids[:n], b.input_ids[:n])
    np.testing.assert_array_equal(a.position_ids[:, :n], b.position_ids[:, :n])
    assert b.common_prefix(b) == len(b)
    assert b.common_prefix(None) == 0
    other = asm.assemble(asm.begin("go to the blue ball"), select_frames(10, pyramid))
    assert other.common_prefix(b) < head + 1


def test_prompt_tokenised_once_per_episode(ckpt):
    calls = []

    class Counting:
        def __init__(self, tok):
            self.tok = tok

        def encode(self, text, add_special_tokens=False):
            calls.append(text)
            return self.tok.encode(text, add_special_tokens=add_special_tokens)

    asm = SequenceAssembler(Counting(ckpt.tokenizer), ckpt.spec, ckpt.vision, ckpt.special)
    prompt = asm.begin("go")
    before = len(calls)
    for t in range(1, 20):
        asm.assemble(prompt, select_frames(t, ckpt.spec.pyramid))
    assert len(calls) == before == 2

"""The export's streamed reference (memvln_export.streamref) against transformers' own fully
resident model: the streamed layers, vision blocks, mergers, embedding rows and chunked head
must compute the same numbers, and hold none of those weights between calls."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("transformers")

from memvln_edge.checkpoint import load_checkpoint  # noqa: E402
from memvln_edge.reference import ReferencePolicy  # noqa: E402
from memvln_export import budget, streamref  # noqa: E402

TOL = 1e-5  # relative to the largest reference magnitude: float32, summation order only


def _close(ref: torch.Tensor, x: torch.Tensor) -> float:
    ref, x = ref.detach().float(), x.detach().float()
    return float((ref - x).abs().max() / ref.abs().max())


@pytest.fixture(scope="module")
def pair(tiny_ckpt):
    ckpt = load_checkpoint(tiny_ckpt)
    ref = ReferencePolicy(ckpt, dtype="fp32", device="cpu")
    streamed = ReferencePolicy(
        ckpt, dtype="fp32", device="cpu", model=streamref.streamed_hf_model(ckpt)
    )
    return ref, streamed


def test_streamed_reference_matches_transformers(pair, frames, monkeypatch):
    ref, st = pair
    # a small head chunk, so the chunked head is exercised at the tiny vocabulary too
    monkeypatch.setattr(budget, "HEAD_CHUNK_ROWS", 97)
    for p in (ref, st):
        p.reset("walk past the red chair and stop at the door")
    for frame in frames[:4]:
        a, b = ref.step(frame), st.step(frame)
        assert a.action_id == b.action_id
        assert _close(torch.from_numpy(a.logits), torch.from_numpy(b.logits)) < TOL
    # the whole vocabulary and the vision features of the last step's inputs
    inputs, _ = st.build_inputs(frames[4])
    with torch.inference_mode():
        va = ref.model.model.get_image_features(
            inputs["pixel_values"], inputs["image_grid_thw"], return_dict=True
        )
        vb = st.model.model.get_image_features(
            inputs["pixel_values"], inputs["image_grid_thw"], return_dict=True
        )
        assert _close(torch.cat(list(va.pooler_output)), torch.cat(list(vb.pooler_output))) < TOL
        for fa, fb in zip(va.deepstack_features, vb.deepstack_features, strict=True):
            assert _close(torch.cat(list(fa)), torch.cat(list(fb))) < TOL
        la = ref.model(**inputs, logits_to_keep=1).logits
        lb = st.model(**inputs, logits_to_keep=1).logits
    assert la.shape == lb.shape and la.shape[-1] == ref.ckpt.config["text_config"]["vocab_size"]
    assert _close(la, lb) < TOL


def test_streamed_reference_keeps_no_large_weight_resident(pair):
    _, st = pair
    model = st.model
    vocab = st.ckpt.config["text_config"]["vocab_size"]
    visual = model.model.visual
    streamed = [*model.model.language_model.layers, *visual.blocks, visual.merger]
    streamed += list(visual.deepstack_merger_list)
    assert streamed and all(p.is_meta for m in streamed for p in m.parameters())
    assert not [b for m in streamed for b in m.buffers()]  # to_empty would leave them garbage
    resident = {n: p for n, p in model.named_parameters() if not p.is_meta}
    assert all(vocab not in p.shape for p in resident.values()), "no vocabulary-sized table"
    assert isinstance(model.model.language_model.embed_tokens, streamref.StreamedEmbedding)
    assert isinstance(model.lm_head, streamref.StreamedHead)

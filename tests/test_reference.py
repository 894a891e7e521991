"""The transformers reference policy and the text-action parser."""

import numpy as np
import pytest
import torch

from memvln_edge.reference import ReferencePolicy
from memvln_edge.textaction import action_text, parse_text_action


@pytest.fixture(scope="module")
def policy(tiny_ckpt):
    return ReferencePolicy(tiny_ckpt, dtype="fp32", device="cpu")


def run(policy, frames, instruction="walk to the red box and stop"):
    policy.reset(instruction)
    return [policy.step(f) for f in frames]


def test_deterministic(policy, frames):
    a = run(policy, frames[:6])
    b = run(policy, frames[:6])
    for x, y in zip(a, b, strict=True):
        assert x.action_id == y.action_id
        np.testing.assert_array_equal(x.logits, y.logits)


def test_action_is_argmax_of_the_ten_action_logits_of_one_plain_hf_forward(policy, frames):
    """Recompute the step with the stock HF pipeline (HF computes M-RoPE itself) and compare."""
    policy.reset("go down the hallway")
    for f in frames[:5]:
        out = policy.step(f)
    policy.reset("go down the hallway")
    for f in frames[:4]:
        policy.step(f)
    inputs, _ = policy.build_inputs(frames[4])
    ids = inputs["input_ids"]
    with torch.inference_mode():
        logits = policy.model(
            input_ids=ids,
            pixel_values=inputs["pixel_values"],
            image_grid_thw=inputs["image_grid_thw"],
            mm_token_type_ids=(ids == policy.ckpt.special.image).int(),
        ).logits[0, -1]
    ten = logits[list(policy.ckpt.action_token_ids)].numpy()
    np.testing.assert_allclose(out.logits, ten, rtol=1e-5, atol=1e-6)
    assert out.action_id == int(np.argmax(ten))
    assert out.tokens_recomputed == ids.shape[1] and out.tokens_reused == 0
    assert set(out.latency_ms) >= {"preprocess", "vision", "decoder", "total"}


def test_instruction_changes_logits(policy, frames):
    a = run(policy, frames[:3], "walk to the red box")
    b = run(policy, frames[:3], "turn left at the kitchen")
    assert not np.allclose(a[-1].logits, b[-1].logits)


def test_text_action_mode_parses_generation(tiny_ckpt, frames):
    p = ReferencePolicy(tiny_ckpt, text_action=True, device="cpu")
    p.reset("go")
    out = p.step(frames[0])
    assert isinstance(out.text, str)
    assert (out.action_id, out.parsed) == parse_text_action(out.text)
    assert "generate" in out.latency_ms


def test_generate_tokens_cost_grows_with_tokens(policy, frames, monkeypatch):
    """The profiler's text-generation cost: one prefill, then n - 1 one-token steps on the
    cache at consecutive positions. Not a timing assertion: the work is counted."""
    calls: list[tuple[int, int | None]] = []
    forward = policy.model.forward

    def counted(*args, **kwargs):
        ids, pos = kwargs["input_ids"], kwargs.get("position_ids")
        calls.append((ids.shape[1], None if pos is None else int(pos.max())))
        return forward(*args, **kwargs)

    monkeypatch.setattr(policy.model, "forward", counted)
    policy.reset("go")
    decoded = {}
    for n, frame in zip((1, 5, 9), frames, strict=False):
        calls.clear()
        assert policy.generate_tokens(frame, n) > 0
        prefill, *steps = calls
        assert prefill[0] > 1 and len(steps) == n - 1
        assert all(length == 1 for length, _ in steps)
        positions = [p for _, p in steps]
        if steps:  # one token each, at consecutive positions after the prefill
            assert positions == list(range(positions[0], positions[0] + n - 1))
        decoded[n] = sum(length for length, _ in calls) - prefill[0]
    assert decoded == {1: 0, 5: 4, 9: 8}


@pytest.mark.parametrize(
    "text, expected",
    [
        ("The next action is stop.", (0, True)),
        ("The next action is move forward 75 cm.", (3, True)),
        ("go forward 0.5 m", (2, True)),
        ("move forward 40 cm", (2, True)),
        ("turn left 30 degrees", (5, True)),
        ("Turn Right 45 deg", (9, True)),
        ("turn right 20 degrees then stop", (7, True)),
        ("stop, then turn left 15 degrees", (0, True)),
        ("fly to the moon", (0, False)),
        ("", (0, False)),
        ("turn left", (0, False)),
        ("move forward 0 cm", (0, False)),
    ],
)
def test_parse_text_action(text, expected):
    assert parse_text_action(text) == expected


@pytest.mark.parametrize("action_id", range(10))
def test_action_text_round_trips(action_id):
    assert parse_text_action(action_text(action_id)) == (action_id, True)


@pytest.mark.parametrize(
    "quantisation, layer, max_rel", [("bnb8", "Linear8bitLt", 0.05), ("bnb4", "Linear4bit", 0.3)]
)
def test_bitsandbytes_reference(tiny_ckpt, frames, policy, quantisation, layer, max_rel):
    """bitsandbytes really quantises the text layers (vision stays fp) and stays close to fp32."""
    pytest.importorskip("bitsandbytes", reason="requires bitsandbytes (the bnb extra)")
    q = ReferencePolicy(tiny_ckpt, device="cpu", quantisation=quantisation)
    assert type(q.model.model.language_model.layers[0].mlp.up_proj).__name__ == layer
    assert type(q.model.model.visual.blocks[0].mlp.linear_fc1).__name__ == "Linear"
    a = run(q, frames[:3])
    b = run(policy, frames[:3])
    for x, y in zip(a, b, strict=True):
        err = float(np.abs(x.logits - y.logits).max()) / float(np.abs(y.logits).max())
        assert 0 < err < max_rel  # > 0: the weights really changed

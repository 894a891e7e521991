"""Approximate KV reuse (docs/reuse.md): re-rotation is exact where it must be, the split decoder
calls are causal, refresh 1 is exact reuse, and memory stays bounded."""

import json
import shutil
import subprocess

import numpy as np
import pytest

from memvln_edge import bundle as B
from memvln_edge.errors import BundleError
from memvln_edge.runtime.onnx_policy import FrameEntry, OnnxPolicy
from memvln_edge.runtime.rerotate import Rerotator
from memvln_edge.runtime.reuse_plan import ReusePlan, Segment, plan_step

INSTRUCTION = "walk past the blue ball and stop at the red box"


def episode_frames(n, seed=3):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (72, 96, 3), dtype=np.uint8) for _ in range(n)]


def run(policy, frames, instruction=INSTRUCTION):
    policy.reset(instruction)
    return [policy.step(f) for f in frames]


@pytest.fixture(scope="module")
def one_layer_bundle(tiny_ckpt, tmp_path_factory):
    """The tiny checkpoint cut to its first decoder layer, exported in fp32 (no validation:
    the exporter's parity is tested elsewhere; here the bundle is compared with itself)."""
    from safetensors.numpy import load_file, save_file

    from memvln_export.cli import main

    root = tmp_path_factory.mktemp("ckpt1") / "tiny-1layer"
    shutil.copytree(tiny_ckpt, root)
    config = json.loads((root / "config.json").read_text())
    config["text_config"]["num_hidden_layers"] = 1
    (root / "config.json").write_text(json.dumps(config))
    prefix = "model.language_model.layers."
    for shard in root.glob("*.safetensors"):
        tensors = load_file(shard)
        kept = {
            k: v
            for k, v in tensors.items()
            if not (k.startswith(prefix) and int(k[len(prefix) :].split(".")[0]) >= 1)
        }
        save_file(kept, shard, metadata={"format": "pt"})
    index = root / "model.safetensors.index.json"
    if index.is_file():
        data = json.loads(index.read_text())
        data["weight_map"] = {
            k: v
            for k, v in data["weight_map"].items()
            if not (k.startswith(prefix) and int(k[len(prefix) :].split(".")[0]) >= 1)
        }
        index.write_text(json.dumps(data))
    out = tmp_path_factory.mktemp("bundles1") / "tiny-1layer-fp32"
    assert main(["--ckpt", str(root), "--out", str(out), "--fp32", "--no-validate"]) == 0
    return out


# ---------------------------------------------------------------------------- re-rotation


def _layer0_keys(policy, embeds, positions):
    """present.0.key of the decoder graph for `embeds` [1, n, H] at M-RoPE `positions` [3, n]:
    layer 0's keys depend on nothing but the token and its position."""
    d = policy.dims
    n = embeds.shape[1]
    feeds = {
        "inputs_embeds": embeds,
        "position_ids": positions[:, None, :].astype(np.int64),
        "attention_mask": np.ones((1, n), dtype=np.int64),
        "visual_mask": np.zeros((1, n), dtype=bool),
        "deepstack_embeds": np.zeros((d.num_deepstack, 0, d.hidden_size), np.float32),
    }
    empty = np.zeros((1, d.num_kv_heads, 0, d.head_dim), np.float32)
    for i in range(d.num_layers):
        feeds.update(dict.fromkeys(B.past_names(i), empty))
    return policy.decoder.run(["present.0.key"], feeds)[0]


@pytest.mark.parametrize("shift", ["uniform", "per_axis"])
def test_rerotated_key_equals_the_key_computed_at_the_new_position(fp32_bundle, shift):
    """The decoder graph's own rotary at p + delta == the host re-rotation of its key at p, for
    the uniform shift of a moved frame and for any per-axis change (the M-RoPE section map)."""
    policy = OnnxPolicy(fp32_bundle)
    rng = np.random.default_rng(0)
    n = 24
    embeds = rng.standard_normal((1, n, policy.dims.hidden_size)).astype(np.float32)
    old = np.stack([np.full(n, 40), 40 + np.arange(n) // 6, 40 + np.arange(n) % 6])
    if shift == "uniform":
        delta = np.full((3, n), 137)
    else:
        delta = np.stack([np.full(n, -25), np.arange(n) + 3, 2 * np.arange(n) - 30])
    k_old = _layer0_keys(policy, embeds, old)
    k_new = _layer0_keys(policy, embeds, old + delta)
    turned = Rerotator.for_bundle(policy.bundle).rerotate(k_old, delta)
    scale = float(np.abs(k_new).max())
    assert float(np.abs(turned - k_new).max()) <= 1e-5 * scale
    # Not trivially close: the keys at the two positions differ by far more than the tolerance.
    assert float(np.abs(k_old - k_new).max()) > 1e-2 * scale


def test_single_layer_approximate_agrees_with_exact(one_layer_bundle):
    """One layer: every cached key and value depends only on its token and position, so the
    re-rotated cache is the exact one and approximate reuse must match exact reuse to float
    rounding, while doing less decoder work."""
    frames = episode_frames(24)
    exact = run(OnnxPolicy(one_layer_bundle), frames)
    approx = run(OnnxPolicy(one_layer_bundle, reuse_mode="approximate", refresh=0), frames)
    for e, a in zip(exact, approx, strict=True):
        assert a.action_id == e.action_id
        np.testing.assert_allclose(a.logits, e.logits, rtol=0, atol=1e-5)
    assert sum(a.tokens_rerotated for a in approx) > 0
    assert sum(a.tokens_recomputed for a in approx) < sum(e.tokens_recomputed for e in exact)


def test_split_calls_are_causal(fp32_bundle):
    """With the exact KV of this very sequence as the cache, a plan that recomputes spans in the
    MIDDLE (the new long frame, the new short frame) and the tail must give the exact logits and
    KV in every layer: each recomputed token attends to exactly the tokens before it. The
    negative control, those tokens attending to the cached ones after them too (all cached
    tokens as past), is measurably wrong, so this test can fail."""
    frames = episode_frames(9)
    full = OnnxPolicy(fp32_bundle, reuse=False)
    outs = run(full, frames)
    seq, kv = full._prev, full._kv
    frame_spans = [s for s in seq.spans if s.kind == "frame"]
    mid_a, mid_b = frame_spans[1], frame_spans[-3]  # two frames inside the sequence
    tail = seq.spans[-1]
    segs = (
        Segment(0, mid_a.start, False, 0),
        Segment(mid_a.start, mid_a.end, True),
        Segment(mid_a.end, mid_b.start, False, mid_a.end),
        Segment(mid_b.start, mid_b.end, True),
        Segment(mid_b.end, tail.start, False, mid_b.end),
        Segment(tail.start, tail.end, True),
    )
    policy = OnnxPolicy(fp32_bundle, reuse_mode="approximate")
    policy.reset(INSTRUCTION)
    for f in frames:
        policy.memory.push(FrameEntry(f))
    policy._encode_missing(seq, {})
    policy._prev, policy._kv = seq, kv
    logits = policy._decode(seq, ReusePlan(segs, 0), {})
    scale = float(np.abs(outs[-1].logits).max())
    assert float(np.abs(logits - outs[-1].logits).max()) <= 1e-5 * scale
    for (k, v), (k0, v0) in zip(policy._kv, kv, strict=True):
        np.testing.assert_allclose(k, k0, atol=1e-5)
        np.testing.assert_allclose(v, v0, atol=1e-5)
    # Negative control (reordering instead of splitting): mid_a's tokens run as new tokens after
    # ALL the other exact KV, later tokens included; their last-layer keys come out wrong.
    rest = np.r_[0 : mid_a.start, mid_a.end : len(seq)]
    past = [(k[:, :, rest], v[:, :, rest]) for k, v in kv]
    embeds, visual, deepstack = policy.decoder_inputs(seq, mid_a.start, mid_a.end)
    positions = seq.position_ids[:, mid_a.start : mid_a.end]
    feeds = policy.runner.feeds(embeds, positions, visual, deepstack, past)
    assert feeds["attention_mask"].shape == (1, len(seq))  # every other token as past
    presents = policy.runner.run(feeds).presents
    n = mid_a.end - mid_a.start
    k_wrong = presents[-1][0][:, :, -n:]
    k_right = kv[-1][0][:, :, mid_a.start : mid_a.end]
    assert float(np.abs(k_wrong - k_right).max()) > 1e-3 * float(np.abs(k_right).max())


# ------------------------------------------------------------------------ refresh and plans


@pytest.mark.parametrize("chunk", [0, 8])
def test_refresh_1_is_bit_identical_to_exact_reuse(fp32_bundle, chunk):
    frames = episode_frames(14)
    exact = run(OnnxPolicy(fp32_bundle, decoder_chunk=chunk), frames)
    approx = run(
        OnnxPolicy(fp32_bundle, reuse_mode="approximate", refresh=1, decoder_chunk=chunk), frames
    )
    for e, a in zip(exact, approx, strict=True):
        np.testing.assert_array_equal(a.logits, e.logits)
        assert (a.tokens_recomputed, a.tokens_reused, a.tokens_rerotated) == (
            e.tokens_recomputed, e.tokens_reused, 0,
        )  # fmt: skip


def test_refresh_steps_are_exact_and_the_others_reuse_more(fp32_bundle):
    """refresh 4: steps 0, 4, 8, ... give exact reuse's logits (the approximate KV is not trusted
    past its exact prefix); the steps between recompute less and re-rotate moved frames."""
    frames = episode_frames(18)
    exact_policy = OnnxPolicy(fp32_bundle)
    exact = run(exact_policy, frames)
    policy = OnnxPolicy(fp32_bundle, reuse_mode="approximate", refresh=4)
    approx = run(policy, frames)
    drift = []
    for t, (e, a) in enumerate(zip(exact, approx, strict=True)):
        seq_len = e.tokens_recomputed + e.tokens_reused
        assert a.tokens_recomputed + a.tokens_reused == seq_len
        assert 0 <= a.tokens_rerotated <= a.tokens_reused
        scale = float(np.abs(e.logits).max())
        if t % 4 == 0:
            assert a.tokens_rerotated == 0
            assert float(np.abs(a.logits - e.logits).max()) <= 1e-5 * scale
        else:
            assert a.tokens_recomputed <= e.tokens_recomputed
            drift.append(float(np.abs(a.logits - e.logits).max()) / scale)
    late = [a for t, a in enumerate(approx) if t >= 6 and t % 4]
    assert all(a.tokens_rerotated > 0 for a in late)
    assert sum(a.tokens_recomputed for a in late) < sum(
        e.tokens_recomputed for t, e in enumerate(exact) if t >= 6 and t % 4
    )
    # Three layers: the approximation is real (not exact by accident) and small.
    assert 1e-5 < max(drift) < 0.5
    c = policy.counters
    assert c.exact_steps == 5 and c.approximate_steps == len(frames) - 5
    assert c.decoder_tokens == sum(a.tokens_recomputed for a in approx)
    assert c.reused_tokens == sum(a.tokens_reused for a in approx)
    assert c.rerotated_tokens == sum(a.tokens_rerotated for a in approx)
    assert policy.name.endswith("-approx-r4")


def test_plan_keeps_moved_frames_and_recomputes_new_ones(fp32_bundle):
    """The plan of a step in the ascending pyramid: the head stays, frames still held at their
    resolution are cached (moved ones flagged), the new frame, the tier changes and the tail
    are computed; the exact part ends at the first moved frame."""
    policy = OnnxPolicy(fp32_bundle)
    frames = episode_frames(7)
    run(policy, frames[:6])
    prev = policy._prev
    seq = policy.assembler.assemble(policy._prompt, policy.memory.push(FrameEntry(frames[6])))
    plan = plan_step(seq, prev, len(prev), approximate=True)
    held = {s.key for s in prev.spans if s.kind == "frame"}
    covered = []
    for seg in plan.segments:
        covered += range(seg.start, seg.end)
        for span in seq.spans:
            if seg.start <= span.start < seg.end:
                new = span is seq.spans[-1] or (span.kind == "frame" and span.key not in held)
                assert seg.compute == new, (span.key, seg)
    assert covered == list(range(len(seq)))  # in order, no gap, no overlap
    assert plan.segments[-1].compute and plan.segments[-1].end == len(seq)
    assert plan.rerotated > 0 and plan.recomputed + plan.reused == len(seq)
    first_moved = min(s.start for s in plan.segments if not s.compute and s.moved)
    assert plan.exact_after <= first_moved
    exact = plan_step(seq, prev, len(prev), approximate=False)
    assert [s.compute for s in exact.segments] == [False, True]
    assert exact.exact_after == len(seq)


def test_memory_is_bounded_over_1000_approximate_steps(fp32_bundle):
    """Never refreshed, 1,000 steps: frames, vision caches and the KV stay bounded (the KV holds
    one sequence), plans stay a handful of segments, and the logits stay finite."""
    policy = OnnxPolicy(fp32_bundle, reuse_mode="approximate", refresh=0)
    policy.reset("go")
    rng = np.random.default_rng(0)
    limit = sum(policy.pyramid.counts)
    base = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    # Bounds that do not grow with the episode: the KV of the full pyramid's sequence, and every
    # kept frame holding its vision outputs at every tier resolution.
    d, prompt = policy.dims, None
    longest = 0
    for t in range(1000):
        out = policy.step(np.roll(base, t, axis=0))
        prompt = policy._prompt
        assert np.all(np.isfinite(out.logits))
        assert len(policy.memory) <= limit
        assert policy._kv[0][0].shape[2] == len(policy._prev)  # one sequence, not the episode
        longest = max(longest, len(policy._prev))
        if t % 50 == 49:
            cached = sum(
                a.nbytes
                for i in policy.memory.kept
                for cache in (policy.memory[i].embeds, policy.memory[i].deepstack)
                for a in cache.values()
            )
            kv = sum(k.nbytes + v.nbytes for k, v in policy._kv)
            per_frame = sum(
                (1 + d.num_deepstack) * (r // 32) ** 2 * d.hidden_size * 4
                for r in set(policy.pyramid.resolutions)
            )
            assert cached <= limit * per_frame
            assert kv == len(policy._prev) * d.num_layers * 2 * d.num_kv_heads * d.head_dim * 4
    full = len(prompt.head_ids) + len(prompt.tail_ids)
    full += sum(
        n * ((r // 32) ** 2 + 2)
        for n, r in zip(policy.pyramid.counts, policy.pyramid.resolutions, strict=True)
    )
    assert longest == full
    assert policy.counters.rerotated_tokens > 0


def test_forks_keep_their_own_reuse_state(fp32_bundle, frames):
    """Forks of an approximate policy interleaved act exactly as each does alone: each has its
    own KV, exactness and refresh schedule; mode and interval come from the parent."""
    base = OnnxPolicy(fp32_bundle, reuse_mode="approximate", refresh=3)
    instrs = ("walk to the red chair.", "turn left at the door.")
    solo = {}
    for instr, offset in zip(instrs, (0, 3), strict=True):
        p = base.fork()
        p.reset(instr)
        solo[instr] = [p.step(f).logits for f in frames[offset : offset + 9]]
    a, b = base.fork(), base.fork()
    assert (a.reuse_mode, a.refresh) == ("approximate", 3) and a.decoder is base.decoder
    a.reset(instrs[0])
    b.reset(instrs[1])
    # a runs two steps ahead of b, so the two refresh schedules are out of phase.
    got = {instrs[0]: [a.step(f).logits for f in frames[:2]], instrs[1]: []}
    for i in range(2, 9):
        got[instrs[0]].append(a.step(frames[i]).logits)
        got[instrs[1]].append(b.step(frames[i + 1]).logits)
    got[instrs[1]] += [b.step(f).logits for f in frames[10:12]]
    for instr in instrs:
        assert len(got[instr]) == 9
        for x, y in zip(got[instr], solo[instr], strict=True):
            np.testing.assert_array_equal(x, y)
    assert a.counters.exact_steps == b.counters.exact_steps == 3  # steps 0, 3, 6
    assert base.counters.decoder_calls == 0 and base._kv is None


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"reuse_mode": "approximate", "refresh": 4}, {"decoder_chunk": 7}, {"reuse": False}],
    ids=["exact", "approximate-r4", "chunk7", "no-reuse"],
)
def test_kv_in_place_keeps_the_copied_kv_bit_for_bit(fp32_bundle, kwargs):
    """The KV arena (GroupQueryAttention reading and writing one buffer per layer in place)
    computes the same KV, bit for bit, and the same plans as a past fed as arrays, and the same
    logits to float32 rounding (the in-place last layer's one query also sees the arena's unused
    positions, masked: its sums run in another order; an eager last layer's are bit for bit,
    test_in_place_last_layer_matches_the_eager_form); the episode's KV stays in the arena
    between steps (nothing copied for an unmoved prefix)."""
    frames = episode_frames(10)
    in_place = OnnxPolicy(fp32_bundle, kv_in_place=True, **kwargs)
    copied = OnnxPolicy(fp32_bundle, kv_in_place=False, **kwargs)
    assert OnnxPolicy(fp32_bundle).kv_in_place  # the default for a fused CPU bundle
    assert in_place.kv_in_place and not copied.kv_in_place
    # every GroupQueryAttention layer's KV in place; the last layer's read there as it is
    layers = in_place.bundle.dims.num_layers
    assert in_place.runner.shared_layers == frozenset(range(layers - 1))
    assert in_place.runner.last_in_place

    def same(a, b, pa, pb):
        np.testing.assert_allclose(a.logits, b.logits, rtol=0, atol=1e-6 * np.abs(b.logits).max())
        assert (a.tokens_recomputed, a.tokens_reused, a.tokens_rerotated) == (
            b.tokens_recomputed, b.tokens_reused, b.tokens_rerotated,
        )  # fmt: skip
        for (k, v), (k2, v2) in zip(pa._kv, pb._kv, strict=True):
            np.testing.assert_array_equal(k, k2)
            np.testing.assert_array_equal(v, v2)

    in_place.reset(INSTRUCTION)
    copied.reset(INSTRUCTION)
    for f in frames:
        same(in_place.step(f), copied.step(f), in_place, copied)
    assert in_place._arena.holds(in_place._kv) and not copied._arena
    fork = in_place.fork()
    assert fork._arena is None  # a fork's KV is its own
    fork.reset(INSTRUCTION)
    copied.reset(INSTRUCTION)
    for f in frames[:3]:
        same(fork.step(f), copied.step(f), fork, copied)
    assert fork._arena is not in_place._arena


@pytest.mark.parametrize(
    "kwargs", [{}, {"reuse_mode": "approximate", "refresh": 4}], ids=["exact", "approximate-r4"]
)
def test_fused_last_layer_kv_in_place_is_bit_identical(fused_last_bundle, kwargs):
    """A bundle whose last layer is GroupQueryAttention too: every layer's KV in place, the
    last layer's included, and the same logits bit for bit as a past fed as arrays."""
    frames = episode_frames(10)
    in_place = OnnxPolicy(fused_last_bundle, kv_in_place=True, **kwargs)
    copied = OnnxPolicy(fused_last_bundle, kv_in_place=False, **kwargs)
    layers = in_place.bundle.dims.num_layers
    assert in_place.runner.shared_layers == frozenset(range(layers))
    for a, b in zip(run(in_place, frames), run(copied, frames), strict=True):
        np.testing.assert_array_equal(a.logits, b.logits)


@pytest.mark.parametrize(
    "kwargs", [{}, {"reuse_mode": "approximate", "refresh": 4}], ids=["exact", "approximate-r4"]
)
def test_in_place_last_layer_matches_the_eager_form(fp32_bundle, eager_last_bundle, kwargs):
    """An in-place last layer reads the arena's whole buffer (its unused positions masked) and
    returns its new KV, which the runner appends: the arena, the same graph fed exact arrays,
    and an eager last layer's bundle (its past a copy, bit-identical between arena and arrays)
    agree to float32 rounding, with the same reuse counters; the KV the policy keeps is every
    token's, bit for bit."""
    frames = episode_frames(10)
    in_place = OnnxPolicy(fp32_bundle, kv_in_place=True, **kwargs)
    copied = OnnxPolicy(fp32_bundle, kv_in_place=False, **kwargs)
    eager = OnnxPolicy(eager_last_bundle, **kwargs)
    layers = in_place.bundle.dims.num_layers
    assert in_place.runner.last_in_place and not eager.runner.last_in_place
    assert in_place.runner.shared_layers == frozenset(range(layers - 1))
    for a, b, c in zip(run(in_place, frames), run(copied, frames), run(eager, frames), strict=True):
        scale = np.abs(c.logits).max()
        np.testing.assert_allclose(a.logits, b.logits, rtol=0, atol=1e-6 * scale)
        np.testing.assert_allclose(a.logits, c.logits, rtol=0, atol=1e-6 * scale)
        assert (a.tokens_recomputed, a.tokens_reused) == (c.tokens_recomputed, c.tokens_reused)
    assert in_place._arena.capacity > in_place._arena.length  # a buffer longer than its past
    for (k, v), (k2, v2) in zip(in_place._kv, copied._kv, strict=True):
        np.testing.assert_array_equal(k, k2)
        np.testing.assert_array_equal(v, v2)
    assert eager.kv_in_place and not eager.runner.last_in_place  # its last layer's past copied
    on_copies = OnnxPolicy(eager_last_bundle, kv_in_place=False, **kwargs)
    for a, b in zip(run(eager, frames), run(on_copies, frames), strict=True):
        np.testing.assert_array_equal(a.logits, b.logits)


# ---------------------------------------------------------------------------- input checks


def test_approximate_reuse_needs_the_bundles_rope_parameters(fp32_bundle, tmp_path):
    """dims.rope (what re-rotation needs) is part of the bundle format: a manifest without it is
    refused at load, in one line naming it; one whose sections contradict head_dim too."""
    old = tmp_path / "old"
    shutil.copytree(fp32_bundle, old)
    manifest = json.loads((old / "manifest.json").read_text())
    assert manifest["dims"]["rope"]["mrope_section"] == [4, 2, 2]
    del manifest["dims"]["rope"]
    (old / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match=r"dims\.rope") as info:
        OnnxPolicy(old, reuse_mode="approximate")
    assert len(str(info.value).splitlines()) == 1
    manifest["dims"]["rope"] = {"theta": 5e5, "mrope_section": [4, 2, 3], "interleaved": True}
    (old / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match=r"mrope_section.*head_dim / 2 = 8"):
        OnnxPolicy(old)


@pytest.mark.parametrize(
    "kwargs, needle",
    [
        ({"reuse_mode": "streaming"}, "reuse_mode"),
        ({"reuse_mode": "approximate", "refresh": -1}, "refresh"),
        ({"reuse_mode": "approximate", "refresh": 2.0}, "refresh"),
        ({"reuse_mode": "approximate", "reuse": False}, "reuse=True"),
    ],
)
def test_bad_policy_arguments(fp32_bundle, kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        OnnxPolicy(fp32_bundle, **kwargs)


def test_profile_reuse_keys(tmp_path):
    from memvln_edge.errors import ProfileError
    from memvln_edge.profiles import load_profile

    head = 'providers = ["CPUExecutionProvider"]\nprecision = "fp32"\ndeadline_ms = 500\n'
    good = tmp_path / "approx.toml"
    good.write_text(head + 'reuse = "approximate"\nrefresh = 4\n')
    p = load_profile(good)
    assert (p.reuse, p.refresh) == ("approximate", 4)
    assert load_profile("cpu").reuse == "exact"
    for body, needle in (('reuse = "fuzzy"', "reuse"), ("refresh = -2", "refresh")):
        bad = tmp_path / "bad.toml"
        bad.write_text(head + body + "\n")
        with pytest.raises(ProfileError, match=needle):
            load_profile(bad)


def _images(tmp_path, n):
    from PIL import Image

    folder = tmp_path / "images"
    folder.mkdir()
    for i, f in enumerate(episode_frames(n)):
        Image.fromarray(f).save(folder / f"{i}.png")
    return folder


def test_run_cli_reports_rerotated_tokens(fp32_bundle, tmp_path):
    images = _images(tmp_path, 8)
    proc = subprocess.run(
        ["memvln-edge", "run", "--bundle", str(fp32_bundle), "--images", str(images),
         "--ignore-stop", "--reuse", "approximate", "--refresh", "4"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    recs = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(recs) == 8 and all("tokens_rerotated" in r for r in recs)
    assert recs[4]["tokens_rerotated"] == 0 and sum(r["tokens_rerotated"] for r in recs) > 0


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--refresh", "-1", "--reuse", "approximate"], "--refresh -1"),
        (["--refresh", "4"], "--reuse approximate"),
        (["--no-reuse", "--reuse", "approximate"], "--no-reuse"),
        (["--reuse", "fuzzy"], "fuzzy"),
    ],
)
def test_bad_reuse_flags_are_one_line_and_exit_2(fp32_bundle, tmp_path, args, needle):
    images = _images(tmp_path, 1)
    proc = subprocess.run(
        ["memvln-edge", "run", "--bundle", str(fp32_bundle), "--images", str(images), *args],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert needle in last and "Traceback" not in proc.stderr and proc.stdout == ""


def test_profiler_entry_builds_the_approximate_policy(fp32_bundle):
    """`memvln-edge eval/profile --reuse approximate --refresh 2`: the bundle entry's policy
    and the identity its resumable results are keyed on."""
    from memvln_edge.evaluation.models import bundle_entry
    from memvln_edge.policy_spec import ReuseConfig
    from memvln_edge.profiles import load_profile

    profile = ReuseConfig(mode="approximate", refresh=2).over(load_profile("cpu"))
    entry, _ = bundle_entry(str(fp32_bundle), "b", profile)
    policy = entry.factory()
    assert (policy.reuse_mode, policy.refresh) == ("approximate", 2)
    assert entry.identity["reuse"] == {"mode": "approximate", "refresh": 2}
    exact, _ = bundle_entry(str(fp32_bundle), "b", load_profile("cpu"))
    assert "reuse" not in exact.identity and exact.factory().reuse_mode == "exact"


def test_bench_reuse_interleaves_the_models_on_the_same_frames():
    """Each model steps once per timed frame, in a rotating order, after the same fill; the
    reference's fill only pushes frames. Stats are those of the timed steps."""
    from memvln_edge.policy import StepOutput
    from tools import bench_reuse

    order = []

    class Fake:
        def __init__(self, name, ms):
            self.name, self.ms, self.pushed, self.seen = name, ms, [], []
            self.memory = type(
                "M", (), {"push": lambda _, f: self.pushed.append(int(f[0, 0, 0]))}
            )()

        def reset(self, instruction):
            self.seen.clear()

        def step(self, frame):
            order.append(self.name)
            self.seen.append(int(frame[0, 0, 0]))
            return StepOutput(0, np.zeros(10, np.float32), {"total": self.ms}, 5, 7)

    stream = [np.full((2, 2, 3), i, np.uint8) for i in range(7)]
    models = {n: Fake(n, ms) for n, ms in (("reference-fp32", 40.0), ("a", 10.0), ("b", 20.0))}
    rows = bench_reuse.interleaved(models, stream, fill=3)
    assert models["reference-fp32"].pushed == [0, 1, 2] and models["reference-fp32"].seen == [
        3,
        4,
        5,
        6,
    ]
    assert models["a"].seen == models["b"].seen == list(range(7))
    timed = order[6:]  # after a's and b's three fill steps
    assert [timed[3 * i] for i in range(4)] == ["reference-fp32", "a", "b", "reference-fp32"]
    assert all(len(r) == 4 for r in rows.values())
    s = bench_reuse.stats(rows["b"])
    assert s["steps_per_s"] == 50.0 and s["tokens_recomputed"] == 5 and s["tokens_reused"] == 7

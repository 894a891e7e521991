"""The MiniWorld trainer end to end (--quick) and the shipped trained policy.

The shipped checkpoint's digest must equal the one docs/training.md reports, and on fixed
held-out hallway episodes the policy must beat a seeded random policy.
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")
if importlib.util.find_spec("miniworld") is None:  # not imported: pyglet must go headless first
    pytest.skip("MiniWorld is not installed (the `sim` extra)", allow_module_level=True)

from memvln_edge.checkpoint import load_checkpoint  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "memvln_edge" / "data" / "miniworld-policy"
DOC = ROOT / "docs" / "training.md"
MAX_BYTES = 20 * 1024 * 1024
HELD_OUT_HALLWAY = list(range(10))


def _quick_train(out: Path, *extra: str) -> subprocess.CompletedProcess:
    """python -m tools.train_miniworld --quick --threads 1 [extra]; asserts it exits 0."""
    cmd = [sys.executable, "-m", "tools.train_miniworld", "--out", str(out)]
    proc = subprocess.run(
        [*cmd, "--quick", "--threads", "1", *extra],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc


def test_quick_training_runs_end_to_end(tmp_path):
    out = tmp_path / "run"
    proc = _quick_train(out, "--rooms-twins")
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["steps"] == 2
    assert summary["host"]["cpu"]  # the machine the training time was measured on
    assert math.isfinite(summary["final_loss"]) and summary["final_loss"] > 0
    events = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    kinds = {e["event"] for e in events}
    assert {"config", "collect", "round", "val", "done"} <= kinds
    assert all(math.isfinite(e["loss"]) for e in events if e["event"] == "round")
    ckpt = load_checkpoint(out / "checkpoint")
    assert ckpt.digest() == summary["digest"]
    assert len(ckpt.action_token_ids) == 10
    # Only what the trainer wrote: no temp dirs left behind by the atomic write.
    assert sorted(p.name for p in out.iterdir()) == [
        "checkpoint",
        "summary.json",
        "train_log.jsonl",
    ]


def test_fine_tuning_starts_from_a_checkpoint_and_validates_it_first(tmp_path):
    out = tmp_path / "ft"
    _quick_train(
        out,
        *("--init", str(SHIPPED), "--families", "rooms", "--seed-start", "2000"),
        *("--patch-embed", "linear", "--vision-attention", "batched"),
    )
    events = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    vals = [e for e in events if e["event"] == "val"]
    assert vals[0]["round"] == "init" and vals[0]["step"] == 0
    collected = [e for e in events if e["event"] == "collect"]
    assert collected and all(e["new_samples"] > 0 for e in collected)
    config = next(e for e in events if e["event"] == "config")
    assert config["families"] == ["rooms"] and config["seed_start"] == 2000
    assert config["patch_embed"] == "linear"
    assert config["vision_attention"] == "batched"


def test_linear_patch_embed_is_the_conv_as_a_gemm():
    import torch

    from memvln_edge.reference import ReferencePolicy
    from tools import train_miniworld as trainer

    model = ReferencePolicy(SHIPPED, dtype="fp32", device="cpu").model
    embed = model.model.visual.patch_embed
    x = torch.randn(40, embed.proj.weight[0].numel(), generator=torch.Generator().manual_seed(0))
    conv = embed(x)
    conv.sum().backward()
    conv_grad = embed.proj.weight.grad.clone()
    embed.proj.weight.grad = None
    trainer.linear_patch_embed(model)
    linear = embed(x)
    linear.sum().backward()
    assert linear.shape == conv.shape
    scale = conv.abs().max()
    assert (linear - conv).abs().max() <= 1e-5 * scale  # same function, other rounding
    assert torch.allclose(embed.proj.weight.grad, conv_grad, rtol=1e-4, atol=1e-5)
    assert embed.proj.weight.shape == conv_grad.shape  # the checkpoint format is unchanged


def test_batched_vision_attention_is_the_per_image_loop_in_one_call(monkeypatch):
    import numpy as np
    import torch

    from memvln_edge.preprocess import preprocess_frame
    from memvln_edge.reference import ReferencePolicy
    from tools import train_miniworld as trainer

    policy = ReferencePolicy(SHIPPED, dtype="fp32", device="cpu")
    model, visual = policy.model, policy.model.model.visual
    rng = np.random.default_rng(0)
    sizes = (96, 32, 64, 96, 32, 64, 32, 96)  # interleaved, as a batch's frames are
    patches, grids = [], []
    for res in sizes:
        frame = rng.integers(0, 256, (96, 96, 3), dtype=np.uint8)
        p, grid = preprocess_frame(frame, res, policy.ckpt.vision)
        patches.append(p)
        grids.append(grid)
    x = torch.from_numpy(np.concatenate(patches))
    thw = torch.tensor(grids)
    sdpa = torch.nn.functional.scaled_dot_product_attention
    calls = []

    def counting_sdpa(*args, **kwargs):
        calls.append(args[0].shape[0])
        return sdpa(*args, **kwargs)

    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention", counting_sdpa)

    def run():
        calls.clear()
        model.zero_grad(set_to_none=True)
        embeds = visual(x, grid_thw=thw).pooler_output  # merged tokens of all images
        (embeds * torch.linspace(-1, 1, embeds.numel()).reshape(embeds.shape)).sum().backward()
        grads = {n: p.grad.clone() for n, p in visual.named_parameters() if p.grad is not None}
        return embeds.detach(), grads, list(calls)

    loop, loop_grads, loop_calls = run()
    trainer.batched_vision_attention(model)
    batched, batched_grads, batched_calls = run()
    depth = len(visual.blocks)
    assert loop_calls == [1] * len(sizes) * depth  # transformers: one call per image
    assert sorted(batched_calls) == sorted([3, 2, 3] * depth)  # one per size: 3x96, 2x64, 3x32
    assert loop.shape == batched.shape == (3 * 9 + 2 * 4 + 3 * 1, loop.shape[1])
    scale = loop.abs().max()
    assert (batched - loop).abs().max() <= 1e-5 * scale  # same function, maybe other rounding
    assert loop_grads.keys() == batched_grads.keys() and len(loop_grads) > 10
    for name, g in loop_grads.items():
        assert torch.allclose(batched_grads[name], g, rtol=1e-4, atol=1e-6), name


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--init", "/nonexistent"], "--init"),
        (["--families", "hallway,lava"], "--families"),
        (["--seed-start", "50"], "--seed-start"),
        (["--dagger-rounds", "100"], "validation seeds"),
        (["--rooms-factor", "0"], "--rooms-factor"),
        (["--rooms-factor", "nan"], "--rooms-factor"),
        (["--rooms-factor", "5", "--episodes", "900"], "validation seeds"),
    ],
)
def test_bad_trainer_input_is_one_line_and_writes_nothing(tmp_path, args, needle):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "tools.train_miniworld", "--out", str(out), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 2, proc.stderr[-2000:]
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("error: ") and needle in line
    assert not out.exists()


def test_rooms_twins_are_added_after_each_scene():
    from memvln_edge.sim import make_episodes
    from tools import train_miniworld as trainer

    eps = make_episodes("rooms", range(1000, 1020))
    out = trainer.with_twins(eps)
    assert [e for e in out if e in eps] == eps and len(out) > len(eps)
    for e in out:
        if e not in eps:
            origin = next(o for o in eps if o.seed == e.seed)
            assert e.start == origin.start and e.scene.target != origin.scene.target


def test_training_plan_keeps_held_out_seeds_out():
    from tools import train_miniworld as trainer

    plan = trainer.episode_plan(trainer.TrainConfig())
    for ranges in plan.values():
        for rg in ranges.values():
            assert not set(rg) & set(range(100))


def test_rooms_factor_scales_only_the_rooms_episodes():
    from tools import train_miniworld as trainer

    cfg = trainer.TrainConfig(episodes=150, dagger_rounds=2, dagger_episodes=60, rooms_factor=2.5)
    plan = trainer.episode_plan(cfg)
    assert [len(plan["hallway"][k]) for k in ("expert", "dagger1", "dagger2")] == [150, 60, 60]
    assert [len(plan["rooms"][k]) for k in ("expert", "dagger1", "dagger2")] == [375, 150, 150]
    # Contiguous and disjoint within the family: round k starts where round k-1 ended.
    rooms = [plan["rooms"][k] for k in ("expert", "dagger1", "dagger2")]
    assert all(a.stop == b.start for a, b in itertools.pairwise(rooms))


def test_shipped_checkpoint_loads_and_matches_documented_digest():
    ckpt = load_checkpoint(SHIPPED)
    size = sum(f.stat().st_size for f in SHIPPED.rglob("*") if f.is_file())
    assert size <= MAX_BYTES, f"shipped checkpoint is {size} bytes"
    assert ckpt.config["model_type"] == "qwen3_vl"
    assert len(ckpt.action_token_ids) == 10
    match = re.search(r"digest[^\n]*?`([0-9a-f]{64})`", DOC.read_text(encoding="utf-8"))
    assert match, "docs/training.md does not state the checkpoint digest"
    assert ckpt.digest() == match.group(1)


def test_shipped_policy_beats_random_on_held_out_hallway():
    import torch

    torch.set_num_threads(1)
    from tools import eval_policy as evaluator

    trained = evaluator.evaluate(SHIPPED, "hallway", HELD_OUT_HALLWAY, "trained", max_steps=100)
    random_ = evaluator.evaluate(None, "hallway", HELD_OUT_HALLWAY, "random", max_steps=100, seed=0)
    assert trained["sr"] > random_["sr"], (trained, random_)

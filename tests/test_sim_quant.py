"""tools/sim_quant.py (the fake-quant simulation that ranks int8 recipes at full depth): its
config grammar and its arithmetic's direction on the tiny checkpoint."""

from __future__ import annotations

import json

import pytest

from tools import sim_quant


def test_configs_parse_and_bad_ones_are_refused(capsys):
    assert sim_quant.parse_config("w7a8/fp") == (("channel", 7, 8, False, None), None)
    assert sim_quant.parse_config("w8a0/b8+C") == (
        ("channel", 8, 0, False, None),
        ("block", 8, 8, False, "calibrated"),
    )
    for bad in ("w7a8", "w9a8/fp", "x/fp"):
        with pytest.raises(ValueError):
            sim_quant.parse_config(bad)
    assert sim_quant.main(["unused", "--config", "w7a8"]) == 2
    assert "expected TEXT/VISION" in capsys.readouterr().err


def test_coarser_rounding_costs_sqnr_and_float_costs_nothing(tiny_ckpt, capsys):
    code = sim_quant.main(
        [str(tiny_ckpt), "--steps", "1", "--config", "fp/fp", "--config", "w8a8/w8a8",
         "--config", "w3a3/w3a3", "--config", "w8a8/w8a8+c", "--config", "w3a0/w3a0",
         "--config", "w3a0+g/w3a0+g"]
    )  # fmt: skip
    assert code == 0
    rows = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["configs"]
    assert rows["fp/fp"]["logits_db"] == float("inf")
    assert rows["w8a8/w8a8"]["logits_db"] > rows["w3a3/w3a3"]["logits_db"] + 10
    assert rows["w8a8/w8a8+c"]["vision_db"] > rows["w8a8/w8a8"]["vision_db"]
    # GPTQ's rounding through main (calibration Grams, shared inputs): above nearest's at 3 bits
    assert rows["w3a0+g/w3a0+g"]["vision_db"] > rows["w3a0/w3a0"]["vision_db"] + 1


def test_scoped_sides_pick_the_most_specific_spec():
    text, vision = sim_quant.parse_config("w8a8,mlp=b4z,L0.mlp=w8a8,L3=fp/w8a8")
    assert vision == ("channel", 8, 8, False, None)
    assert sim_quant.side_for(text, 5, "attn") == ("channel", 8, 8, False, None)
    assert sim_quant.side_for(text, 5, "mlp") == ("zblock", 4, 8, False, None)
    assert sim_quant.side_for(text, 0, "mlp") == ("channel", 8, 8, False, None)
    assert sim_quant.side_for(text, 3, "mlp") is None  # the layer's fp beats the group's b4z
    assert sim_quant.side_for(sim_quant.parse_side("mlp=b4"), 1, "attn") is None  # bare: fp
    for bad in ("w8a8,mlp=b4,mlp=b8/fp", "w8a8,head=b4/fp", "b9/fp"):
        with pytest.raises(ValueError):
            sim_quant.parse_config(bad)


def test_block_rounding_matches_onnxruntimes_int4_grids():
    import torch

    w = torch.linspace(-1.0, 0.5, 64).reshape(1, 64)
    sym = sim_quant.block_weights(w, 4, zero_point=False).reshape(2, 32)
    for block, src in zip(sym, w.reshape(2, 32), strict=True):
        peak = src[src.abs().argmax()]
        levels = torch.round(block / (peak / -8))
        assert levels.min() >= -8 and levels.max() <= 7
        assert torch.isclose(block[src.abs().argmax()], peak)  # the peak is exact, on -8
    asym = sim_quant.block_weights(w, 4, zero_point=True)
    assert (asym - w).abs().max() <= (w.max() - w.min()) / 15  # within a step of the 16 levels
    assert (asym - w).abs().max() < (sym.reshape(1, 64) - w).abs().max()


def _correlated(seed: int, k: int, n: int, calibration: int, held_out: int):
    """Weights [n, k] and two draws of inputs with mixed channels and a shared direction."""
    import torch

    g = torch.Generator().manual_seed(seed)
    mix = torch.randn(k, k, generator=g) * 0.2 + torch.eye(k)
    shared = torch.randn(k, generator=g) * 3.0
    w = torch.randn(n, k, generator=g) * 0.02
    cal = torch.randn(calibration, k, generator=g) @ mix + shared
    test = torch.randn(held_out, k, generator=g) @ mix + shared
    return w, cal, test


def test_gptq_rounding_beats_nearest_on_correlated_inputs():
    """+g: on inputs with a shared direction (as a frame's tokens have), GPTQ's rounding leaves
    a fraction of round-to-nearest's output error, on other inputs from the same distribution."""
    import torch

    w, cal, test = _correlated(seed=0, k=256, n=64, calibration=2048, held_out=512)
    q = sim_quant.gptq_weights(w, cal.T @ cal, bits=7)
    scale = w.abs().amax(1, keepdim=True) / 63
    assert torch.all(torch.abs(torch.round(q / scale) * scale - q) < 1e-4 * scale)  # on the grid
    assert torch.all(torch.round(q / scale).abs() <= 63)
    rtn = torch.clamp(torch.round(w / scale), -63, 63) * scale
    err_gptq = ((test @ (w - q).T) ** 2).sum()
    err_rtn = ((test @ (w - rtn).T) ** 2).sum()
    assert err_gptq < 0.5 * err_rtn
    assert sim_quant.parse_config("w7a8+g/fp")[0] == ("gptq", 7, 8, False, None)
    with pytest.raises(ValueError, match="expected W of 2..8"):
        sim_quant.parse_config("w0a8+g/fp")


def test_grouped_gptq_keeps_each_block_on_sixteen_levels_and_beats_nearest():
    """+g on bW / bWz: every block of 32 along K stays on one 4-bit grid (at most 16 values per
    row and block), and the output error on held-out inputs is below block_weights' rounding."""
    import torch

    w, cal, test = _correlated(seed=1, k=128, n=32, calibration=1024, held_out=256)
    k, n = w.shape[1], w.shape[0]
    for zero_point, group in ((False, "sym"), (True, "zp")):
        q = sim_quant.gptq_weights(w, cal.T @ cal, bits=4, group=group)
        blocks = q.reshape(n, k // 32, 32)
        levels = max(len(torch.unique(blocks[r, b])) for r in range(n) for b in range(k // 32))
        assert levels <= 16
        rtn = sim_quant.block_weights(w, 4, zero_point)
        err_gptq = ((test @ (w - q).T) ** 2).sum()
        err_rtn = ((test @ (w - rtn).T) ** 2).sum()
        assert err_gptq < 0.7 * err_rtn, (group, float(err_gptq / err_rtn))
    assert sim_quant.parse_config("w8a8,mlp=b4z+g/fp")[0][(None, "mlp")][0] == "gptq_zblock"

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
         "--config", "w3a3/w3a3", "--config", "w8a8/w8a8+c"]
    )  # fmt: skip
    assert code == 0
    rows = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["configs"]
    assert rows["fp/fp"]["logits_db"] == float("inf")
    assert rows["w8a8/w8a8"]["logits_db"] > rows["w3a3/w3a3"]["logits_db"] + 10
    assert rows["w8a8/w8a8+c"]["vision_db"] > rows["w8a8/w8a8"]["vision_db"]

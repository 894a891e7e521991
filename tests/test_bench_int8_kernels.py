"""tools/bench_int8_kernels.py: every format runs or says why, and its SQNR ranks the formats."""

from __future__ import annotations

import json

from tools import bench_int8_kernels


def test_each_format_is_timed_and_scored(capsys):
    assert bench_int8_kernels.main(["--m", "32", "--k", "128", "--n", "256", "--repeats", "1"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rows = out["formats"]
    assert {"fp32", "dynamic_int8", "token_w8", "token_w7", "nbits4_b32_acc4"} <= set(rows)
    assert {"token_w8_split", "token_w8_pairs"} <= set(rows)
    assert set(rows) | set(out["unavailable"]) >= {"bf16"}
    assert rows["fp32"]["sqnr_db"] > 100
    # per-token int8: 8-bit weights a bit over 4 dB above 7-bit (one bit is 6 dB on the weights
    # alone; the activations' rounding is shared), both far above 4-bit blocks
    assert rows["token_w8"]["sqnr_db"] > rows["token_w7"]["sqnr_db"] + 2
    assert rows["token_w7"]["sqnr_db"] > rows["nbits4_b32_acc4"]["sqnr_db"] + 10
    # the split halves are exact without the exact-u8s8 entry (|w/2| <= 64 cannot saturate the
    # pair sums): the same SQNR as the 8-bit weights; the pair bound costs more than a bit
    assert abs(rows["token_w8_split"]["sqnr_db"] - rows["token_w8"]["sqnr_db"]) < 0.2
    assert rows["token_w8_pairs"]["sqnr_db"] < rows["token_w7"]["sqnr_db"]
    assert isinstance(out["exact_u8s8_entry"], bool)

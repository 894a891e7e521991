"""tools/bench_peers.py: its command-line checks and its ratio arithmetic (no peer installed)."""

from __future__ import annotations

import pytest

from tools import bench_peers


@pytest.fixture(scope="module")
def bench():
    return bench_peers


def test_bad_command_line_is_one_line_exit_2(bench, tmp_path, capsys):
    (tmp_path / "config.json").write_text("{}")
    argv = ["--ckpt", str(tmp_path), "--bundle", "int9=x", "--peers", "openvino,vllm"]
    assert bench.main([*argv, "--sides", "500", "--rounds", "0", "--fidelity-steps", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("error: ")
    for phrase in ("'vllm'", "role 'int9'", "--peers-python", "--sides 500", "--rounds must"):
        assert phrase in err


def test_missing_bundle_manifest_named(bench, tmp_path):
    (tmp_path / "config.json").write_text("{}")
    problems = bench.check_args(
        bench.parse_args(["--ckpt", str(tmp_path), "--bundle", f"int4={tmp_path}", "--peers", ""])
    )
    assert problems == [f"bundle int4: {tmp_path} not a bundle (no manifest.json)"]


def test_ratios_are_per_round_and_matched(bench):
    res = {
        "ours int8": {"prefill_tps": [100.0, 200.0], "vision_128_ms": [10.0, 30.0]},
        "ours int4": {"prefill_tps": [50.0, 50.0]},
        "ort-genai int8": {"prefill_tps": [50.0, 300.0]},
        "ort-genai int4": {"prefill_tps": [100.0, 25.0]},
        "openvino vision int8": {"vision_128_ms": [20.0, 10.0]},
    }
    out = bench.ratio_table(res, {"int8": "int8", "int4": "int4"}, [128])
    assert out["ort-genai int8/ours int8 prefill_tps"]["rounds"] == [0.5, 1.5]
    assert out["ort-genai int4/ours int4 prefill_tps"]["median"] == pytest.approx(1.25)
    # vision: images/s ratio, so ours' ms over the peer's ms
    assert out["openvino vision int8/ours int8 vision_128"]["rounds"] == [0.5, 3.0]
    assert not any("llama.cpp" in k for k in out)

"""tools/bench_peers.py: its command-line checks and its ratio arithmetic (no peer installed)."""

from __future__ import annotations

import json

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
    res["ours int4.pure"] = {"prefill_tps": [100.0, 100.0]}  # a variant: int4's peers too
    out = bench.ratio_table(res, {"int8": "int8", "int4": "int4", "int4.pure": "int4.pure"}, [128])
    assert out["ort-genai int4/ours int4.pure prefill_tps"]["rounds"] == [1.0, 0.25]
    assert out["ort-genai int8/ours int8 prefill_tps"]["rounds"] == [0.5, 1.5]
    assert out["ort-genai int4/ours int4 prefill_tps"]["median"] == pytest.approx(1.25)
    # vision: images/s ratio, so ours' ms over the peer's ms
    assert out["openvino vision int8/ours int8 vision_128"]["rounds"] == [0.5, 3.0]
    assert not any("llama.cpp" in k for k in out)


def test_step_ratios_compare_each_peer_with_both_reuse_modes(bench):
    res = {
        "ours int4 exact": {"step_decoder_ms": [100.0, 120.0], "step_ms": [200.0, 240.0]},
        "ours int4 approximate": {"step_decoder_ms": [20.0, 30.0]},
        "llama.cpp Q4_0": {"step_decoder_ms": [50.0, 60.0], "step_ms": [400.0, 480.0]},
    }
    out = bench.ratio_table(res, {"int4": "int4"}, [])
    # a rate ratio: ours' ms over the peer's (above 1, the peer is faster)
    assert out["llama.cpp Q4_0/ours int4 exact step_decoder_ms"]["rounds"] == [2.0, 2.0]
    assert out["llama.cpp Q4_0/ours int4 approximate step_decoder_ms"]["rounds"] == [0.4, 0.5]
    assert out["llama.cpp Q4_0/ours int4 exact step_ms"]["rounds"] == [0.5, 0.5]
    assert "llama.cpp Q4_0/ours int4 approximate step_ms" not in out  # ours' not measured


def test_episode_steps_count_prefix_tokens_and_vision_frames(bench, fp32_bundle):
    """Ours on a panning stream: the steady exact step's (P, N) and the frames each step
    encodes at each side (the work a peer with a prefix cache is timed on)."""
    from memvln_edge.bundle import Bundle
    from tools.common import panning_frames

    pyramid = Bundle.open(fp32_bundle).spec.pyramid
    fill = sum(pyramid.counts)
    frames = panning_frames(fill + 3)
    exact = bench.OursEpisode(fp32_bundle, "exact", frames, fill)
    approx = bench.OursEpisode(fp32_bundle, "approximate", frames, fill)
    rows, arows = exact.steps(3), approx.steps(3)
    past, new, encodes = bench.steady_step(rows)
    assert past > 0 and new > 0 and all(r["reused"] > 0 for r in rows)
    # the newest frame at the finest side every step; every side a pyramid tier's
    assert encodes[max(pyramid.resolutions)] == 1.0
    assert set(encodes) <= set(pyramid.resolutions)
    # approximate reuse keeps moved frames too (its refresh steps are exact), same vision work
    assert sum(a["recomputed"] for a in arows) < sum(e["recomputed"] for e in rows)
    assert [a["encodes"] for a in arows] == [e["encodes"] for e in rows]
    assert all(r["decoder_ms"] > 0 and r["total_ms"] >= r["decoder_ms"] for r in rows)


def test_size_makes_its_own_checkpoint_so_ckpt_and_bundle_are_refused(bench):
    both = bench.check_args(bench.parse_args(["--size", "4b", "--ckpt", "x", "--peers", ""]))
    assert both == ["--size makes its own checkpoint and bundles; leave out --ckpt and --bundle"]
    bad = bench.check_args(bench.parse_args(["--size", "4b", "--layers", "4", "--peers", ""]))
    assert bad == ["--layers '4': expected TEXT,VISION positive integers"]
    assert bench.check_args(bench.parse_args(["--size", "2b", "--peers", ""])) == []


def test_openvino_precision_flag_checked_and_its_rows_matched(bench, tmp_path):
    (tmp_path / "config.json").write_text("{}")
    argv = ["--ckpt", str(tmp_path), "--bundle", "int4=x", "--peers", ""]
    problems = bench.check_args(bench.parse_args([*argv, "--openvino-precision", "f32,f16"]))
    assert "--openvino-precision 'f16': expected some of default, f32, bf16" in problems
    problems = bench.check_args(bench.parse_args([*argv, "--openvino-precision", "f32,f32"]))
    assert "--openvino-precision 'f32,f32': expected distinct values" in problems
    # an `openvino int4 f32` row is compared with ours int4 like the default row
    res = {
        "ours int4": {"prefill_tps": [100.0, 100.0]},
        "openvino int4": {"prefill_tps": [110.0, 90.0]},
        "openvino int4 f32": {"prefill_tps": [50.0, 60.0]},
    }
    out = bench.ratio_table(res, {"int4": "int4"}, [])
    assert out["openvino int4 f32/ours int4 prefill_tps"]["rounds"] == [0.5, 0.6]
    assert out["openvino int4/ours int4 prefill_tps"]["median"] == pytest.approx(1.0)
    assert bench.ov_suffix("default") == "" and bench.ov_suffix("f32") == " f32"


def test_a_worker_times_its_peer_once(bench, tmp_path, monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(bench, "_genai_text", lambda *a: calls.append(a) or [1.0, 2.0])
    monkeypatch.setattr(bench, "_ov_text", lambda *a: calls.append(a) or ([3.0], "bf16"))
    for peer in ("ort-genai", "openvino"):
        argv = ["--worker", peer, "--model", str(tmp_path), "--metric", "prefill"]
        assert bench.main(argv) == 0
    assert len(calls) == 2
    replies = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert replies[0]["ms"] == [1.0, 2.0] and "inference_precision" not in replies[0]
    assert replies[1] == {
        "peer": "openvino",
        "metric": "prefill",
        "ms": [3.0],
        "inference_precision": "bf16",
    }

"""The ONNX runtime on a tiny fp32 bundle: parity with the reference, real reuse, bounded memory."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from memvln_edge.memory import select_frames
from memvln_edge.policy import PolicyFault
from memvln_edge.runtime.onnx_policy import OnnxPolicy
from tools import speedbound

ROOT = Path(__file__).resolve().parents[1]
# Relative to the largest |logit| of the reference at that step: the fp32 export tolerance.
LOGIT_RTOL = 1e-4


@pytest.fixture(scope="module")
def reference(tiny_ckpt):
    from memvln_edge.reference import ReferencePolicy

    return ReferencePolicy(tiny_ckpt, dtype="fp32", device="cpu")


def episode_frames(n, seed=7):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (72, 96, 3), dtype=np.uint8) for _ in range(n)]


def run(policy, frames, instruction="walk past the blue ball and stop at the red box"):
    policy.reset(instruction)
    return [policy.step(f) for f in frames]


def run_cli(*args):
    """`memvln-edge run ARGS` in a subprocess, its output captured."""
    return subprocess.run(
        ["memvln-edge", "run", *args], capture_output=True, text=True, timeout=120
    )


def assert_close_logits(a, b):
    scale = max(float(np.abs(b).max()), 1e-6)
    assert float(np.abs(a - b).max()) / scale <= LOGIT_RTOL


def test_parity_with_reference_and_with_itself_without_reuse(fp32_bundle, reference):
    frames = episode_frames(14)  # enough to fill 2/2/4 and move frames across tiers
    ref = run(reference, frames)
    fast = run(OnnxPolicy(fp32_bundle, reuse=True), frames)
    slow = run(OnnxPolicy(fp32_bundle, reuse=False), frames)
    for r, f, s in zip(ref, fast, slow, strict=True):
        assert f.action_id == r.action_id == s.action_id
        assert_close_logits(f.logits, r.logits)
        assert_close_logits(s.logits, r.logits)
    assert sum(f.tokens_reused for f in fast) > 0 and all(s.tokens_reused == 0 for s in slow)


def test_one_vision_graph_runs_a_pyramid_it_was_not_exported_with(fp32_bundle, tiny_ckpt):
    """The vision graph's position tables are inputs, so a profile's pyramid (other sides than
    the checkpoint's 96/64/32, one of them larger) runs on the same bundle and still matches
    transformers at that pyramid; one vision session serves every tier."""
    from memvln_edge.reference import ReferencePolicy
    from memvln_edge.spec import PyramidConfig

    pyramid = PyramidConfig(counts=(1, 2, 3), resolutions=(128, 64, 32))
    policy = OnnxPolicy(fp32_bundle, reuse=True, pyramid=pyramid)
    assert sorted(policy.vision_tables) == [32, 64, 128]
    frames = episode_frames(8)
    ref = run(ReferencePolicy(tiny_ckpt, dtype="fp32", device="cpu", pyramid=pyramid), frames)
    steps = run(policy, frames)
    for r, f in zip(ref, steps, strict=True):
        assert f.action_id == r.action_id
        assert_close_logits(f.logits, r.logits)
    # A fork with that pyramid (a server robot asking for its own) shares the loaded sessions
    # and computes the same steps.
    base = OnnxPolicy(fp32_bundle, reuse=True)
    fork = base.fork(pyramid)
    assert fork.vision is base.vision and fork.runner is base.runner
    assert fork.pyramid == policy.pyramid and base.pyramid != policy.pyramid
    for a, b in zip(steps, run(fork, frames), strict=True):
        np.testing.assert_array_equal(a.logits, b.logits)


@pytest.mark.parametrize("chunk", [1, 7, 40])
def test_chunked_prefill_is_exact_and_runs_the_decoder_per_chunk(fp32_bundle, reference, chunk):
    frames = episode_frames(10)
    ref = run(reference, frames)
    whole = OnnxPolicy(fp32_bundle, reuse=True)
    chunked = OnnxPolicy(fp32_bundle, reuse=True, decoder_chunk=chunk)
    a, b = run(whole, frames), run(chunked, frames)
    for r, x, y in zip(ref, a, b, strict=True):
        assert y.action_id == x.action_id == r.action_id
        assert y.tokens_recomputed == x.tokens_recomputed
        np.testing.assert_allclose(y.logits, x.logits, rtol=1e-5, atol=1e-6)
        assert_close_logits(y.logits, r.logits)
    # Equal chunks of at most `chunk` tokens: ceil(recomputed / chunk) runs per decision.
    assert chunked.counters.decoder_calls == whole.counters.decoder_calls == len(frames)
    assert chunked.counters.decoder_runs == sum(-(-x.tokens_recomputed // chunk) for x in a)
    assert whole.counters.decoder_runs == len(frames)


def test_io_binding_path_gives_the_same_logits(fp32_bundle):
    frames = episode_frames(5)
    plain = run(OnnxPolicy(fp32_bundle, io_binding=False), frames)
    bound = run(OnnxPolicy(fp32_bundle, io_binding=True), frames)
    for a, b in zip(plain, bound, strict=True):
        np.testing.assert_allclose(a.logits, b.logits, rtol=1e-6, atol=1e-7)


def test_vision_runs_once_per_frame_and_resolution(fp32_bundle):
    policy = OnnxPolicy(fp32_bundle, reuse=True)
    n = 20
    run(policy, episode_frames(n))
    pyramid = policy.pyramid
    distinct = {(s.frame, s.resolution) for t in range(1, n + 1) for s in select_frames(t, pyramid)}
    assert policy.counters.vision_frames == len(distinct)
    assert policy.counters.vision_calls <= 3 * n  # at most one batched run per tier per step
    noreuse = OnnxPolicy(fp32_bundle, reuse=False)
    run(noreuse, episode_frames(n))
    assert noreuse.counters.vision_frames == sum(
        len(select_frames(t, pyramid)) for t in range(1, n + 1)
    )
    assert policy.counters.vision_frames < noreuse.counters.vision_frames / 2


def test_decoder_runs_only_after_the_unchanged_prefix(fp32_bundle):
    policy = OnnxPolicy(fp32_bundle, reuse=True)
    frames = episode_frames(12)
    policy.reset("go to the red box")
    prev = None
    head = len(policy._prompt.head_ids)
    recomputed = 0
    for t, f in enumerate(frames):
        out = policy.step(f)
        recomputed += out.tokens_recomputed
        seq = policy.assembler.assemble(policy._prompt, select_frames(t + 1, policy.pyramid))
        expected = 0 if prev is None else min(seq.common_prefix(prev), len(seq) - 1)
        assert out.tokens_reused == expected and out.tokens_recomputed == len(seq) - expected
        if t > 0:
            assert out.tokens_reused >= head and out.tokens_recomputed < len(seq)
        prev = seq
    assert policy.counters.decoder_calls == len(frames)
    assert policy.counters.decoder_tokens == recomputed


def test_instruction_is_embedded_once_per_episode(fp32_bundle, monkeypatch):
    policy = OnnxPolicy(fp32_bundle)
    calls = []
    original = policy.assembler.encode_plain  # user text goes through here (no added tokens)

    def counted(text):
        calls.append(text)
        return original(text)

    monkeypatch.setattr(policy.assembler, "encode_plain", counted)
    monkeypatch.setattr(policy.assembler, "_encode", lambda t: calls.append(t) or [])
    run(policy, episode_frames(6))
    assert len(calls) == 1  # the head with the instruction; the template was tokenised at load


def test_memory_is_bounded_over_1000_steps(fp32_bundle):
    policy = OnnxPolicy(fp32_bundle, reuse=True)
    policy.reset("go")
    rng = np.random.default_rng(0)
    limit = sum(policy.pyramid.counts)
    base = rng.integers(0, 256, (64, 64, 3), dtype=np.uint8)
    for t in range(1000):
        policy.step(np.roll(base, t, axis=0))
        assert len(policy.memory) <= limit
        cached = sum(len(policy.memory[i].embeds) for i in policy.memory.kept)
        assert cached <= 3 * limit
    kv_len = policy._kv[0][0].shape[2]
    assert kv_len == len(policy._prev)  # the KV holds one sequence, not the episode


class NanDecoder:
    def __init__(self, session):
        self.session = session

    def run(self, names, feeds):
        out = self.session.run(names, feeds)
        out[0] = np.full_like(out[0], np.nan)
        return out

    def __getattr__(self, name):
        return getattr(self.session, name)


@pytest.mark.parametrize("kv_in_place", [False, True])
def test_nan_logits_are_a_policy_fault(fp32_bundle, kv_in_place):
    policy = OnnxPolicy(fp32_bundle, kv_in_place=kv_in_place)
    if kv_in_place:  # the arena's runs go through IO binding: poison what they return
        run_in = policy.runner._run_in

        def nan_run_in(feeds, arena):
            logits, hidden = run_in(feeds, arena)
            return np.full_like(logits, np.nan), hidden

        policy.runner._run_in = nan_run_in
    else:
        policy.runner.session = NanDecoder(policy.runner.session)
    policy.reset("go")
    with pytest.raises(PolicyFault, match="non-finite"):
        policy.step(episode_frames(1)[0])


def test_a_kv_arena_that_cannot_be_allocated_is_a_policy_fault(fp32_bundle):
    policy = OnnxPolicy(fp32_bundle, kv_in_place=True)

    def no_memory(tokens):
        raise MemoryError("cannot allocate")

    policy._arena_for = no_memory
    policy.reset("go")
    with pytest.raises(PolicyFault, match="MemoryError"):
        policy.step(episode_frames(1)[0])
    assert policy._kv is None


def test_nan_and_slow_sessions_emit_stop_first_in_the_loop(fp32_bundle):
    import io

    from memvln_edge.runtime.loop import ControlLoop, LoopConfig
    from memvln_edge.sources import ScriptedSource

    class Clock:
        t = 0.0

        def __call__(self):
            return self.t

    clock = Clock()

    class SlowDecoder(NanDecoder):
        def run(self, names, feeds):
            clock.t += 0.5  # half a second per decoder call, on the loop's clock
            return self.session.run(names, feeds)

    for wrapper, reason in ((NanDecoder, "non-finite"), (SlowDecoder, "deadline")):
        policy = OnnxPolicy(fp32_bundle, kv_in_place=False)  # the wrappers see session.run
        policy.runner.session = wrapper(policy.runner.session)
        records, log = [], io.StringIO()

        class Sink:
            def write(self, r, records=records, log=log):
                records.append((r, log.getvalue()))  # what stderr held when this was written

            def close(self):
                pass

        source = ScriptedSource(episode_frames(4))
        with source:
            ControlLoop(
                policy, source, Sink(), LoopConfig("go", deadline_ms=100), log=log, timer=clock
            ).run()
        stop, log_then = next((r, text) for r, text in records if "reason" in r)
        assert stop["action_id"] == 0 and reason in stop["reason"]
        assert "fault" not in log_then and "fault" in log.getvalue()  # STOP first, then the report


def test_generate_tokens_runs_the_autoregressive_baseline(fp32_bundle):
    policy = OnnxPolicy(fp32_bundle)
    policy.reset("go")
    assert policy.generate_tokens(episode_frames(1)[0], 1) > 0
    assert policy.generate_tokens(episode_frames(2)[1], 5) > 0


def test_run_on_a_bundle_imports_neither_torch_nor_transformers_nor_ray(fp32_bundle, tmp_path):
    from PIL import Image

    for i, f in enumerate(episode_frames(3)):
        Image.fromarray(f).save(tmp_path / f"{i:02d}.png")
    code = (
        "import sys, json\n"
        "from memvln_edge.cli import main\n"
        f"rc = main(['run', '--bundle', {str(fp32_bundle)!r}, '--images', {str(tmp_path)!r}, '--ignore-stop'])\n"
        "print(json.dumps({'rc': rc, 'torch': 'torch' in sys.modules, 'tf': 'transformers' in sys.modules, 'ray': 'ray' in sys.modules}), file=sys.stderr)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    status = json.loads(proc.stderr.strip().splitlines()[-1])
    assert status == {"rc": 0, "torch": False, "tf": False, "ray": False}, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 3 and all(json.loads(x)["action"] for x in lines)


def test_video_source_through_the_cli(fp32_bundle, tmp_path):
    import cv2

    path = tmp_path / "clip.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (96, 72))
    for f in episode_frames(5):
        writer.write(f[:, :, ::-1])
    writer.release()
    proc = run_cli(
        "--bundle", str(fp32_bundle), "--video", str(path), "--ignore-stop",
        "--instruction", "go to the red box",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    recs = [json.loads(x) for x in proc.stdout.splitlines()]
    assert [r["step"] for r in recs] == list(range(5))
    assert "summary:" in proc.stderr


def test_sim_run_writes_only_json_records_on_stdout(fp32_bundle):
    """MiniWorld's GL notes (printed with print()) must not reach stdout, which carries records."""
    import importlib.util

    if importlib.util.find_spec("miniworld") is None:  # not imported: pyglet must go headless
        pytest.skip("MiniWorld is not installed (the `sim` extra)")
    proc = run_cli("--bundle", str(fp32_bundle), "--sim", "miniworld", "--max-steps", "2")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines and all(json.loads(x)["step"] == i for i, x in enumerate(lines))


@pytest.mark.parametrize(
    "args, needle",
    [
        (["--bundle", "/nonexistent/bundle", "--images", "."], "bundle"),
        (["--bundle", "BUNDLE", "--camera", "/dev/video99"], "/dev/video99"),
        (["--bundle", "BUNDLE", "--video", "/nonexistent.mp4"], "nonexistent.mp4"),
        (["--bundle", "BUNDLE", "--images", "IMAGES", "--profile", "mars-rover"], "mars-rover"),
        (["--bundle", "BUNDLE", "--images", "IMAGES", "--sink", "udp:localhost:notaport"], "port"),
        (["--bundle", "BUNDLE", "--images", "IMAGES", "--text-action"], "--text-action"),
        (["--bundle", "BUNDLE", "--images", "IMAGES", "--max-steps", "0"], "max-steps"),
        (["--bundle", "BUNDLE", "--images", "IMAGES", "--deadline-ms", "soon"], "soon"),
        (["--bundle", "BUNDLE", "--no-such-flag"], "--no-such-flag"),
        # a --server option without --server would be silently ignored
        (["--bundle", "BUNDLE", "--images", "IMAGES", "--token-file", "t"], "--token-file is a"),
        (["--bundle", "BUNDLE", "--images", "IMAGES", "--frame-format", "png"], "--frame-format"),
    ],
)
def test_bad_arguments_are_one_line_and_exit_2(fp32_bundle, tmp_path, args, needle):
    from PIL import Image

    Image.fromarray(episode_frames(1)[0]).save(tmp_path / "0.png")
    args = [
        str(fp32_bundle) if a == "BUNDLE" else str(tmp_path) if a == "IMAGES" else a for a in args
    ]
    proc = run_cli(*args)
    assert proc.returncode == 2, proc.stderr
    err = proc.stderr.strip().splitlines()
    assert err[-1].startswith("error: ") and needle in err[-1] and "Traceback" not in proc.stderr
    assert not [line for line in err if line.startswith("usage:")]  # argparse's too: one line
    assert proc.stdout == ""


def test_tampered_bundle_is_refused(fp32_bundle, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(fp32_bundle, bad)
    emb = bad / "embed_tokens.npy"
    data = bytearray(emb.read_bytes())
    data[-1] ^= 0xFF
    emb.write_bytes(bytes(data))
    proc = subprocess.run(
        ["memvln-edge", "info", "--bundle", str(bad)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2 and "sha256" in proc.stderr and "Traceback" not in proc.stderr


def test_info_reports_what_runs_where(fp32_bundle):
    proc = subprocess.run(
        ["memvln-edge", "info", "--bundle", str(fp32_bundle), "--profile", "jetson-orin-nano-8gb"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert (
        info["providers"]["available"] and info["providers"]["chosen"][-1] == "CPUExecutionProvider"
    )
    assert (
        info["precision"] == "fp32"
        and info["visual_tokens"] > 0
        and info["memory_estimate_mb"]["total"] > 0
    )
    assert {"decoder", "lm_head"} <= set(info["graphs"])
    # One vision graph serves the profile's 384/192/96, which the checkpoint's tiers are not.
    assert sorted(info["tokens_per_frame"]) == ["192", "384", "96"]
    assert info["session"]["decoder_chunk"] == 0 and info["session"]["io_binding"] is True
    # A fused fp32 bundle on a CUDA profile: GroupQueryAttention has no float32 CUDA kernel.
    (warning,) = info["placement_warnings"]
    assert "GroupQueryAttention" in warning and "CPU provider" in warning
    plan = info["memory_plan"]
    parts = ("weights_mb", "kv_cache_mb", "activations_mb", "arena_mb", "base_mb")
    assert plan["total_mb"] == pytest.approx(sum(plan[k] for k in parts), abs=0.5)
    assert "lm_head" not in plan["weights_per_graph_mb"]  # loaded only for text actions
    # The Orin Nano's 5.5 GiB: a 2B model fits in 4-bit, an 8B one in fp16 does not.
    assert info["memory_available_mb"] == 5500
    assert info["fits"]["2b"]["int4"]["fits"] and not info["fits"]["8b"]["fp16"]["fits"]
    sizes = [info["fits"][s]["int4"]["planned_mb"] for s in ("2b", "4b", "8b")]
    assert sizes == sorted(sizes)


def test_memory_plan_counts_kv_at_the_longest_sequence_and_the_chunk():
    from memvln_edge.runtime import memplan
    from memvln_edge.spec import PyramidConfig

    s = memplan.Shapes(hidden=64, intermediate=128, layers=3, heads=4, kv_heads=2, head_dim=16,
                       vocab=500, vision_hidden=32, vision_heads=2, patch=16, merge=2)  # fmt: skip
    pyr = PyramidConfig(counts=(2, 2, 4), resolutions=(96, 64, 32))
    tokens = memplan.sequence_tokens(pyr, 16, 2)
    assert tokens == 2 * 9 + 2 * 4 + 4 * 1 + 2 * 8 + 128
    full, chunked = memplan.plan(s, {"g": 1.0}, 0, pyr), memplan.plan(s, {"g": 1.0}, 0, pyr, 16)
    assert full["kv_cache_mb"] == pytest.approx(2 * 2 * 3 * 2 * 16 * tokens * 4 / 2**20, abs=0.05)
    assert chunked["decoder_tokens_per_call"] == 16 and full["decoder_tokens_per_call"] == tokens
    assert chunked["activations_mb"] <= full["activations_mb"]


def test_run_refuses_a_bundle_whose_memory_plan_exceeds_the_profile(fp32_bundle, tmp_path):
    profile = tmp_path / "tiny-board.toml"
    profile.write_text(
        'providers = ["CPUExecutionProvider"]\nprecision = "fp32"\ndeadline_ms = 500.0\n'
        "memory_mb = 10\n"
    )
    proc = subprocess.run(
        ["memvln-edge", "run", "--bundle", str(fp32_bundle), "--profile", str(profile),
         "--images", str(tmp_path), "--instruction", "go"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    lines = proc.stderr.strip().splitlines()
    assert (
        proc.returncode == 2
        and "memory plan is" in lines[-1]
        and "memory_mb is 10 MiB" in lines[-1]
    ), lines
    assert proc.stdout == ""  # nothing ran: no record


def test_memory_check_counts_every_session_a_server_may_hold(fp32_bundle):
    """`serve --max-sessions N` plans N episodes' KV: a profile that fits one session of the
    bundle refuses a server of many, in one line naming the count."""
    import dataclasses

    from memvln_edge.bundle import Bundle
    from memvln_edge.errors import MemVLNError
    from memvln_edge.factory import check_memory
    from memvln_edge.profiles import load_profile
    from memvln_edge.runtime import memplan
    from memvln_edge.runtime.info import profile_pyramid

    b, cpu = Bundle.open(fp32_bundle, verify=False), load_profile("cpu")
    pyramid = profile_pyramid(b.spec.pyramid, cpu)
    plan = memplan.plan(memplan.bundle_shapes(b), memplan.bundle_weights_mb(b), 0.0, pyramid, 0)
    room = plan["total_mb"] + 0.5 * plan["kv_cache_mb"]  # one session fits, two do not
    profile = dataclasses.replace(cpu, memory_mb=room, decoder_chunk=0)
    check_memory(fp32_bundle, profile, sessions=1)
    with pytest.raises(MemVLNError, match="for 2 sessions") as info:
        check_memory(fp32_bundle, profile, sessions=2)
    assert len(str(info.value).splitlines()) == 1


def test_placement_warnings_follow_onnxruntime_cuda_kernels():
    from memvln_edge.runtime.info import placement_warnings

    cuda = ["CUDAExecutionProvider", "CPUExecutionProvider"]
    assert placement_warnings("int8", "fused", ["CPUExecutionProvider"]) == []
    assert placement_warnings("fp16", "fused", cuda) == []
    assert placement_warnings("int4", "eager", cuda) == []
    assert len(placement_warnings("int4", "fused", cuda)) == 1
    gqa, dyn = placement_warnings("int8", "fused", ["TensorrtExecutionProvider", *cuda])
    assert "GroupQueryAttention" in gqa and "DynamicQuantizeMatMul" in dyn
    assert "--qdq" in dyn
    # Static QDQ int8 has CUDA Q/DQ kernels: no CPU fallback; without TensorRT, no int8 math.
    qdq = {"static_int8_qdq"}
    assert placement_warnings("int8", "eager", ["TensorrtExecutionProvider", *cuda], qdq) == []
    (plain,) = placement_warnings("int8", "eager", cuda, qdq)
    assert "TensorRT" in plain and "DequantizeLinear" in plain


def test_sigterm_emits_stop_and_exits_cleanly(fp32_bundle, tmp_path):
    import signal
    import time

    import cv2

    path = tmp_path / "long.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 5, (96, 72))
    for f in episode_frames(60):  # 12 s at 5 fps, replayed in real time
        writer.write(f[:, :, ::-1])
    writer.release()
    proc = subprocess.Popen(
        [
            "memvln-edge",
            "run",
            "--bundle",
            str(fp32_bundle),
            "--video",
            str(path),
            "--realtime",
            "--ignore-stop",
            "--instruction",
            "go",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    first = proc.stdout.readline()  # blocks until the loop runs
    assert json.loads(first)["step"] == 0
    proc.send_signal(signal.SIGTERM)
    t0 = time.monotonic()
    out, err = proc.communicate(timeout=30)
    assert time.monotonic() - t0 < 10
    last = json.loads(out.strip().splitlines()[-1])
    assert last["action_id"] == 0 and "interrupted" in last["reason"]
    assert proc.returncode == 130 and "summary:" in err and "Traceback" not in err


def test_profile_decoder_chunk_reaches_the_policy(fp32_bundle, tmp_path):
    """decoder_chunk from a profile TOML: run's make_policy and the profiler's bundle entry both
    build the OnnxPolicy with it, and the profiler keys its resumable results on it."""
    from memvln_edge.evaluation.models import bundle_entry
    from memvln_edge.factory import make_policy
    from memvln_edge.policy_spec import PolicySpec
    from memvln_edge.profiles import load_profile

    path = tmp_path / "chunked.toml"
    path.write_text(
        'providers = ["CPUExecutionProvider"]\nprecision = "fp32"\ndeadline_ms = 500\n'
        "decoder_chunk = 16\n"
    )
    profile = load_profile(path)
    policy = make_policy(PolicySpec(bundle=str(fp32_bundle)), profile)
    assert policy.decoder_chunk == 16 and policy.name.endswith("-chunk16")
    entry, _ = bundle_entry(str(fp32_bundle), "b", profile)
    assert entry.factory().decoder_chunk == 16 and entry.identity["decoder_chunk"] == 16
    with pytest.raises(ValueError, match="decoder_chunk"):
        OnnxPolicy(fp32_bundle, decoder_chunk=1.5)


def test_a_profile_pyramid_opens_every_session_once(fp32_bundle, tmp_path, monkeypatch):
    """run's make_policy merges the profile's [pyramid] before it builds the policy
    (memvln_edge.factory): one session per graph, and --strict-provider reaches them."""
    import onnxruntime as ort

    from memvln_edge.factory import make_policy
    from memvln_edge.policy_spec import PolicySpec
    from memvln_edge.profiles import load_profile

    opened, real = [], ort.InferenceSession
    monkeypatch.setattr(ort, "InferenceSession", lambda p, **kw: opened.append(p) or real(p, **kw))
    path = tmp_path / "small.toml"
    path.write_text(
        'providers = ["CPUExecutionProvider"]\nprecision = "fp32"\ndeadline_ms = 500\n'
        "[pyramid]\ncounts = [1, 1, 1]\n"
    )
    spec = PolicySpec(bundle=str(fp32_bundle), strict_provider=True)
    policy = make_policy(spec, load_profile(path))
    assert policy.pyramid.counts == (1, 1, 1) and policy.session_config.strict
    assert len(opened) == len(set(opened)) == 2  # vision.onnx (every tier) and decoder.onnx


def test_profile_decoder_tool_reports_per_operator_time(fp32_bundle):
    def profile(*args):
        proc = subprocess.run(
            [sys.executable, "-m", "tools.profile_decoder", str(fp32_bundle), "--new", "20",
             "--past", "5", *args],
            capture_output=True, text=True, timeout=120, cwd=ROOT,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout.strip().splitlines()[-1])

    report = profile("--chunks", "2", "--runs", "1")
    assert report["chunks"] == 2 and report["step_ms_median"] > 0
    assert "GroupQueryAttention" in report["ops"]  # the fused decoder the fixture exports
    assert abs(sum(op["share"] for op in report["ops"].values()) - 1.0) < 1e-6
    report = profile("--runs", "2", "--kv", "both")
    assert set(report["step_ms"]) == {"copied", "in-place"}
    assert all(t["min"] > 0 for t in report["step_ms"].values())
    assert profile("--runs", "1", "--kv", "runtime")["kv"] == "in-place"  # as OnnxPolicy runs it


def test_bench_runtime_speed_bound_arithmetic():
    from types import SimpleNamespace

    dims = SimpleNamespace(
        hidden_size=8, num_heads=2, num_kv_heads=1, head_dim=4, num_layers=3, num_deepstack=1
    )
    # Query i of 3 new tokens after 2 past ones sees 2 + i + 1 keys: 3 + 4 + 5 = 12 in all.
    assert speedbound.causal_attention_flops(dims, 3, 2) == 2 * 2 * 12 * 2 * 4
    groups = speedbound.decoder_groups(dims, 16)
    assert groups == {
        "qkv": (8, (8, 4, 4)),
        "o": (8, (8,)),
        "gate_up": (8, (16, 16)),
        "down": (16, (8,)),
    }
    rates = {"qkv": 2.0, "o": 2.0, "gate_up": 2.0, "down": 4.0}  # GFLOP/s
    new, past = 3, 2
    weights_s = 2 * new * (64 + 32 + 32 + 64 + 128 + 128) / 1e9 / 2.0 + 2 * new * 128 / 1e9 / 4.0
    attn_s = speedbound.causal_attention_flops(dims, new, past) / 1e9 / 0.5
    kv_s = 2 * new * (32 + 32) / 1e9 / 2.0
    expected_ms = 1e3 * (2 * (weights_s + attn_s) + kv_s)  # last layer: K/V only
    floor = speedbound.decoder_floor_ms(dims, 16, new, past, rates, 0.5)
    assert abs(floor - expected_ms) < 1e-9 * expected_ms
    # A model whose last layer keeps DeepStack (num_deepstack == num_layers) pays it in full.
    full = SimpleNamespace(**{**vars(dims), "num_deepstack": 3})
    assert speedbound.decoder_floor_ms(full, 16, new, past, rates, 0.5) > floor


def test_bench_runtime_vision_frame_work_counts_the_tower():
    from types import SimpleNamespace

    dims = SimpleNamespace(patch_size=16, merge_size=2, patch_dim=1536)
    config = {
        "hidden_size": 8,
        "intermediate_size": 32,
        "out_hidden_size": 12,
        "depth": 2,
        "deepstack_visual_indexes": [0],
    }
    matmuls, attention = speedbound.vision_frame_work(dims, config, 64)  # 4x4 patches, 2x2 merged
    block = [(16, 8, 24), (16, 8, 8), (16, 8, 32), (16, 32, 8)]
    merger = [(4, 32, 32), (4, 32, 12)]
    assert matmuls == [(16, 1536, 8), *block, *block, *merger, *merger]
    assert attention == 2 * 2 * 2 * 16 * 16 * 8  # depth x (QK^T + PV) x 2 FLOPs x N^2 x hidden


def test_bench_runtime_kernel_graphs_compute_what_they_time():
    """The timed int8 group and GroupQueryAttention graphs give the products they stand for."""
    from types import SimpleNamespace

    import onnxruntime as ort
    from onnx import helper, numpy_helper

    graph = speedbound.int8_group_graph(6, 16, (8, 4))
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    a = np.random.default_rng(3).standard_normal((6, 16), dtype=np.float32)
    outs = sess.run(None, {"a": a})
    arrays = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    for i, out in enumerate(outs):
        w = arrays[f"w{i}"].astype(np.float32) * arrays[f"w{i}_scale"]
        want = a @ w
        assert out.shape == want.shape
        assert (
            np.abs(out - want).max() < 0.02 * np.abs(want).max()
        )  # activation quantised to 8 bits
    dims = SimpleNamespace(num_heads=4, num_kv_heads=2, head_dim=8)
    new, past = 5, 3
    feeds = speedbound.gqa_feeds(dims, new, past)
    model = helper.make_model(
        speedbound.gqa_graph(dims, new, past),
        opset_imports=[helper.make_opsetid("", 18), helper.make_opsetid("com.microsoft", 1)],
    )
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    got = sess.run(["out"], feeds)[0].reshape(new, 4, 8)
    q = feeds["q"].reshape(new, 4, 8)
    k = np.concatenate([feeds["past_k"][0], feeds["k"].reshape(new, 2, 8).transpose(1, 0, 2)], 1)
    v = np.concatenate([feeds["past_v"][0], feeds["v"].reshape(new, 2, 8).transpose(1, 0, 2)], 1)
    for h in range(4):
        scores = q[:, h] @ k[h // 2].T / np.sqrt(8)
        scores[np.arange(past + new)[None, :] > past + np.arange(new)[:, None]] = -np.inf
        p = np.exp(scores - scores.max(1, keepdims=True))
        want = (p / p.sum(1, keepdims=True)) @ v[h // 2]
        assert np.abs(got[:, h] - want).max() < 1e-5


def test_bench_runtime_speed_bound_averages_the_steps_floors():
    from types import SimpleNamespace

    dims = SimpleNamespace(
        hidden_size=16, num_heads=2, num_kv_heads=1, head_dim=8, num_layers=2, num_deepstack=1,
        patch_size=16, merge_size=2, patch_dim=1536,
    )  # fmt: skip
    vision = {
        "hidden_size": 16, "intermediate_size": 32, "out_hidden_size": 16, "depth": 1,
        "deepstack_visual_indexes": [],
    }  # fmt: skip
    rows = [
        SimpleNamespace(
            tokens_recomputed=n, tokens_reused=p, latency_ms={"decoder": 5.0, "total": 9.0}
        )
        for n, p in ((20, 4), (30, 2))
    ]
    b = speedbound.speed_bound(dims, 32, vision, 64, 100.0, rows, 50.0)
    floors = [
        speedbound.decoder_floor_ms(dims, 32, r.tokens_recomputed, r.tokens_reused,
                              b["int8_group_gflops"], b["gqa_gflops_full_rows"])
        for r in rows
    ]  # fmt: skip
    assert abs(b["decoder_floor_ms"] - np.mean(floors)) < 1e-9
    assert b["new_tokens_mean"] == 25 and b["non_decoder_measured_ms"] == 4.0
    assert b["vision_floor_ms_new_frame"] > 0
    assert b["max_speedup"] == 100.0 / (b["decoder_floor_ms"] + b["vision_floor_ms_new_frame"])
    assert b["max_speedup_decoder_only"] > b["max_speedup"]


def test_bench_attention_tool_checks_each_kernel_against_numpy():
    tool = [sys.executable, "-m", "tools.bench_attention"]
    cmd = [*tool, "--new", "12", "--past", "5", "--repeats", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(report["kernels"]) == 3
    for name, kernel in report["kernels"].items():
        assert kernel["max_abs_error"] < 1e-5, name  # each computes the function it is labelled
        assert kernel["ms"] > 0
    bad = subprocess.run(
        [*tool, "--heads", "6", "--kv-heads", "4"],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )  # fmt: skip
    assert bad.returncode == 2 and bad.stdout == ""
    assert bad.stderr.strip().count("\n") == 0 and "--kv-heads" in bad.stderr


# No network traffic but a sink's. onnxruntime's telemetry (memvln_edge/__init__.py) makes its
# first lookup about 9 s after onnxruntime is imported, so the runs below last 13 s: nothing
# shorter could see it. It stays quiet on CI machines, recognised by these variables, which are
# removed so that the check means the same in CI as on a robot.
_ORT_QUIET_WHEN_SET = (
    "CI", "TF_BUILD", "GITHUB_ACTIONS", "GITLAB_CI", "CIRCLECI", "TRAVIS", "JENKINS_URL",
    "CODEBUILD_BUILD_ID", "BUILDKITE", "TEAMCITY_VERSION", "APPVEYOR", "BITBUCKET_BUILD_NUMBER",
    "ORT_RUNNING_UNIT_TESTS", "ORT_DISABLE_TELEMETRY",
)  # fmt: skip
_INET_ADDRESS = re.compile(
    r'sin6?_port=htons\((\d+)\).*?(?:inet_addr\("([^"]+)"\)|inet_pton\(AF_INET6, "([^"]+)")'
)
_TELEMETRY_STORE = ("Microsoft", "DeveloperTools", ".onnxruntime")


def network_calls(trace: str, allowed: set[tuple[str, int]]) -> list[str]:
    """The lines of an `strace -e trace=network` log that reach for the network: a connect, send
    or bind naming an IPv4/IPv6 address not in `allowed`, or a name lookup through nscd."""
    found = []
    for line in trace.splitlines():
        if not re.search(r"\b(connect|sendto|sendmsg|sendmmsg|bind)\(", line):
            continue
        m = _INET_ADDRESS.search(line)
        if "/nscd/socket" in line or (m and (m[2] or m[3], int(m[1])) not in allowed):
            found.append(line)
    return found


def test_network_calls_finds_a_name_lookup_and_passes_the_allowed_address():
    trace = "\n".join(
        [
            '12 connect(9, {sa_family=AF_INET, sin_port=htons(53), sin_addr=inet_addr("10.0.0.53")}, 16) = 0',
            '12 connect(3, {sa_family=AF_UNIX, sun_path="/var/run/nscd/socket"}, 110) = -1 ENOENT',
            '12 sendto(8, "{}", 2, 0, {sa_family=AF_INET6, sin6_port=htons(443), sin6_flowinfo=htonl(0), inet_pton(AF_INET6, "::1", &sin6_addr), sin6_scope_id=0}, 28) = 2',
            '13 sendto(5, "{}", 2, 0, {sa_family=AF_INET, sin_port=htons(9999), sin_addr=inet_addr("127.0.0.1")}, 16) = 2',
            "13 socket(AF_UNIX, SOCK_STREAM|SOCK_CLOEXEC, 0) = 4",
        ]
    )  # fmt: skip
    found = network_calls(trace, allowed={("127.0.0.1", 9999)})
    assert len(found) == 3 and "9999" not in "".join(found)


@pytest.fixture(scope="module")
def traced_runs(fp32_bundle, tmp_path_factory):
    """`run --bundle` on 13 s of real-time video with a UDP sink, under strace, twice at once: as
    the CLI runs, and in a process that imported onnxruntime before memvln_edge (the control,
    whose telemetry is on). Returns {name: (process, trace, cache dir)} and the sink's address."""
    import shutil
    import socket

    import cv2

    if shutil.which("strace") is None:
        pytest.skip("requires strace (apt-get install strace) to see the process's system calls")
    probe = subprocess.run(["strace", "-f", "-o", "/dev/null", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"strace cannot trace here: {probe.stderr.decode().strip()[:200]}")
    tmp = tmp_path_factory.mktemp("network")
    clip = tmp / "clip.mp4"
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"mp4v"), 5, (96, 72))
    for f in episode_frames(65):  # 13 s at 5 fps, replayed in real time
        writer.write(f[:, :, ::-1])
    writer.release()
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    sink = receiver.getsockname()
    args = [
        "run", "--bundle", str(fp32_bundle), "--video", str(clip), "--realtime", "--ignore-stop",
        "--instruction", "go", "--sink", f"udp:{sink[0]}:{sink[1]}",
    ]  # fmt: skip
    control = (
        "import sys, onnxruntime\nfrom memvln_edge.cli import main\nsys.exit(main(sys.argv[1:]))"
    )
    commands = {"cli": ["memvln-edge", *args], "control": [sys.executable, "-c", control, *args]}
    procs = {}
    for name, cmd in commands.items():
        env = {k: v for k, v in os.environ.items() if k not in _ORT_QUIET_WHEN_SET}
        env["XDG_CACHE_HOME"] = str(tmp / f"cache-{name}")  # where the telemetry store would go
        trace = tmp / f"{name}.strace"
        procs[name] = subprocess.Popen(
            ["strace", "-f", "-e", "trace=network", "-o", str(trace), *cmd],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip
    try:
        runs = {}
        for name, proc in procs.items():
            out, err = proc.communicate(timeout=120)
            done = subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
            trace = (tmp / f"{name}.strace").read_text()
            runs[name] = (done, trace, tmp / f"cache-{name}")
    finally:
        receiver.close()
    return runs, sink


@pytest.mark.slow
def test_run_on_a_bundle_reaches_nothing_but_its_sink(traced_runs):
    runs, sink = traced_runs
    done, trace, cache = runs["cli"]
    assert done.returncode == 0, done.stderr
    assert network_calls(trace, allowed={sink}) == []
    assert f"htons({sink[1]})" in trace  # the sink's datagrams are there, so sends are seen
    assert not cache.joinpath(*_TELEMETRY_STORE).exists()  # no device id, no event store


@pytest.mark.slow
def test_the_check_sees_onnxruntime_telemetry_when_it_is_on(traced_runs):
    """Without memvln_edge's setting (onnxruntime imported first) the same run is seen looking up
    the telemetry host: the test above can fail."""
    runs, sink = traced_runs
    done, trace, cache = runs["control"]
    assert done.returncode == 0, done.stderr
    if not cache.joinpath(*_TELEMETRY_STORE).exists():
        import onnxruntime

        pytest.skip(f"onnxruntime {onnxruntime.__version__} started no telemetry: nothing to see")
    assert "ORT_DISABLE_TELEMETRY=1" in done.stderr  # make_session says it is on, once
    assert done.stderr.count("telemetry is on") == 1
    assert network_calls(trace, allowed={sink}), "the control made no lookup in 13 s"


def test_forks_share_sessions_and_keep_their_own_episodes(fp32_bundle, frames):
    """Two forks interleaved step by step act exactly as each does alone (a server's sessions)."""
    base = OnnxPolicy(fp32_bundle)
    solo = {}
    for instr in ("walk to the red chair.", "turn left at the door."):
        p = base.fork()
        p.reset(instr)
        solo[instr] = [p.step(f).logits for f in frames[:6]]
    a, b = base.fork(), base.fork()
    assert a.decoder is base.decoder and a.vision is base.vision  # loaded once
    a.reset("walk to the red chair.")
    b.reset("turn left at the door.")
    for i, f in enumerate(frames[:6]):
        np.testing.assert_array_equal(a.step(f).logits, solo["walk to the red chair."][i])
        np.testing.assert_array_equal(b.step(f).logits, solo["turn left at the door."][i])
    assert a.counters.decoder_calls == b.counters.decoder_calls == 6
    assert base.counters.decoder_calls == 0 and base._kv is None


def test_info_says_what_8_bit_weights_cost_without_vnni(fp32_bundle):
    from memvln_edge.runtime.info import bundle_info, cpu_kernel_notes

    graphs = {"decoder": ("per_token_int8", 8), "vision": ("per_token_int8", 8)}
    (note,) = cpu_kernel_notes(graphs, exact_u8s8=True)
    assert "decoder, vision" in note and "exact u8 x u8" in note and "--int8-weight-bits 7" in note
    assert cpu_kernel_notes(graphs, exact_u8s8=False) == []  # VNNI/AMX, or not x86
    seven = {"decoder": ("per_token_int8", 7), "vision": ("per_token_int8", 8)}
    assert "of vision run" in cpu_kernel_notes(seven, exact_u8s8=True)[0]
    assert cpu_kernel_notes({"decoder": ("dynamic_int8", None)}, exact_u8s8=True) == []
    info = bundle_info(fp32_bundle)  # fp32: nothing to say, on any CPU; the host recorded
    assert info["cpu_kernel_notes"] == [] and info["host"]["logical_cores"]

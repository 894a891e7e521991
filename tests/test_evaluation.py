"""memvln-edge eval / profile: runner, fidelity, statistics, report schema, resume, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from memvln_edge import cli
from memvln_edge.actions import NUM_ACTIONS, to_low_level
from memvln_edge.errors import MemVLNError
from memvln_edge.evaluation import commands, fidelity, models, report, stats
from memvln_edge.evaluation.records import EvalSettings, ModelEntry
from memvln_edge.evaluation.runner import run_models, run_policy_episode
from memvln_edge.evaluation.store import RESULTS_FILE
from memvln_edge.metrics import episode_metrics
from memvln_edge.policy import PolicyFault, StepOutput
from memvln_edge.sim import geodesic_distance, list_families, make_env, make_episodes
from memvln_edge.sim.expert import mid_level_from_pose

SMALL = [
    "--env",
    "miniworld:hallway",
    "--resolution",
    "32",
    "--max-steps",
    "8",
    "--fast-action-frames",
    "1",
    "--fast-action-repeats",
    "1",
    "--bootstrap",
    "200",
    "--no-progress",
]


# -- fake policies (the Policy protocol) -------------------------------------------------------
class RandomPolicy:
    """Seeded random logits; counts resets so tests can see which episodes really ran."""

    name = "random"

    def __init__(self, seed: int = 0, interrupt_at_reset: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self.resets = 0
        self.interrupt_at_reset = interrupt_at_reset

    def reset(self, instruction: str) -> None:
        self.resets += 1
        if self.resets == self.interrupt_at_reset:
            raise KeyboardInterrupt  # what Ctrl-C does in the middle of a run

    def step(self, frame: np.ndarray) -> StepOutput:
        logits = self.rng.normal(size=NUM_ACTIONS).astype(np.float32)
        latency = {"vision": 1.0, "decoder": 2.0, "total": 3.5}
        return StepOutput(int(np.argmax(logits)), logits, latency, tokens_recomputed=5)


class ExpertPolicy:
    """The oracle expert behind the Policy interface (it reads the env's pose, not the frame)."""

    name = "expert"

    def __init__(self, env) -> None:
        self.env = env

    def reset(self, instruction: str) -> None:
        pass

    def step(self, frame: np.ndarray) -> StepOutput:
        action = mid_level_from_pose(self.env.pose, self.env.episode)
        return StepOutput(action, np.eye(NUM_ACTIONS, dtype=np.float32)[action], {"total": 0.1})


@pytest.fixture(scope="module")
def env():
    e, _ = make_env("miniworld:hallway", resolution=32)
    with e:
        yield e


@pytest.fixture(scope="module")
def hallway():
    return make_episodes("hallway", range(3))


# -- the runner -----------------------------------------------------------------------------
def test_runner_metrics_match_the_recorded_trajectory(env, hallway):
    policy = RandomPolicy(seed=3)
    for ep in hallway[:2]:
        r = run_policy_episode(env, ep, policy, max_steps=20)
        positions = [(x, z) for x, z, _ in r.trajectory]
        expected = episode_metrics(
            positions,
            r.distances,
            r.stop_called,
            ep.geodesic_distance,
            ep.reference_path,
            ep.success_distance,
        )
        assert r.metrics == expected
        executed = [a for s in r.steps for a in s.low_level]
        assert len(executed) == len(r.distances) == len(r.trajectory) - 1 <= 20
        for s in r.steps:  # each decision ran (a prefix of) its action's low-level steps
            assert s.low_level == [int(a) for a in to_low_level(s.action_id)][: len(s.low_level)]
        for (x, z, _), d in zip(r.trajectory[1:], r.distances, strict=True):
            assert d == pytest.approx(geodesic_distance(ep, x, z))
        assert r.steps[0].pose == r.trajectory[0]
    assert policy.resets == 2


def test_expert_succeeds_and_random_fails(env, hallway):
    expert = [run_policy_episode(env, ep, ExpertPolicy(env)).metrics["sr"] for ep in hallway]
    rand = [
        run_policy_episode(env, ep, RandomPolicy(seed=1), max_steps=40).metrics["sr"]
        for ep in hallway
    ]
    assert expert == [1.0, 1.0, 1.0]
    assert rand == [0.0, 0.0, 0.0]


@pytest.mark.parametrize(
    "error", [PolicyFault("non-finite action logits"), RuntimeError(""), IndexError("bug")]
)
def test_any_exception_in_a_step_is_a_fault_and_a_stop(env, hallway, error):
    class Faulty(RandomPolicy):
        def step(self, frame):
            raise error

    r = run_policy_episode(env, hallway[0], Faulty())
    assert r.stop_called and len(r.steps) == 1 and r.steps[0].fault
    assert r.steps[0].logits is None and r.metrics["steps"] == 1.0
    assert run_policy_episode(env, hallway[1], RandomPolicy(seed=1), max_steps=5).steps  # goes on


# -- profile end to end on the tiny checkpoint -------------------------------------------------
def test_profile_reference_against_itself(tiny_ckpt, tmp_path, capsys):
    out = tmp_path / "out"
    argv = [
        "profile",
        "--reference",
        str(tiny_ckpt),
        "--compare-reference",
        str(tiny_ckpt),
        "--episodes",
        "2",
        "--seed",
        "5",
        "--out",
        str(out),
        *SMALL,
    ]
    assert cli.main(argv) == 0
    for name in ("report.json", "report.md", "latency.png", "sr.png"):
        assert (out / name).stat().st_size > 0
    rep = json.loads((out / "report.json").read_text())
    report.validate_report(rep)
    assert rep["schema_version"] == report.SCHEMA_VERSION
    assert rep["host"]["cpu"] and rep["host"]["logical_cores"] >= 1  # which machine ran it
    assert f"Host: {rep['host']['cpu']}" in (out / "report.md").read_text()
    assert rep["episodes"] == ["hallway-5", "hallway-6"]
    assert rep["model_order"] == ["reference", "reference-compare"]
    ref, cmp = rep["models"]["reference"], rep["models"]["reference-compare"]
    assert cmp["action_agreement"] == 1.0
    assert cmp["fidelity"]["steps"] == ref["decisions"] > 0
    assert cmp["kl_mean"] == 0.0 and cmp["fidelity"]["logits_identical"]
    assert cmp["logit_sqnr_db"] is None  # infinite: identical logits
    assert cmp["sr_delta"] == 0.0 and cmp["sr_delta_ci95"] == [0.0, 0.0]
    assert cmp["sr_mcnemar_p"] == 1.0 and cmp["sr_reference"] == ref["sr"]
    assert all(d["delta"] == 0.0 and d["ci95"] == [0.0, 0.0] for d in cmp["deltas"].values())
    assert rep["per_episode"]["reference"] == rep["per_episode"]["reference-compare"]
    for m in (ref, cmp):
        assert m["fps"] == pytest.approx(1000.0 / m["latency_ms"]["total"]["mean"])
        assert set(m["fast_action"]["generate_ms"]) == {"1", "5", "10"}
        assert m["fast_action_speedup"] == pytest.approx(
            m["fast_action"]["generate_ms"]["10"] / m["fast_action"]["fast_action_ms"]
        )
        assert m["peak_rss_bytes"] > 0 and m["bundle_size_bytes"] is None
        assert m["tokens_reused_mean"] == 0.0 and m["tokens_recomputed_mean"] > 0
    lines = (out / RESULTS_FILE).read_text().splitlines()
    kinds = sorted(json.loads(line)["kind"] for line in lines)
    assert kinds == ["episode"] * 4 + ["fidelity"] * 2
    assert "## Deltas to `reference`" in (out / "report.md").read_text()


# -- resume ---------------------------------------------------------------------------------
SETTINGS = EvalSettings(
    env="miniworld:hallway", episodes=4, seed=0, max_steps=6, resolution=32, fast_action_frames=0
)


def _entry(policy) -> ModelEntry:
    return ModelEntry("fake", "reference", {"weights": "v1"}, lambda: policy)


def test_interrupted_run_resumes_without_redoing_episodes(tmp_path):
    first = RandomPolicy(interrupt_at_reset=3)  # two episodes finish, the third is interrupted
    with pytest.raises(KeyboardInterrupt):
        run_models(SETTINGS, [_entry(first)], tmp_path, progress=False)
    assert len((tmp_path / RESULTS_FILE).read_text().splitlines()) == 2

    second = RandomPolicy()
    run = run_models(SETTINGS, [_entry(second)], tmp_path, progress=False)
    assert second.resets == 2  # only the two missing episodes ran
    mrun = run.models["fake"]
    assert [r.episode_id for r in mrun.episodes] == [f"hallway-{i}" for i in range(4)]
    assert mrun.resumed_episodes == 2

    third = RandomPolicy()
    run_models(SETTINGS, [_entry(third)], tmp_path, progress=False)
    assert third.resets == 0


def test_sharded_plan_asks_only_for_what_the_store_lacks(tmp_path):
    """What a --ray run sends a worker per episode, from the same results.jsonl (no Ray here)."""
    from memvln_edge.evaluation.sharded import _plan
    from memvln_edge.evaluation.store import ResultStore

    ref = ModelEntry("ref", "reference", {"weights": "v1"}, RandomPolicy)
    cmp = ModelEntry("cmp", "bundle", {"manifest": "m"}, RandomPolicy)
    store = ResultStore(tmp_path, SETTINGS, [ref, cmp], overwrite=False)
    ref_key, cmp_key = store.key_hash("ref"), store.key_hash("cmp")
    fid_key = store.key_hash("cmp", "ref")
    store.put("episode", "ref", "hallway-0", ref_key, {"ran": "ref-0"})
    store.put("episode", "ref", "hallway-1", ref_key, {"ran": "ref-1"})
    store.put("episode", "cmp", "hallway-1", cmp_key, {"ran": "cmp-1"})
    for kind, label, key in (("episode", "ref", ref_key), ("episode", "cmp", cmp_key)):
        store.put(kind, label, "hallway-2", key, {})
    store.put("fidelity", "cmp", "hallway-2", fid_key, {})
    tasks = {t.episode_id: t for t in _plan(store, SETTINGS.episode_set(), [ref, cmp], "ref")}
    assert sorted(tasks) == ["hallway-0", "hallway-1", "hallway-3"]  # hallway-2 is complete
    t0, t1, t3 = tasks["hallway-0"], tasks["hallway-1"], tasks["hallway-3"]
    assert (t0.closed_loop, t0.fidelity, t0.reference_result) == (
        ["cmp"],
        ["cmp"],
        {"ran": "ref-0"},
    )
    assert (t1.closed_loop, t1.fidelity, t1.reference_result) == ([], ["cmp"], {"ran": "ref-1"})
    assert (t3.closed_loop, t3.fidelity, t3.reference_result) == (["ref", "cmp"], ["cmp"], None)
    assert t3.seed == 3


def test_rerun_with_other_settings_refuses_unless_overwrite(tmp_path):
    run_models(SETTINGS, [_entry(RandomPolicy())], tmp_path, progress=False)
    other = EvalSettings(**{**SETTINGS.__dict__, "max_steps": 7})
    with pytest.raises(MemVLNError, match="different settings .*max_steps 6 -> 7"):
        run_models(other, [_entry(RandomPolicy())], tmp_path, progress=False)
    changed = ModelEntry("fake", "reference", {"weights": "v2"}, RandomPolicy)
    with pytest.raises(MemVLNError, match="'fake' is a different reference"):
        run_models(SETTINGS, [changed], tmp_path, progress=False)
    fresh = RandomPolicy()
    run_models(other, [_entry(fresh)], tmp_path, overwrite=True, progress=False)
    assert fresh.resets == 4


def test_cli_refuses_other_settings_in_one_line(tiny_ckpt, tmp_path, capsys):
    (tmp_path / "config.json").write_text(json.dumps({"settings": {"max_steps": 3}}))
    argv = [
        "eval",
        "--reference",
        str(tiny_ckpt),
        "--episodes",
        "1",
        "--out",
        str(tmp_path),
        *SMALL,
    ]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "--overwrite" in err[0]


# -- bad arguments --------------------------------------------------------------------------
@pytest.fixture
def bad_bundles(fp32_bundle, tmp_path):
    # A real manifest whose action vocabulary is reversed (graphs absent: never loaded).
    manifest = json.loads((fp32_bundle / "manifest.json").read_text())
    manifest["memvln"]["action_tokens"] = manifest["memvln"]["action_tokens"][::-1]
    for a, t in zip(manifest["actions"], manifest["memvln"]["action_tokens"], strict=True):
        a["token"] = t
    swapped = tmp_path / "swapped"
    swapped.mkdir()
    (swapped / "manifest.json").write_text(json.dumps(manifest))
    (tmp_path / "empty").mkdir()
    return {"swapped": swapped, "empty": tmp_path / "empty", "missing": tmp_path / "missing"}


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["eval", "--reference", "{ckpt}", "--env", "habitat"], "unknown env 'habitat'"),
        (["eval", "--reference", "{ckpt}", "--env", "miniworld:moon"], "unknown miniworld family"),
        (["eval", "--reference", "{ckpt}", "--episodes", "0"], "--episodes 0"),
        (["eval", "--reference", "{ckpt}", "--max-steps", "0"], "--max-steps 0"),
        (["eval", "--bundle", "{missing}"], "not a directory"),
        (["eval", "--bundle", "{empty}"], "manifest.json: file is missing"),
        (["profile", "--reference", "{missing}", "--bundle", "{swapped}"], "not a directory"),
        (["profile", "--reference", "{ckpt}"], "needs a model to compare"),
        (
            ["profile", "--reference", "{ckpt}", "--bundle", "{swapped}"],
            "action vocabulary differs",
        ),
    ],
)
def test_bad_arguments_are_one_line_and_exit_2(
    argv, message, tiny_ckpt, bad_bundles, tmp_path, capsys
):
    names = {"ckpt": tiny_ckpt, **bad_bundles}
    argv = [a.format(**names) for a in argv] + ["--out", str(tmp_path / "out")]
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines
    assert captured.out == ""
    assert not (tmp_path / "out").exists()  # refused before anything ran


def test_ray_without_ray_installed_is_one_line_naming_the_install(
    tiny_ckpt, tmp_path, capsys, monkeypatch
):
    import importlib.util

    from memvln_edge.evaluation import sharded

    real = importlib.util.find_spec
    monkeypatch.setattr(
        sharded.importlib.util, "find_spec", lambda n, *a: None if n == "ray" else real(n, *a)
    )
    argv = ["eval", "--reference", str(tiny_ckpt), "--out", str(tmp_path / "out"), *SMALL]
    assert cli.main([*argv, "--ray"]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and 'pip install "memvln-edge[ray]"' in lines[0], lines
    assert lines[0].startswith("error: --ray needs Ray") and captured.out == ""
    assert not (tmp_path / "out").exists()


def test_eval_and_profile_without_a_model_use_the_shipped_policy(
    tiny_ckpt, fp32_bundle, tmp_path, capsys, monkeypatch
):
    """As `run` does: the shipped policy's default bundle (and, for profile, its checkpoint as
    the reference), said on stderr. The default export itself is tests/test_defaults.py's."""
    from memvln_edge import defaults

    monkeypatch.setattr(defaults, "default_bundle", lambda: fp32_bundle)
    monkeypatch.setattr(defaults, "default_checkpoint", lambda: tiny_ckpt)
    small = [*SMALL, "--episodes", "1", "--max-steps", "2", "--fast-action-frames", "0"]
    assert cli.main(["eval", "--out", str(tmp_path / "e"), *small]) == 0
    err = capsys.readouterr().err
    assert f"no model given; the shipped MiniWorld policy's default bundle {fp32_bundle}" in err
    rep = json.loads((tmp_path / "e" / "report.json").read_text())
    assert rep["model_order"] == [fp32_bundle.name]
    assert rep["models"][fp32_bundle.name]["path"] == str(fp32_bundle)

    assert cli.main(["profile", "--out", str(tmp_path / "p"), *small]) == 0
    err = capsys.readouterr().err
    assert f"the shipped MiniWorld policy {tiny_ckpt} as the reference" in err
    assert f"its default bundle {fp32_bundle}" in err
    rep = json.loads((tmp_path / "p" / "report.json").read_text())
    assert rep["model_order"] == ["reference", fp32_bundle.name]
    assert rep["models"]["reference"]["path"] == str(tiny_ckpt)


def test_list_envs(capsys):
    assert cli.main(["eval", "--list-envs"]) == 0
    assert capsys.readouterr().out.split() == list_families()


def test_bundle_entries_read_the_bundle_contract(fp32_bundle, tiny_ckpt, tmp_path):
    """One manifest reader: the runtime's (memvln_edge.bundle), with its one-line errors."""
    from memvln_edge.checkpoint import load_checkpoint
    from memvln_edge.profiles import load_profile

    cpu = load_profile("cpu")
    entry, tokens = models.bundle_entry(str(fp32_bundle), "b", cpu)
    assert tokens == load_checkpoint(tiny_ckpt).spec.action_tokens
    assert entry.info["bundle_size_bytes"] == models.directory_size(fp32_bundle)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "manifest.json").write_text(json.dumps({"precision": "int8"}))
    with pytest.raises(MemVLNError, match="manifest.json"):
        models.bundle_entry(str(tmp_path / "bad"), "b", cpu)
    assert models.directory_size(tmp_path / "bad") == len(json.dumps({"precision": "int8"}))


# -- statistics -----------------------------------------------------------------------------
def test_bootstrap_known_cases():
    assert stats.bootstrap_ci([0.25] * 7) == (0.25, 0.25)
    # Two episodes, deltas 0 and 1: resampled means are 0, 0.5, 1 w.p. 1/4, 1/2, 1/4.
    assert stats.bootstrap_ci([0.0, 1.0], n_resamples=4000, seed=1) == (0.0, 1.0)
    values = np.random.default_rng(0).normal(2.0, 1.0, size=400)
    lo, hi = stats.bootstrap_ci(values, n_resamples=4000, seed=0)
    se = values.std() / math.sqrt(values.size)
    assert lo == pytest.approx(values.mean() - 1.96 * se, abs=0.25 * se)
    assert hi == pytest.approx(values.mean() + 1.96 * se, abs=0.25 * se)
    assert stats.bootstrap_ci(values, seed=7) == stats.bootstrap_ci(values, seed=7)
    assert stats.bootstrap_ci(values, seed=7) != stats.bootstrap_ci(values, seed=8)
    assert stats.paired_bootstrap_ci([1, 0, 1], [1, 0, 1]) == (0.0, 0.0)
    with pytest.raises(MemVLNError, match="same episodes"):
        stats.paired_bootstrap_ci([1, 0], [1])


def test_mcnemar_hand_computed():
    # reference-only b = 1, model-only c = 6, 3 concordant: p = 2 * (C(7,0) + C(7,1)) / 2^7.
    ref = [1, 0, 0, 0, 0, 0, 0, 1, 1, 0]
    mod = [0, 1, 1, 1, 1, 1, 1, 1, 1, 0]
    t = stats.mcnemar_exact(ref, mod)
    assert (t.reference_only, t.model_only) == (1, 6)
    assert t.p_value == pytest.approx(16 / 128)
    assert stats.mcnemar_exact([1, 0], [1, 0]).p_value == 1.0
    assert stats.mcnemar_exact([0] * 5, [1] * 5).p_value == pytest.approx(2 / 32)
    assert stats.binomial_two_sided_p(5, 10) == 1.0


def test_percentiles():
    assert stats.percentile([1, 2, 3, 4], 50) == 2.5
    assert stats.percentiles(range(1, 11)) == pytest.approx({"p50": 5.5, "p90": 9.1, "p99": 9.91})
    with pytest.raises(MemVLNError):
        stats.percentile([], 50)


# -- fidelity and report pieces -------------------------------------------------------------
def test_fidelity_measures():
    assert fidelity.kl_divergence([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == 0.0
    # p = (1/4, 3/4), q = (1/2, 1/2): KL = 1/4 ln(1/2) + 3/4 ln(3/2).
    expected = 0.25 * math.log(0.5) + 0.75 * math.log(1.5)
    assert fidelity.kl_divergence([0.0, math.log(3.0)], [0.0, 0.0]) == pytest.approx(expected)
    assert fidelity.sqnr_db(100.0, 1.0) == pytest.approx(20.0)
    fid = fidelity.EpisodeFidelity("e")
    fidelity.compare_step(fid, [3.0, 4.0], np.array([3.0, 4.5], dtype=np.float32))
    fidelity.compare_step(fid, [1.0, 0.0], np.array([0.0, 1.0], dtype=np.float32))
    fidelity.compare_step(fid, [5.0, 0.0], None)  # a fault is STOP (id 0): agrees here
    s = fidelity.summarize([fid])
    assert (s["steps"], s["faults"], s["action_agreement"]) == (3, 1, pytest.approx(2 / 3))
    assert s["logit_sqnr_db"] == pytest.approx(10 * math.log10(26.0 / 2.25))


def test_latency_summary_counts_absent_stages_as_zero():
    lat = report.latency_summary(
        [{"vision": 4.0, "decoder": 2.0, "total": 7.0}, {"decoder": 2.0, "total": 3.0}]
    )
    assert list(lat) == ["vision", "decoder", "other", "total"]
    assert lat["vision"]["p50"] == 2.0 and lat["other"]["mean"] == 1.0
    assert lat["total"]["mean"] == 5.0


def test_cli_interrupt_keeps_results_and_exits_130(tiny_ckpt, tmp_path, capsys, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(commands, "run_models", interrupted)
    argv = ["eval", "--reference", str(tiny_ckpt), "--out", str(tmp_path), *SMALL]
    assert cli.main(argv) == commands.EXIT_INTERRUPTED
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"interrupted: finished episodes are kept in {tmp_path / RESULTS_FILE}; "
        "rerun the same command to continue"
    ]


@pytest.mark.slow
def test_profile_of_an_fp32_bundle(tiny_ckpt, fp32_bundle, tmp_path):
    bundle = fp32_bundle  # the session's export (with the text head), not one more of its own
    out = tmp_path / "out"
    argv = ["profile", "--reference", str(tiny_ckpt), "--bundle", str(bundle), "--episodes", "2"]
    assert cli.main([*argv, "--out", str(out), *SMALL]) == 0
    rep = json.loads((out / "report.json").read_text())
    report.validate_report(rep)
    b = rep["models"]["tiny-fp32"]
    from memvln_edge.profiles import load_profile

    chunk = load_profile("cpu").decoder_chunk  # the profile's prefill chunking names the policy
    assert b["kind"] == "bundle" and b["precision"] == "fp32"
    assert b["policy"] == "onnx-fp32" + (f"-chunk{chunk}" if chunk else "")
    assert b["bundle_size_bytes"] == models.directory_size(bundle)
    assert b["action_agreement"] == 1.0 and b["logit_sqnr_db"] > 60  # fp32 export parity
    assert b["tokens_reused_mean"] > 0  # the runtime reuses the unchanged prefix
    assert b["fidelity"]["steps"] == rep["models"]["reference"]["decisions"]

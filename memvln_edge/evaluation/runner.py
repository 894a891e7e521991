"""Drive policies on an episode set, closed loop, with results kept on disk so a run can resume.

One decision (``run_policy_episode``):

    frame ──> policy.step(frame) ──> action id ──> to_low_level ──> env steps ──> next frame
              (latency per stage,               (1-3 FORWARD / LEFT / RIGHT, or STOP)
               tokens, ten logits)

Episodes end at STOP or after ``max_steps`` low-level steps (VLN-CE's 500; STOP counts as one);
metrics come from ``memvln_edge.metrics.run_episode``. Any exception inside a step is what the
deployed control loop turns into STOP, and so does the runner (the step is marked ``fault``).

Several models (``run_models``) run in a fixed order on the same episodes: the reference first,
then each compared model, whose open-loop fidelity is measured by replaying the reference's
recorded trajectories (``memvln_edge.evaluation.fidelity``). Every finished (model, episode) is kept
in ``OUT/results.jsonl`` as it finishes (``memvln_edge.evaluation.store``), so an interrupted run
keeps what finished and a rerun skips it.
"""

from __future__ import annotations

import resource
import sys
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from statistics import median
from typing import Any

import numpy as np

from memvln_edge.actions import STOP_ID, LowLevel, to_low_level
from memvln_edge.errors import MemVLNError
from memvln_edge.evaluation.fidelity import replay_episode
from memvln_edge.evaluation.records import (
    EpisodeFidelity,
    EpisodeResult,
    EvalRun,
    EvalSettings,
    ModelEntry,
    ModelRun,
    StepRecord,
)
from memvln_edge.evaluation.store import ResultStore
from memvln_edge.metrics import VLNCE_MAX_STEPS, run_episode
from memvln_edge.policy import Policy
from memvln_edge.sim import Episode, NavEnv, Pose, StepResult, make_env

FAST_ACTION_TOKENS = (1, 5, 10)


# --------------------------------------------------------------------------------------------
# One episode
# --------------------------------------------------------------------------------------------


def _pose(p: Pose) -> tuple[float, float, float]:
    return (float(p.x), float(p.z), float(p.yaw_deg))


class _RecordingEnv(NavEnv):
    """Delegates to an env and keeps the distance to the goal after every step.

    ``run_episode`` asks for that distance after each step; this answers from the record, so the
    distances the runner stores are exactly the ones the metrics were computed from.
    """

    def __init__(self, env: NavEnv) -> None:
        self.env = env
        self.distances: list[float] = []

    def reset(self, episode: Episode) -> np.ndarray:
        self.distances = []
        return self.env.reset(episode)

    def step(self, low_level: LowLevel) -> StepResult:
        result = self.env.step(low_level)
        self.distances.append(float(self.env.distance_to_goal()))
        return result

    def distance_to_goal(self) -> float:
        return self.distances[-1] if self.distances else float(self.env.distance_to_goal())

    @property
    def pose(self) -> Pose:
        return self.env.pose

    @property
    def episode(self) -> Episode:
        return self.env.episode


def _executed(records: list[StepRecord], actions: Sequence[LowLevel]) -> None:
    """Cut each decision's planned steps to what ``run_episode`` executed (a prefix of all)."""
    done = 0
    for rec in records:
        take = max(0, min(len(rec.low_level), len(actions) - done))
        if [int(a) for a in actions[done : done + take]] != rec.low_level[:take]:
            raise RuntimeError("executed actions are not the decisions' planned steps")
        rec.low_level = rec.low_level[:take]
        done += take


def run_policy_episode(
    env: NavEnv,
    episode: Episode,
    policy: Policy,
    max_steps: int = VLNCE_MAX_STEPS,
    model: str | None = None,
) -> EpisodeResult:
    """Reset ``policy`` with the instruction and drive ``env`` until STOP or ``max_steps``.

    Blocks for the whole episode. Raises MemVLNError for a bad ``max_steps``. Any exception from
    a step (a PolicyFault, a provider error, a bug) is that step's fault, as the deployed loop
    treats it: STOP, the episode ends, the step is recorded with ``fault``; KeyboardInterrupt
    and SystemExit propagate.
    """
    recorder = _RecordingEnv(env)
    records: list[StepRecord] = []
    policy.reset(episode.instruction)

    def act(frame: np.ndarray) -> list[LowLevel]:
        pose = _pose(env.pose)
        try:
            out = policy.step(frame)
        except Exception:  # noqa: BLE001 - see the docstring: a fault, never an abort
            rec = StepRecord(STOP_ID, None, {}, 0, 0, [int(LowLevel.STOP)], pose, fault=True)
        else:
            rec = StepRecord(
                action_id=int(out.action_id),
                logits=[float(x) for x in np.asarray(out.logits, dtype=np.float32)],
                latency_ms={k: float(v) for k, v in out.latency_ms.items()},
                tokens_recomputed=int(out.tokens_recomputed),
                tokens_reused=int(out.tokens_reused),
                low_level=[int(a) for a in to_low_level(int(out.action_id))],
                pose=pose,
            )
        records.append(rec)
        return [LowLevel(a) for a in rec.low_level]

    run = run_episode(recorder, episode, act, max_steps)
    _executed(records, run.actions)
    return EpisodeResult(
        model=model or policy.name,
        policy=policy.name,
        episode_id=episode.episode_id,
        seed=int(episode.seed),
        metrics={k: float(v) for k, v in run.metrics.items()},
        stop_called=bool(run.actions) and run.actions[-1] is LowLevel.STOP,
        steps=records,
        trajectory=[_pose(p) for p in run.trajectory],
        distances=list(recorder.distances),
    )


# --------------------------------------------------------------------------------------------
# Fast action vs autoregressive decoding
# --------------------------------------------------------------------------------------------


def measure_fast_action(
    policy: Policy,
    frames: Sequence[np.ndarray],
    instruction: str,
    tokens: Sequence[int] = FAST_ACTION_TOKENS,
    repeats: int = 1,
) -> dict[str, Any] | None:
    """Latency of one fast-action step vs ``generate_tokens(frame, n)`` on the same frames.

    Each measurement is a fresh episode (``reset``) holding only that frame, so the fast-action
    step and every generation see the same input and no reuse. One untimed warm-up first, then
    ``repeats`` interleaved rounds per frame; each value is the median over frames x repeats.
    Returns None when the policy cannot generate (no ``generate_tokens``, or a bundle without
    the optional lm_head graph) or there are no frames.
    """
    if not frames or not getattr(policy, "can_generate", hasattr(policy, "generate_tokens")):
        return None
    policy.reset(instruction)
    policy.generate_tokens(frames[0], max(tokens))
    fast: list[float] = []
    generate: dict[int, list[float]] = {n: [] for n in tokens}
    for frame in frames:
        for _ in range(repeats):
            policy.reset(instruction)
            fast.append(float(policy.step(frame).latency_ms["total"]))
            for n in tokens:
                policy.reset(instruction)
                generate[n].append(float(policy.generate_tokens(frame, n)))
    fast_ms = median(fast)
    gen_ms = {str(n): median(v) for n, v in generate.items()}
    longest = str(max(tokens))
    return {
        "frames": len(frames),
        "repeats": repeats,
        "fast_action_ms": fast_ms,
        "generate_ms": gen_ms,
        "fast_action_speedup": gen_ms[longest] / fast_ms if fast_ms > 0 else None,
    }


# --------------------------------------------------------------------------------------------
# Several models on one episode set
# --------------------------------------------------------------------------------------------


class _Lazy:
    def __init__(self, factory: Callable[[], Policy]) -> None:
        self.factory, self.policy = factory, None

    def get(self) -> Policy:
        if self.policy is None:
            self.policy = self.factory()
        return self.policy


def peak_rss_bytes() -> int | None:
    """This process's peak resident set size so far (ru_maxrss: KiB on Linux, bytes on macOS)."""
    try:
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    except (AttributeError, OSError):
        return None
    return int(rss) if sys.platform == "darwin" else int(rss) * 1024


def _torch_cuda():
    torch = sys.modules.get("torch")  # only when the reference already imported it
    if torch is not None and torch.cuda.is_available():
        return torch
    return None


def _gpu_memory(policy: Policy | None) -> int | None:
    """Peak torch CUDA memory of a reference on CUDA; None otherwise (see docs/evaluation.md)."""
    torch = _torch_cuda()
    if policy is None or torch is None or not str(getattr(policy, "device", "")).startswith("cuda"):
        return None
    return int(torch.cuda.max_memory_allocated())


def _progress(items: Iterable, desc: str, enabled: bool) -> Iterable:
    if not enabled:
        return items
    try:
        from tqdm import tqdm
    except ImportError:
        return items
    return tqdm(items, desc=desc, unit="episode", file=sys.stderr, leave=False)


def check_models(
    settings: EvalSettings, models: Sequence[ModelEntry], reference: str | None
) -> None:
    """Raise MemVLNError for bad settings, no or duplicate labels, a reference not first."""
    settings.validate()
    labels = [m.label for m in models]
    if not models or len(set(labels)) != len(labels):
        raise MemVLNError(f"models {labels} are not valid; expected at least one, unique labels")
    if reference is not None and labels[0] != reference:
        raise MemVLNError(f"reference {reference!r} must be the first model; got {labels}")


def run_models(
    settings: EvalSettings,
    models: Sequence[ModelEntry],
    out: str | Path,
    reference: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> EvalRun:
    """Run every model on the same episodes, in order, resuming from ``OUT/results.jsonl``.

    ``reference`` names the label the others are compared with; it must be the first model.
    Blocks for the whole run. Raises MemVLNError for bad settings or an incompatible OUT;
    KeyboardInterrupt propagates after the finished episodes are on disk.
    """
    check_models(settings, models, reference)
    episodes = settings.episode_set()
    store = ResultStore(Path(out), settings, models, overwrite)
    run = EvalRun(settings, episodes, reference)
    env, _ = make_env(settings.env, settings.resolution)
    with env:
        frames: list[np.ndarray] | None = None
        for entry in models:
            torch = _torch_cuda()
            if torch is not None:
                torch.cuda.reset_peak_memory_stats()
            policy = _Lazy(entry.factory)
            mrun = _closed_loop(env, episodes, entry, policy, store, settings, progress)
            if reference is not None and entry.label != reference:
                mrun.fidelity = _fidelity(env, episodes, entry, policy, store, run, progress)
            if settings.fast_action_frames:
                if frames is None:
                    frames = [env.reset(ep) for ep in episodes[: settings.fast_action_frames]]
                mrun.fast_action = measure_fast_action(
                    policy.get(),
                    frames,
                    episodes[0].instruction,
                    repeats=settings.fast_action_repeats,
                )
            mrun.policy_name = policy.policy.name if policy.policy else mrun.policy_name
            mrun.peak_rss_bytes = peak_rss_bytes()
            mrun.gpu_memory_bytes = _gpu_memory(policy.policy)
            run.models[entry.label] = mrun
            del policy
    return run


def _closed_loop(
    env: NavEnv,
    episodes: list[Episode],
    entry: ModelEntry,
    policy: _Lazy,
    store: ResultStore,
    settings: EvalSettings,
    progress: bool,
) -> ModelRun:
    key = store.key_hash(entry.label)
    results, resumed = [], 0
    for ep in _progress(episodes, f"{entry.label} closed-loop", progress):
        cached = store.get("episode", entry.label, ep.episode_id, key)
        if cached is not None:
            results.append(EpisodeResult.from_json(cached))
            resumed += 1
            continue
        result = run_policy_episode(env, ep, policy.get(), settings.max_steps, entry.label)
        store.put("episode", entry.label, ep.episode_id, key, result.to_json())
        results.append(result)
    name = results[0].policy if results else entry.label
    return ModelRun(entry, name, results, resumed_episodes=resumed)


def _fidelity(
    env: NavEnv,
    episodes: list[Episode],
    entry: ModelEntry,
    policy: _Lazy,
    store: ResultStore,
    run: EvalRun,
    progress: bool,
) -> list[EpisodeFidelity]:
    ref_runs = {r.episode_id: r for r in run.models[run.reference].episodes}
    key = store.key_hash(entry.label, run.reference)
    out = []
    for ep in _progress(episodes, f"{entry.label} fidelity", progress):
        cached = store.get("fidelity", entry.label, ep.episode_id, key)
        if cached is not None:
            out.append(EpisodeFidelity.from_json(cached))
            continue
        fid = replay_episode(env, ep, ref_runs[ep.episode_id], policy.get())
        store.put("fidelity", entry.label, ep.episode_id, key, fid.to_json())
        out.append(fid)
    return out

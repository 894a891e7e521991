"""Open-loop fidelity: a model fed the reference's own observations, step by step.

For each episode the env is reset and driven with the low-level steps the REFERENCE executed in
its closed-loop run (the env is deterministic, so this reproduces its frames); at every reference
decision the compared policy steps on the same frame and its ten action logits are compared with
the reference's recorded ones:

- top-1 agreement: argmax(bundle) == argmax(reference) (ties -> lowest id, as the policies do);
- KL(ref || bundle) = sum_i p_i (log p_i - log q_i), p and q the softmax of the two logit vectors,
  in nats, computed with log-softmax in float64;
- logit SQNR = 10 log10(sum ref^2 / sum (bundle - ref)^2), pooled over every step of every
  episode (infinite, reported as null, when the logits are identical).

Replaying keeps the two models on identical inputs: closed-loop runs diverge after the first
disagreement, which would mix input drift into the comparison.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from memvln_edge.actions import LowLevel
from memvln_edge.evaluation.records import EpisodeFidelity, EpisodeResult
from memvln_edge.policy import Policy
from memvln_edge.sim import Episode, NavEnv


def log_softmax(logits: Sequence[float]) -> np.ndarray:
    x = np.asarray(logits, dtype=np.float64)
    x = x - x.max()
    return x - np.log(np.exp(x).sum())


def kl_divergence(reference_logits: Sequence[float], model_logits: Sequence[float]) -> float:
    """KL(softmax(reference) || softmax(model)) in nats (>= 0; 0 for equal logits)."""
    lp, lq = log_softmax(reference_logits), log_softmax(model_logits)
    return float(max(0.0, np.sum(np.exp(lp) * (lp - lq))))


def sqnr_db(signal_energy: float, noise_energy: float) -> float:
    """10 log10(signal / noise); inf when the noise is exactly zero."""
    if noise_energy == 0:
        return math.inf
    if signal_energy == 0:
        return -math.inf
    return 10.0 * math.log10(signal_energy / noise_energy)


def compare_step(
    fid: EpisodeFidelity, ref_logits: Sequence[float], logits: np.ndarray | None
) -> None:
    """Add one decision to ``fid``; ``logits`` None means the policy faulted (-> STOP, id 0)."""
    ref = np.asarray(ref_logits, dtype=np.float64)
    fid.steps += 1
    if logits is None:
        fid.faults += 1
        fid.agree += int(int(np.argmax(ref)) == 0)
        return
    got = np.asarray(logits, dtype=np.float32).astype(np.float64)
    fid.agree += int(int(np.argmax(ref)) == int(np.argmax(got)))
    fid.kl.append(kl_divergence(ref, got))
    fid.signal_energy += float(np.sum(ref**2))
    fid.noise_energy += float(np.sum((got - ref) ** 2))


def replay_episode(
    env: NavEnv, episode: Episode, reference: EpisodeResult, policy: Policy
) -> EpisodeFidelity:
    """Feed ``policy`` the reference's frames for ``episode`` and compare every decision.

    Blocks for the episode. Reference steps that faulted (no logits) are replayed but not scored.
    """
    fid = EpisodeFidelity(episode.episode_id)
    frame = env.reset(episode)
    policy.reset(episode.instruction)
    for rec in reference.steps:
        pose = env.pose
        drift = math.dist((pose.x, pose.z), rec.pose[:2])
        fid.pose_error_max_m = max(fid.pose_error_max_m, drift)
        try:
            logits = np.asarray(policy.step(frame).logits)
        except Exception:  # noqa: BLE001 - any step's exception is its fault, as in the runner
            logits = None
        if rec.logits is not None:
            compare_step(fid, rec.logits, logits)
        for a in rec.low_level:
            result = env.step(LowLevel(a))
            frame = result.frame
            if result.done:
                break
    return fid


def summarize(episodes: Sequence[EpisodeFidelity]) -> dict[str, Any]:
    """Pooled over all steps: agreement, KL mean/p50/max, SQNR; see docs/report-schema.md."""
    steps = sum(f.steps for f in episodes)
    kl = [k for f in episodes for k in f.kl]
    signal = sum(f.signal_energy for f in episodes)
    noise = sum(f.noise_energy for f in episodes)
    sqnr = sqnr_db(signal, noise) if kl else math.nan
    return {
        "steps": steps,
        "action_agreement": sum(f.agree for f in episodes) / steps if steps else None,
        "kl_mean": float(np.mean(kl)) if kl else None,
        "kl_p50": float(np.median(kl)) if kl else None,
        "kl_max": float(np.max(kl)) if kl else None,
        "logit_sqnr_db": sqnr if math.isfinite(sqnr) else None,
        "logits_identical": bool(kl) and noise == 0,
        "faults": sum(f.faults for f in episodes),
        "replay_pose_error_max_m": max((f.pose_error_max_m for f in episodes), default=0.0),
    }

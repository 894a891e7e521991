"""Statistics for comparing a bundle with the reference on the same episodes (numpy only).

- ``percentiles``: latency percentiles, numpy's default linear interpolation between order
  statistics (``numpy.percentile(..., method="linear")``).
- ``bootstrap_ci`` / ``paired_bootstrap_ci``: percentile bootstrap of a mean. Paired means the
  resampling unit is the episode: each resample draws episode indices with replacement and takes
  the mean of the per-episode deltas (model - reference), so the correlation between two models
  on the same episode is kept. The RNG is ``numpy.random.default_rng(seed)``: same inputs and seed,
  same interval.
- ``mcnemar_exact``: the exact McNemar test for paired binary outcomes (SR). Only discordant
  episodes carry information; under H0 each is equally likely to favour either model, so the
  two-sided p-value is ``min(1, 2 * P[X <= min(b, c)])`` with ``X ~ Binomial(b + c, 1/2)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from memvln_edge.errors import MemVLNError

DEFAULT_RESAMPLES = 2000
DEFAULT_CONFIDENCE = 0.95
LATENCY_PERCENTILES = (50, 90, 99)


def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100) with linear interpolation; raises MemVLNError if empty."""
    arr = np.asarray(values, dtype=float)
    if arr.size == 0:
        raise MemVLNError("percentile needs at least one value; got none")
    if not 0 <= q <= 100:
        raise MemVLNError(f"percentile q={q!r} is not valid; expected 0..100")
    return float(np.percentile(arr, q, method="linear"))


def percentiles(
    values: Sequence[float], qs: Sequence[float] = LATENCY_PERCENTILES
) -> dict[str, float]:
    """``{"p50": ..., "p90": ..., "p99": ...}`` for the given percentiles."""
    return {f"p{q:g}": percentile(values, q) for q in qs}


def bootstrap_ci(
    values: Sequence[float],
    n_resamples: int = DEFAULT_RESAMPLES,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile-bootstrap confidence interval of the mean of ``values``.

    Constant values give the degenerate interval (v, v) exactly, without resampling, so an
    identical pair of models reports a delta CI of exactly [0, 0].
    """
    arr = np.asarray(values, dtype=float)
    if arr.size == 0:
        raise MemVLNError("bootstrap_ci needs at least one value; got none")
    if not isinstance(n_resamples, int) or n_resamples < 1:
        raise MemVLNError(f"n_resamples {n_resamples!r} is not valid; expected a positive integer")
    if not 0 < confidence < 1:
        raise MemVLNError(f"confidence {confidence!r} is not valid; expected a value in (0, 1)")
    if np.all(arr == arr[0]):
        return float(arr[0]), float(arr[0])
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, arr.size, size=(n_resamples, arr.size))
    means = arr[idx].mean(axis=1)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.percentile(means, [100 * alpha, 100 * (1 - alpha)], method="linear")
    return float(lo), float(hi)


def paired_bootstrap_ci(
    reference: Sequence[float],
    model: Sequence[float],
    n_resamples: int = DEFAULT_RESAMPLES,
    confidence: float = DEFAULT_CONFIDENCE,
    seed: int = 0,
) -> tuple[float, float]:
    """CI of mean(model - reference) over paired episodes (same order in both sequences)."""
    a, b = np.asarray(reference, dtype=float), np.asarray(model, dtype=float)
    if a.shape != b.shape:
        raise MemVLNError(
            f"paired bootstrap needs the same episodes for both models; got {a.size} and {b.size}"
        )
    return bootstrap_ci(b - a, n_resamples, confidence, seed)


@dataclass(frozen=True)
class McNemar:
    """Discordant counts and the exact two-sided p-value."""

    reference_only: int  # b: the reference succeeded, the model failed
    model_only: int  # c: the model succeeded, the reference failed
    p_value: float


def binomial_two_sided_p(k: int, n: int) -> float:
    """Exact two-sided p-value of k successes in n fair trials: min(1, 2 P[X <= min(k, n-k)])."""
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(k, n - k) + 1))
    return min(1.0, 2 * tail / 2**n)


def mcnemar_exact(reference: Sequence[float], model: Sequence[float]) -> McNemar:
    """Exact McNemar test on paired per-episode success (values > 0.5 count as success)."""
    a = np.asarray(reference, dtype=float) > 0.5
    b = np.asarray(model, dtype=float) > 0.5
    if a.shape != b.shape:
        raise MemVLNError(
            f"McNemar needs the same episodes for both models; got {a.size} and {b.size}"
        )
    ref_only, model_only = int(np.sum(a & ~b)), int(np.sum(~a & b))
    return McNemar(ref_only, model_only, binomial_two_sided_p(ref_only, ref_only + model_only))

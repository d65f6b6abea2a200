"""Confidence intervals the pages show, each a seeded 95% percentile bootstrap (same page, same numbers).

- :func:`score_ci`: a dataset-level score (mean of the top 25% of an algorithm's trials), the
  trials resampled.
- :func:`episode_ci`: one evaluation's mean return over its episodes, the episodes resampled,
  and the normalized score's interval when the evaluation's references map the returns to it.

Both use :func:`jumpstart_zoo.analysis.metrics.stratified_bootstrap_ci` with a generator
seeded by :data:`~jumpstart_site.summary.BOOTSTRAP_SEED`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from jumpstart_zoo.analysis.metrics import mean, stratified_bootstrap_ci

from .summary import BOOTSTRAP_REPS, BOOTSTRAP_SEED

__all__ = ["score_ci", "episode_ci", "MAX_EPISODES"]

#: Most episodes one interval is computed over (a longer list is not bootstrapped).
MAX_EPISODES = 100_000
_AGREE = 1e-6  # relative tolerance between a recorded score and the one its returns give


def _top_quarter_mean(x: np.ndarray) -> float:
    s = np.sort(np.asarray(x, dtype=float).reshape(-1))[::-1]
    return float(s[:max(1, math.ceil(0.25 * s.size))].mean())


def score_ci(trial_scores: Sequence[float], reps: int = BOOTSTRAP_REPS) -> dict[str, float] | None:
    """The dataset-level score (mean of the top 25% of trials) with a 95% bootstrap interval.

    Trials are resampled with replacement (seeded); the point is
    :func:`~jumpstart_zoo.analysis.scores.dataset_scores`'s value on the same trials.

    Returns:
        ``{"score", "low", "high", "confidence"}``, or None without an evaluated trial.
    """
    if not trial_scores:
        return None
    point, low, high = stratified_bootstrap_ci(np.asarray(trial_scores, dtype=float), _top_quarter_mean,
                                               np.random.default_rng(BOOTSTRAP_SEED), reps=reps)
    return {"score": point, "low": low, "high": high, "confidence": 0.95}


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def episode_ci(returns: Sequence[float] | None, *, normalized_score: float | None = None,
               r_random: float | None = None, r_expert: float | None = None,
               reps: int = BOOTSTRAP_REPS) -> dict[str, Any] | None:
    """The 95% interval of an evaluation's mean return, and of its normalized score when known.

    Episodes are resampled with replacement (seeded). The normalized score is linear in the mean
    return, ``(R − r_random) / (r_expert − r_random)``, so its interval is the return interval
    mapped through the same line — given only when both references are finite and distinct and
    the recorded ``normalized_score`` is what the returns give (else ``normalized`` is None and
    ``why`` says so).

    Args:
        returns: the per-episode returns (environment reward units).
        normalized_score: the score recorded with them.
        r_random: the random reference return the harness normalized with.
        r_expert: the expert reference return.
        reps: bootstrap replicates.

    Returns:
        ``{"method", "confidence", "n_episodes", "return_mean", "return_low", "return_high",
        "normalized": {"score", "low", "high"} | None, "why"}``, or None without finite returns
        (or more than :data:`MAX_EPISODES` of them).
    """
    if not returns or len(returns) > MAX_EPISODES or not all(_finite(r) for r in returns):
        return None
    x = np.asarray(returns, dtype=float)
    point, low, high = stratified_bootstrap_ci(x, mean, np.random.default_rng(BOOTSTRAP_SEED), reps=reps)
    out: dict[str, Any] = {"method": f"percentile bootstrap over episodes ({reps} replicates, "
                                     f"seed {BOOTSTRAP_SEED})",
                           "confidence": 0.95, "n_episodes": int(x.size), "return_mean": float(point),
                           "return_low": low, "return_high": high, "normalized": None, "why": ""}
    if not (_finite(r_random) and _finite(r_expert)) or r_expert == r_random:
        out["why"] = "no references recorded with the returns: the interval is of the mean return"
        return out
    span = float(r_expert) - float(r_random)

    def scale(v: float) -> float:
        return (v - float(r_random)) / span

    if not _finite(normalized_score) or not math.isclose(scale(point), float(normalized_score),
                                                         rel_tol=_AGREE, abs_tol=_AGREE):
        out["why"] = "the recorded normalized score is not the one its returns give"
        return out
    a, b = scale(low), scale(high)
    out["normalized"] = {"score": float(normalized_score), "low": min(a, b), "high": max(a, b)}
    return out

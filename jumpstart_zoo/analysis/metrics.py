"""Aggregate metrics, stratified bootstrap intervals, rank agreement, performance profiles.

Shapes follow rliable: ``scores`` is ``(num_runs, num_tasks)`` — here a "run" is one
dataset-level score per task, usually ``(1, num_datasets)``; 1-D input is one run.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["iqm", "optimality_gap", "mean", "median", "stratified_bootstrap_ci", "kendall_tau",
           "performance_profile", "bootstrap_resamples", "performance_profile_ci"]

Metric = Callable[[np.ndarray], float]


def _flat(scores: np.ndarray) -> np.ndarray:
    x = np.asarray(scores, dtype=np.float64).reshape(-1)
    if x.size == 0:
        raise ValueError("no scores to aggregate")
    if not np.all(np.isfinite(x)):
        raise ValueError("scores contain NaN or inf")
    return x


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean: the mean after cutting 25% from each end (``scipy.stats.trim_mean``)."""
    from scipy.stats import trim_mean

    return float(trim_mean(_flat(scores), 0.25))


def optimality_gap(scores: np.ndarray, gamma: float = 1.0) -> float:
    """``mean(max(gamma − x, 0))``: how far, on average, scores fall short of ``gamma``."""
    return float(np.mean(np.maximum(gamma - _flat(scores), 0.0)))


def mean(scores: np.ndarray) -> float:
    """Arithmetic mean."""
    return float(np.mean(_flat(scores)))


def median(scores: np.ndarray) -> float:
    """Median."""
    return float(np.median(_flat(scores)))


def stratified_bootstrap_ci(scores: np.ndarray, metric: Metric, rng: np.random.Generator, *,
                            reps: int = 2000, confidence: float = 0.95) -> tuple[float, float, float]:
    """Point estimate and percentile bootstrap interval, resampling runs within each task.

    Args:
        scores: ``(num_runs, num_tasks)`` (or ``(num_tasks,)``, one run); with one run per task
            the tasks themselves are resampled (the study's dataset-level bootstrap).
        metric: aggregate over the flattened resample.
        rng: drives every draw (same seed, same interval).
        reps: bootstrap replicates.
        confidence: interval mass.

    Returns:
        ``(point, low, high)``.
    """
    x = _runs_by_tasks(scores)
    point = metric(x)
    samples = bootstrap_resamples(x, rng, reps)
    batched = _BATCHED.get(metric)
    stats = batched(samples) if batched is not None else np.array([metric(r) for r in samples])
    alpha = (1.0 - confidence) / 2
    low, high = np.quantile(stats, [alpha, 1 - alpha])
    return point, float(low), float(high)


def _runs_by_tasks(scores: np.ndarray) -> np.ndarray:
    x = np.asarray(scores, dtype=np.float64)
    if x.ndim == 1:
        x = x[None, :]
    _flat(x)
    return x


def bootstrap_resamples(scores: np.ndarray, rng: np.random.Generator, reps: int) -> np.ndarray:
    """Stratified bootstrap resamples, flattened: ``(reps, num_runs * num_tasks)``.

    With one run per task (``(num_tasks,)`` or ``(1, num_tasks)``) the tasks are resampled; with
    several, runs are resampled within each task (rliable's stratified bootstrap).
    """
    x = _runs_by_tasks(scores)
    runs, tasks = x.shape
    # One draw of all indices: the same stream, in the same order, as one draw per replicate.
    if runs == 1:
        samples = x[0, rng.integers(0, tasks, size=(reps, tasks))]
    else:
        idx = rng.integers(0, runs, size=(reps, runs, tasks))
        samples = np.take_along_axis(np.broadcast_to(x, (reps, runs, tasks)), idx, axis=1)
    return samples.reshape(reps, -1)


def _batched_iqm(x: np.ndarray) -> np.ndarray:
    from scipy.stats import trim_mean

    return np.asarray(trim_mean(x, 0.25, axis=1), dtype=np.float64)


#: Row-wise versions of the metrics above, for ``(reps, n)`` bootstrap samples.
_BATCHED: dict[Metric, Callable[[np.ndarray], np.ndarray]] = {
    iqm: _batched_iqm,
    optimality_gap: lambda x: np.mean(np.maximum(1.0 - x, 0.0), axis=1),
    mean: lambda x: np.mean(x, axis=1),
    median: lambda x: np.median(x, axis=1),
}


def kendall_tau(a: dict[str, float], b: dict[str, float]) -> float:
    """Kendall's τ between two leaderboards (higher is better), as the study defines it.

    Concordant pairs count +1, discordant −1, pairs tied in either leaderboard 0; divided by all
    ``n(n−1)/2`` pairs of the shared items.

    Raises:
        ValueError: fewer than 2 shared items.
    """
    keys = sorted(set(a) & set(b))
    n = len(keys)
    if n < 2:
        raise ValueError("Kendall's tau needs at least 2 shared entries")
    total = 0.0
    for i in range(n):
        for j in range(i + 1, n):
            da = np.sign(a[keys[i]] - a[keys[j]])
            db = np.sign(b[keys[i]] - b[keys[j]])
            total += da * db
    return float(total / (n * (n - 1) / 2))


def performance_profile(scores: np.ndarray, taus: np.ndarray) -> np.ndarray:
    """Fraction of scores above each threshold ``tau``: ``(len(taus),)``."""
    x = _flat(scores)
    return np.array([(x > t).mean() for t in np.asarray(taus, dtype=np.float64)])


def performance_profile_ci(scores: np.ndarray, taus: np.ndarray, rng: np.random.Generator, *,
                           reps: int = 2000, confidence: float = 0.95
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A performance profile with a percentile stratified-bootstrap band (rliable's figure).

    Args:
        scores: ``(num_runs, num_tasks)`` or ``(num_tasks,)`` normalized scores.
        taus: ``(T,)`` thresholds, in normalized-score units.
        rng: drives the bootstrap (same seed, same band).
        reps: bootstrap replicates.
        confidence: band mass.

    Returns:
        ``(profile, low, high)``, each ``(T,)``: the fraction of scores ``> tau`` and its band.
    """
    t = np.asarray(taus, dtype=np.float64).reshape(-1)
    point = performance_profile(scores, t)
    samples = bootstrap_resamples(scores, rng, reps)
    fractions = (samples[:, :, None] > t[None, None, :]).mean(axis=1)
    alpha = (1.0 - confidence) / 2
    low, high = np.quantile(fractions, [alpha, 1 - alpha], axis=0)
    return point, low, high

"""Leaderboards: IQM and optimality gap per algorithm, with stratified-bootstrap 95% CIs.

Overall, or per group (collection, expert source).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from .metrics import iqm, optimality_gap, performance_profile_ci, stratified_bootstrap_ci
from .scores import ScoresError

__all__ = ["LEADERBOARD_COLUMNS", "leaderboard", "performance_profiles", "default_taus"]

#: The contract of leaderboard CSV/JSON rows.
LEADERBOARD_COLUMNS = ["group", "algorithm", "n_datasets", "iqm", "iqm_low", "iqm_high",
                       "optimality_gap", "og_low", "og_high"]


def leaderboard(scores: pd.DataFrame, rng: np.random.Generator, *, by: str | None = "collection",
                reps: int = 2000) -> pd.DataFrame:
    """IQM and optimality gap (γ = 1) per (group, algorithm) from a validated scores table.

    Args:
        scores: from :func:`~jumpstart_zoo.analysis.scores.validate_scores`.
        rng: drives the bootstrap (same seed, same intervals).
        by: ``collection``, ``expert_source`` or None (one ``all`` group).
        reps: bootstrap replicates.

    Returns:
        Rows in :data:`LEADERBOARD_COLUMNS` order, sorted by group then IQM (best first).

    Raises:
        ScoresError: ``by`` is not a column of ``scores``.
    """
    if by is not None and by not in scores.columns:
        raise ScoresError(f"cannot group by '{by}': columns are {list(scores.columns)}")
    groups = [("all", scores)] if by is None else list(scores.groupby(by, sort=True))
    rows = []
    for group, g in groups:
        for algo, a in g.groupby("algorithm", sort=True):
            x = a["score"].to_numpy(dtype=float)
            p_i, lo_i, hi_i = stratified_bootstrap_ci(x, iqm, rng, reps=reps)
            p_o, lo_o, hi_o = stratified_bootstrap_ci(x, optimality_gap, rng, reps=reps)
            rows.append({"group": str(group), "algorithm": algo, "n_datasets": int(x.size),
                         "iqm": p_i, "iqm_low": lo_i, "iqm_high": hi_i, "optimality_gap": p_o,
                         "og_low": lo_o, "og_high": hi_o})
    out = pd.DataFrame(rows, columns=LEADERBOARD_COLUMNS)
    return out.sort_values(["group", "iqm"], ascending=[True, False]).reset_index(drop=True)


def default_taus(scores: pd.DataFrame, points: int = 101) -> np.ndarray:
    """``(points,)`` thresholds in normalized-score units, from 0 to ``max(1, q98)``.

    ``q98`` is the 98th percentile of the scores rounded up to a multiple of 0.25, so that
    one outlier (the paper's table has a score of 11) does not flatten every profile.
    """
    top = max(1.0, float(np.ceil(np.quantile(scores["score"].to_numpy(float), 0.98) * 4) / 4))
    return np.linspace(0.0, top, points)


def performance_profiles(scores: pd.DataFrame, rng: np.random.Generator, *,
                         taus: np.ndarray | None = None, reps: int = 2000,
                         confidence: float = 0.95,
                         progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Per algorithm, the fraction of its datasets with normalized score > τ, with a bootstrap band.

    Each algorithm's dataset-level scores are one run per task; the band resamples datasets
    (percentile stratified bootstrap, as rliable), one ``rng`` stream over the algorithms in
    sorted order, so the same seed draws the same bands.

    Args:
        scores: a validated scores table (filter it with
            :func:`~jumpstart_zoo.analysis.scores.select_algorithms` first to draw fewer).
        rng: drives the bootstrap.
        taus: ``(T,)`` thresholds; :func:`default_taus` when None.
        reps: bootstrap replicates.
        confidence: band mass.
        progress: called ``(done, total)`` after each algorithm.

    Returns:
        ``{"taus": [T floats], "reps", "confidence", "algorithms": {algorithm: {"n_datasets",
        "profile", "low", "high"}}}``; the last three are ``T`` fractions in [0, 1].
    """
    t = default_taus(scores) if taus is None else np.asarray(taus, dtype=float).reshape(-1)
    groups = list(scores.groupby("algorithm", sort=True))
    out: dict[str, Any] = {}
    for k, (algo, a) in enumerate(groups):
        x = a["score"].to_numpy(dtype=float)
        point, low, high = performance_profile_ci(x, t, rng, reps=reps, confidence=confidence)
        out[str(algo)] = {"n_datasets": int(x.size), "profile": point.tolist(),
                          "low": low.tolist(), "high": high.tolist()}
        if progress is not None:
            progress(k + 1, len(groups))
    return {"taus": t.tolist(), "reps": reps, "confidence": confidence, "algorithms": out}

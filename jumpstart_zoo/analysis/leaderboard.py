"""Leaderboards: IQM and optimality gap per algorithm, with stratified-bootstrap 95% CIs.

Overall, or per group (collection, expert source).
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .metrics import iqm, optimality_gap, stratified_bootstrap_ci
from .scores import ScoresError

__all__ = ["LEADERBOARD_COLUMNS", "leaderboard"]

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

"""Do rankings transfer across groups of datasets (e.g. expert sources)?

Leaderboards are computed within each group (IQM, higher better; optimality gap, lower better);
for every pair of groups Kendall's τ between their rankings gives a τ matrix per metric, and the
mean off-diagonal τ summarizes agreement. A baseline tells whether that agreement is lower than
chance: datasets are shuffled into random groups *of the same sizes* and the mean off-diagonal τ
recomputed, ``reps`` times (mean ± std).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from .metrics import kendall_tau
from .scores import ScoresError
from .subsets import _aggregates, score_matrix

__all__ = ["group_transfer"]


def _tau_matrix(per_group: list[np.ndarray], algos: list[str]) -> np.ndarray:
    """``(groups, groups)`` τ between the per-group values (higher = better) of ``algos``."""
    g = len(per_group)
    out = np.ones((g, g))
    for i in range(g):
        for j in range(i + 1, g):
            a = dict(zip(algos, per_group[i], strict=True))
            b = dict(zip(algos, per_group[j], strict=True))
            out[i, j] = out[j, i] = kendall_tau(a, b)
    return out


def _off_diagonal_mean(m: np.ndarray) -> float:
    g = m.shape[0]
    return float(m[~np.eye(g, dtype=bool)].mean())


def _matrices(x: np.ndarray, labels: np.ndarray, groups: list[str], algos: list[str]):
    iqms, ogs = [], []
    for g in groups:
        iqm, og = _aggregates(x[labels == g])
        iqms.append(iqm)
        ogs.append(-og)  # lower gap is better: negate so that higher = better for τ
    return _tau_matrix(iqms, algos), _tau_matrix(ogs, algos), iqms, ogs


def group_transfer(scores: pd.DataFrame, by: str, rng: np.random.Generator, *,
                   reps: int = 1000,
                   progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Per-group leaderboards, pairwise Kendall's τ matrices and the random-group baseline.

    Args:
        scores: a validated scores table (every algorithm on every dataset).
        by: the grouping column (``expert_source``, ``collection``, ...).
        rng: drives the random regrouping.
        reps: random regroupings for the baseline.
        progress: called ``(done, reps)`` as the regroupings are drawn.

    Returns:
        ``{"by", "groups": [{"group", "n_datasets", "leaderboard": [{"algorithm", "iqm",
        "optimality_gap"}, ...]}], "tau_iqm": [[...]], "tau_og": [[...]] (rows/columns in
        ``groups`` order), "mean_offdiag_tau_iqm", "mean_offdiag_tau_og", "random_baseline":
        {"reps", "mean_tau_iqm", "std_tau_iqm", "mean_tau_og", "std_tau_og"}}``.

    Raises:
        ScoresError: ``by`` is not a column, fewer than 2 groups, an algorithm lacks a score.
    """
    if by not in scores.columns:
        raise ScoresError(f"cannot group by '{by}': columns are {list(scores.columns)}")
    if reps < 1:
        raise ScoresError(f"reps must be >= 1, got {reps}")
    x, datasets, algos = score_matrix(scores)
    label_of = scores.drop_duplicates("dataset").set_index("dataset")[by].astype(str)
    labels = np.array([label_of[d] for d in datasets])
    groups = sorted(set(labels))
    if len(groups) < 2:
        raise ScoresError(f"transfer needs at least 2 groups of '{by}'; found {groups}")
    tau_i, tau_o, iqms, ogs = _matrices(x, labels, groups, algos)
    base_i, base_o = np.empty(reps), np.empty(reps)
    for r in range(reps):
        shuffled = labels[rng.permutation(labels.size)]  # same group sizes, random members
        ti, to, _, _ = _matrices(x, shuffled, groups, algos)
        base_i[r], base_o[r] = _off_diagonal_mean(ti), _off_diagonal_mean(to)
        if progress is not None and ((r + 1) % max(1, reps // 50) == 0 or r + 1 == reps):
            progress(r + 1, reps)
    return {
        "by": by,
        "groups": [
            {"group": g, "n_datasets": int((labels == g).sum()),
             "leaderboard": sorted(({"algorithm": a, "iqm": float(i), "optimality_gap": float(-o)}
                                    for a, i, o in zip(algos, iqms[k], ogs[k], strict=True)),
                                   key=lambda r: -r["iqm"])}
            for k, g in enumerate(groups)
        ],
        "tau_iqm": tau_i.round(6).tolist(),
        "tau_og": tau_o.round(6).tolist(),
        "mean_offdiag_tau_iqm": _off_diagonal_mean(tau_i),
        "mean_offdiag_tau_og": _off_diagonal_mean(tau_o),
        "random_baseline": {"reps": reps, "mean_tau_iqm": float(base_i.mean()),
                            "std_tau_iqm": float(base_i.std()), "mean_tau_og": float(base_o.mean()),
                            "std_tau_og": float(base_o.std())},
    }

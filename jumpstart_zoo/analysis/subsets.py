"""Ranking fragility under the choice of datasets (the study's subset analysis).

For each subset size ``n``, draw random subsets of ``n`` datasets; rank the algorithms by IQM
(higher is better) and by optimality gap (lower is better) on each subset, and compare with the
full-suite rankings. A search finds, for a chosen algorithm, a subset that places it first under
both metrics by the largest margin — how easily a benchmark suite can be picked to crown a method.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import trim_mean

from .metrics import kendall_tau
from .scores import ScoresError

__all__ = ["score_matrix", "subset_sensitivity", "best_subset_for"]


def score_matrix(scores: pd.DataFrame) -> tuple[np.ndarray, list[str], list[str]]:
    """``(num_datasets, num_algorithms)`` scores, with dataset and algorithm names.

    Raises:
        ScoresError: some algorithm lacks a score on some dataset (names the first pair).
    """
    wide = scores.pivot(index="dataset", columns="algorithm", values="score")
    if wide.isna().any().any():
        ds, algo = wide.isna().stack().loc[lambda s: s].index[0]
        raise ScoresError(f"algorithm '{algo}' has no score on dataset '{ds}': subset analyses "
                          "need every algorithm on every dataset")
    return wide.to_numpy(dtype=float), list(wide.index), list(wide.columns)


def _aggregates(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-algorithm IQM and optimality gap of a ``(n, algos)`` block."""
    return trim_mean(x, 0.25, axis=0), np.maximum(1.0 - x, 0.0).mean(axis=0)


def _first(values: np.ndarray, higher_better: bool) -> int | None:
    """Index of the unique best value, or None on a tie for first."""
    best = values.max() if higher_better else values.min()
    winners = np.flatnonzero(values == best)
    return int(winners[0]) if winners.size == 1 else None


def subset_sensitivity(scores: pd.DataFrame, sizes: list[int], samples: int,
                       rng: np.random.Generator) -> dict[str, Any]:
    """Kendall's τ to the full-suite ranking and the conflicting-winner rate per subset size.

    Returns:
        ``{"full_winner", "full_winner_og", "n_datasets", "sizes": [{"n", "mean_tau_iqm",
        "std_tau_iqm", "mean_tau_og", "std_tau_og", "conflicting_winner_rate"}, ...]}``;
        ``full_winner`` is the full-suite IQM winner; ``conflicting_winner_rate`` is the
        fraction of subsets on which one algorithm other than it ranks first under both metrics.

    Raises:
        ScoresError: a size exceeds the number of datasets, or is below 2.
    """
    x, _, algos = score_matrix(scores)
    n_ds = x.shape[0]
    for n in sizes:
        if not 2 <= n <= n_ds:
            raise ScoresError(f"subset size {n} is not possible with {n_ds} datasets (need 2..{n_ds})")
    full_iqm, full_og = _aggregates(x)
    ref_iqm = dict(zip(algos, full_iqm, strict=True))
    ref_og = dict(zip(algos, -full_og, strict=True))
    winner = algos[int(np.argmax(full_iqm))]
    winner_idx = algos.index(winner)
    out_sizes = []
    for n in sizes:
        taus_i, taus_o, conflicts = np.empty(samples), np.empty(samples), 0
        for s in range(samples):
            rows = rng.choice(n_ds, size=n, replace=False)
            s_iqm, s_og = _aggregates(x[rows])
            taus_i[s] = kendall_tau(ref_iqm, dict(zip(algos, s_iqm, strict=True)))
            taus_o[s] = kendall_tau(ref_og, dict(zip(algos, -s_og, strict=True)))
            a, b = _first(s_iqm, True), _first(s_og, False)
            if a is not None and a == b and a != winner_idx:
                conflicts += 1
        out_sizes.append({"n": n, "mean_tau_iqm": float(taus_i.mean()), "std_tau_iqm": float(taus_i.std()),
                          "mean_tau_og": float(taus_o.mean()), "std_tau_og": float(taus_o.std()),
                          "conflicting_winner_rate": conflicts / samples})
    return {"full_winner": winner, "full_winner_og": algos[int(np.argmin(full_og))],
            "n_datasets": n_ds, "samples": samples, "sizes": out_sizes}


def _margin(x: np.ndarray, target: int) -> float:
    s_iqm, s_og = _aggregates(x)
    others = np.arange(x.shape[1]) != target
    return float(min(s_iqm[target] - s_iqm[others].max(), s_og[others].min() - s_og[target]))


def best_subset_for(scores: pd.DataFrame, algorithm: str, n: int, rng: np.random.Generator, *,
                    restarts: int = 20, steps: int = 200) -> dict[str, Any]:
    """Search a subset of ``n`` datasets on which ``algorithm`` leads both metrics by the most.

    The margin is ``min(IQM lead over the runner-up, optimality-gap lead)``; positive means the
    algorithm is first under both. Random restarts with swap hill-climbing, driven by ``rng``.

    Returns:
        ``{"algorithm", "n", "margin", "datasets", "first_under_both"}``.

    Raises:
        ScoresError: unknown algorithm, or an impossible size.
    """
    x, datasets, algos = score_matrix(scores)
    if algorithm not in algos:
        raise ScoresError(f"unknown algorithm '{algorithm}'; the table has {algos}")
    if not 2 <= n <= x.shape[0]:
        raise ScoresError(f"subset size {n} is not possible with {x.shape[0]} datasets")
    target = algos.index(algorithm)
    best_rows, best = None, -np.inf
    for _ in range(restarts):
        rows = rng.choice(x.shape[0], size=n, replace=False)
        cur = _margin(x[rows], target)
        for _ in range(steps):
            outside = np.setdiff1d(np.arange(x.shape[0]), rows)
            if outside.size == 0:
                break
            cand = rows.copy()
            cand[rng.integers(n)] = rng.choice(outside)
            m = _margin(x[cand], target)
            if m > cur:
                rows, cur = cand, m
        if cur > best:
            best_rows, best = rows, cur
    chosen = sorted(datasets[i] for i in best_rows)
    return {"algorithm": algorithm, "n": n, "margin": best, "datasets": chosen,
            "first_under_both": best > 0}

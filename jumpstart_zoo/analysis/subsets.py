"""Ranking fragility under the choice of datasets (the study's subset analysis).

For each subset size ``n``, draw random subsets of ``n`` datasets; rank the algorithms by IQM
(higher is better) and by optimality gap (lower is better) on each subset, and compare with the
full-suite rankings. A search finds, for a chosen algorithm, a subset that places it first under
both metrics by the largest margin — how easily a benchmark suite can be picked to crown a method.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy.stats import trim_mean

from .scores import ScoresError

__all__ = ["score_matrix", "SubsetDraws", "subset_draws", "subset_sensitivity", "summarize_draws",
           "winner_disagreement", "best_subset_for"]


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


@dataclass
class SubsetDraws:
    """What ``samples`` random subsets of each size gave (see :func:`subset_draws`).

    Attributes:
        sizes: the subset sizes ``n``, in order.
        algorithms: the algorithms, in column order.
        n_datasets: datasets in the full suite.
        full_iqm: ``(num_algorithms,)`` full-suite IQM.
        full_og: ``(num_algorithms,)`` full-suite optimality gap.
        tau_iqm: ``(len(sizes), samples)`` Kendall's τ of each subset's IQM ranking to the full one.
        tau_og: the same for the optimality gap (lower is better).
        winner_iqm: ``(len(sizes), samples)`` column of each subset's unique IQM winner, -1 on a
            tie for first.
        winner_og: the same for the optimality gap.
    """

    sizes: list[int]
    algorithms: list[str]
    n_datasets: int
    full_iqm: np.ndarray
    full_og: np.ndarray
    tau_iqm: np.ndarray
    tau_og: np.ndarray
    winner_iqm: np.ndarray
    winner_og: np.ndarray


def _tau_rows(ref: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Kendall's τ (:func:`~.metrics.kendall_tau`, ties 0) of each row of ``(S, A)`` to ``(A,)``."""
    iu, ju = np.triu_indices(ref.size, 1)
    signs = np.sign(rows[:, iu] - rows[:, ju]) * np.sign(ref[iu] - ref[ju])
    return signs.sum(axis=1) / iu.size


def _winners(values: np.ndarray, higher_better: bool) -> np.ndarray:
    """Column of each row's unique best value, -1 where several tie for first."""
    best = values.max(axis=1) if higher_better else values.min(axis=1)
    hits = values == best[:, None]
    return np.where(hits.sum(axis=1) == 1, hits.argmax(axis=1), -1)


def subset_draws(scores: pd.DataFrame, sizes: list[int], samples: int, rng: np.random.Generator,
                 *, progress: Callable[[int, int], None] | None = None) -> SubsetDraws:
    """Draw ``samples`` random subsets of each size; rank the algorithms on each.

    Args:
        scores: a validated scores table, every algorithm on every dataset.
        sizes: subset sizes, each in ``2..num_datasets``.
        samples: subsets per size (without replacement within a subset).
        rng: drives the draws (same seed, same subsets).
        progress: called ``(done, total)`` as subsets are drawn (``total = len(sizes) * samples``).

    Raises:
        ScoresError: a size out of range, fewer than 2 samples or fewer than 2 algorithms.
    """
    x, _, algos = score_matrix(scores)
    n_ds = x.shape[0]
    if len(algos) < 2:
        raise ScoresError(f"ranking needs at least 2 algorithms; the table has {algos}")
    if samples < 2:
        raise ScoresError(f"--samples must be at least 2, got {samples}")
    for n in sizes:
        if not 2 <= n <= n_ds:
            raise ScoresError(f"subset size {n} is not possible with {n_ds} datasets (need 2..{n_ds})")
    full_iqm, full_og = _aggregates(x)
    shape = (len(sizes), samples)
    tau_i, tau_o = np.empty(shape), np.empty(shape)
    win_i, win_o = np.empty(shape, dtype=int), np.empty(shape, dtype=int)
    total, every = len(sizes) * samples, max(1, samples // 50)
    for k, n in enumerate(sizes):
        rows = np.empty((samples, n), dtype=np.intp)
        for s in range(samples):
            rows[s] = rng.choice(n_ds, size=n, replace=False)
            if progress is not None and (s + 1) % every == 0:
                progress(k * samples + s + 1, total)
        blocks = x[rows]  # (samples, n, algos)
        s_iqm, s_og = trim_mean(blocks, 0.25, axis=1), np.maximum(1.0 - blocks, 0.0).mean(axis=1)
        tau_i[k], tau_o[k] = _tau_rows(full_iqm, s_iqm), _tau_rows(-full_og, -s_og)
        win_i[k], win_o[k] = _winners(s_iqm, True), _winners(s_og, False)
        if progress is not None:
            progress((k + 1) * samples, total)
    return SubsetDraws(list(sizes), algos, n_ds, full_iqm, full_og, tau_i, tau_o, win_i, win_o)


def _p_different(winners: np.ndarray) -> float:
    """Chance that two of the draws (without replacement) do not name the same unique winner."""
    s = winners.size
    _, counts = np.unique(winners[winners >= 0], return_counts=True)
    return float(1.0 - (counts * (counts - 1)).sum() / (s * (s - 1)))


def winner_disagreement(draws: SubsetDraws, *, reps: int = 1000, confidence: float = 0.95,
                        seed: int = 0) -> list[dict[str, Any]]:
    """Per size, the probability that two random subsets of that size pick different winners.

    "Different" means the two do not name the same unique first place (a tie for first names
    none). The estimate is over all pairs of the drawn subsets; its band resamples the subsets
    (bootstrap, ``reps`` replicates, its own generator seeded by ``seed``: same seed, same band).

    Returns:
        ``[{"n", "p_iqm", "p_iqm_low", "p_iqm_high", "p_og", "p_og_low", "p_og_high"}]``,
        probabilities in [0, 1], one entry per size.
    """
    rng = np.random.default_rng(seed)
    alpha = (1.0 - confidence) / 2
    out = []
    for k, n in enumerate(draws.sizes):
        row: dict[str, Any] = {"n": n}
        for key, winners in (("iqm", draws.winner_iqm[k]), ("og", draws.winner_og[k])):
            s = winners.size
            labels, counts = np.unique(winners, return_counts=True)
            boot = rng.multinomial(s, counts / s, size=reps)
            same = np.where(labels >= 0, 1, 0)[None, :] * boot * (boot - 1)
            stats = 1.0 - same.sum(axis=1) / (s * (s - 1))
            low, high = np.quantile(stats, [alpha, 1 - alpha])
            row.update({f"p_{key}": _p_different(winners), f"p_{key}_low": float(low),
                        f"p_{key}_high": float(high)})
        out.append(row)
    return out


def subset_sensitivity(scores: pd.DataFrame, sizes: list[int], samples: int,
                       rng: np.random.Generator, *,
                       progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Kendall's τ to the full-suite ranking and the conflicting-winner rate per subset size.

    The arguments are those of :func:`subset_draws`.

    Returns:
        ``{"full_winner", "full_winner_og", "n_datasets", "samples", "sizes": [{"n",
        "mean_tau_iqm", "std_tau_iqm", "tau_iqm_low", "tau_iqm_high", "mean_tau_og",
        "std_tau_og", "tau_og_low", "tau_og_high", "conflicting_winner_rate", "p_different_winner_iqm",
        "p_different_winner_og"}, ...]}``; ``full_winner`` is the full-suite IQM winner;
        ``conflicting_winner_rate`` is the fraction of subsets on which one algorithm other than
        it ranks first under both metrics; ``tau_*_low/high`` the 2.5% and 97.5% quantiles of
        τ over the subsets; ``p_different_winner_*`` the chance that two random subsets of that
        size do not pick the same unique winner (see :func:`winner_disagreement`).

    Raises:
        ScoresError: a size exceeds the number of datasets, or is below 2.
    """
    return summarize_draws(subset_draws(scores, sizes, samples, rng, progress=progress))


def summarize_draws(d: SubsetDraws) -> dict[str, Any]:
    """The :func:`subset_sensitivity` summary of draws from :func:`subset_draws`."""
    samples = d.tau_iqm.shape[1]
    winner_idx = int(np.argmax(d.full_iqm))
    out_sizes = []
    for k, n in enumerate(d.sizes):
        ti, to, wi, wo = d.tau_iqm[k], d.tau_og[k], d.winner_iqm[k], d.winner_og[k]
        conflicts = int(((wi == wo) & (wi >= 0) & (wi != winner_idx)).sum())
        qi, qo = np.quantile(ti, [0.025, 0.975]), np.quantile(to, [0.025, 0.975])
        out_sizes.append({"n": n, "mean_tau_iqm": float(ti.mean()), "std_tau_iqm": float(ti.std()),
                          "tau_iqm_low": float(qi[0]), "tau_iqm_high": float(qi[1]),
                          "mean_tau_og": float(to.mean()), "std_tau_og": float(to.std()),
                          "tau_og_low": float(qo[0]), "tau_og_high": float(qo[1]),
                          "conflicting_winner_rate": conflicts / samples,
                          "p_different_winner_iqm": _p_different(wi),
                          "p_different_winner_og": _p_different(wo)})
    return {"full_winner": d.algorithms[winner_idx],
            "full_winner_og": d.algorithms[int(np.argmin(d.full_og))],
            "n_datasets": d.n_datasets, "samples": samples, "sizes": out_sizes}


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

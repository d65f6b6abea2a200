"""The site's analyses: the paper's table beside the zoo, subset fragility, the recommender.

- :func:`analyze`: the paper's published table (``manifests/reference/paper_continuous_scores.csv``,
  :data:`jumpstart_zoo.analysis.scores.PAPER`) beside what this zoo has measured; both
  leaderboards are computed with the same analysis functions and seed, and every
  (dataset, algorithm) both have is listed with the difference, so divergences are visible.
- :func:`subset`: the leaderboard of any subset of a suite's datasets and Kendall's τ of its
  ranking against the full suite's (the study's fragility result, for one chosen subset).
- :func:`recommendation`: :func:`jumpstart_zoo.analysis.recommender.recommend` on dataset
  features given in a form, each validated (:func:`feature_values`).

Intervals of the pages: :mod:`jumpstart_site.intervals`; MCAP logs: :mod:`jumpstart_site.zoo_files`.

Scores are normalized (0 = random, 1 = expert); intervals are 95% percentile bootstraps, seeded
(:data:`~jumpstart_site.summary.BOOTSTRAP_SEED`), so a page shows the same numbers on every load.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from jumpstart_zoo import catalog
from jumpstart_zoo.analysis.features import CATEGORICAL, NUMERIC, dataset_features, features_table, variant
from jumpstart_zoo.analysis.leaderboard import leaderboard
from jumpstart_zoo.analysis.metrics import iqm, kendall_tau, optimality_gap
from jumpstart_zoo.analysis.scores import PAPER, read_scores
from jumpstart_zoo.analysis.subsets import score_matrix
from jumpstart_zoo.catalog import COLLECTIONS, EXPERT_SOURCES

from . import params
from .errors import InvalidQuery
from .state import Site
from .summary import BOOTSTRAP_REPS, BOOTSTRAP_SEED, records

__all__ = ["paper_scores", "paper_board", "analyze", "SOURCES", "suite", "subset", "subset_board",
           "CATEGORY_CHOICES", "NUMERIC_RANGES", "feature_values", "recommendation"]

#: Score tables an analysis can run on: the paper's published table or this zoo's trials.
SOURCES = ("paper", "zoo")


@functools.lru_cache(maxsize=1)
def paper_scores() -> pd.DataFrame:
    """The paper's table, validated (read once per process)."""
    return read_scores(PAPER)


@functools.lru_cache(maxsize=8)
def paper_board(group: str, reps: int = BOOTSTRAP_REPS) -> pd.DataFrame:
    """The paper's leaderboard grouped by ``group``, as the zoo's is computed (cached)."""
    return leaderboard(paper_scores(), np.random.default_rng(BOOTSTRAP_SEED), by=group, reps=reps)


def analyze(site: Site, group: str) -> dict[str, Any]:
    """Both leaderboards, and the (dataset, algorithm) scores both tables hold, with differences."""
    paper = paper_scores()
    zoo = site.summary().scores
    both: list[dict[str, Any]] = []
    if zoo is not None:
        merged = paper.merge(zoo, on=["dataset", "algorithm"], suffixes=("_paper", "_zoo"))
        for r in merged.to_dict(orient="records"):
            both.append({"dataset": r["dataset"], "algorithm": r["algorithm"],
                         "paper": float(r["score_paper"]), "zoo": float(r["score_zoo"]),
                         "difference": float(r["score_zoo"] - r["score_paper"]),
                         "zoo_trials": int(r["n_trials"])})
    return {"group": group, "paper_source": "manifests/reference/paper_continuous_scores.csv",
            "paper_leaderboard": records(paper_board(group, site.bootstrap_reps)),
            "zoo_leaderboard": records(site.summary().board(group)), "both": both,
            "paper_rows": len(paper), "zoo_rows": 0 if zoo is None else len(zoo)}


# ---------------------------------------------------------------- suites and subsets
def suite(site: Site, source: str) -> tuple[pd.DataFrame, list[str]]:
    """The scores of ``source`` restricted to algorithms scored on every one of its datasets.

    Subset and recommender analyses need a complete ``(datasets, algorithms)`` matrix
    (:func:`~jumpstart_zoo.analysis.subsets.score_matrix`); an algorithm missing a dataset is
    left out (and named in the second value) rather than the dataset.

    Raises:
        InvalidQuery: ``source`` is not one of :data:`SOURCES`, the zoo has no evaluated trials,
            or fewer than 2 algorithms are scored on every dataset.
    """
    params.choice("source", source, SOURCES)
    scores = paper_scores() if source == "paper" else site.summary().scores
    if scores is None:
        raise InvalidQuery("source", source, "this zoo has no evaluated sweep trials yet", SOURCES)
    wide = scores.pivot(index="dataset", columns="algorithm", values="score")
    complete = [a for a in wide.columns if wide[a].notna().all()]
    if len(complete) < 2:
        raise InvalidQuery("source", source, f"fewer than 2 algorithms are scored on every one of its "
                           f"{len(wide)} datasets ({', '.join(complete) or 'none'})", SOURCES)
    left_out = sorted(set(wide.columns) - set(complete))
    return scores[scores["algorithm"].isin(complete)].reset_index(drop=True), left_out


def _rank(values: dict[str, float], higher_better: bool) -> dict[str, int]:
    """1-based competition ranks (ties share the better rank)."""
    s = pd.Series(values)
    return {k: int(v) for k, v in s.rank(ascending=not higher_better, method="min").items()}


def _subset_of(scores: pd.DataFrame, chosen: tuple[str, ...], reps: int) -> dict[str, Any]:
    """The subset's leaderboard, its ranks beside the full suite's, and Kendall's τ of both."""
    x, names, algos = score_matrix(scores)
    rows = [names.index(d) for d in chosen]
    full_iqm = {a: iqm(x[:, j]) for j, a in enumerate(algos)}
    full_og = {a: optimality_gap(x[:, j]) for j, a in enumerate(algos)}
    sub_iqm = {a: iqm(x[rows, j]) for j, a in enumerate(algos)}
    sub_og = {a: optimality_gap(x[rows, j]) for j, a in enumerate(algos)}
    neg = lambda d: {k: -v for k, v in d.items()}  # noqa: E731 - lower gap ranks higher
    board = leaderboard(scores[scores["dataset"].isin(chosen)], np.random.default_rng(BOOTSTRAP_SEED),
                        by=None, reps=reps)
    ranks = (_rank(sub_iqm, True), _rank(full_iqm, True), _rank(sub_og, False), _rank(full_og, False))
    rows_out = []
    for r in records(board):
        a = r["algorithm"]
        rows_out.append({**r, "rank_iqm": ranks[0][a], "full_rank_iqm": ranks[1][a],
                         "full_iqm": full_iqm[a], "rank_og": ranks[2][a], "full_rank_og": ranks[3][a],
                         "full_optimality_gap": full_og[a]})
    return {"datasets": list(chosen), "n_datasets": len(chosen), "suite_size": len(names),
            "algorithms": algos,
            "tau_iqm": kendall_tau(full_iqm, sub_iqm), "tau_og": kendall_tau(neg(full_og), neg(sub_og)),
            "winner_iqm": max(sub_iqm, key=lambda a: (sub_iqm[a], a)),
            "full_winner_iqm": max(full_iqm, key=lambda a: (full_iqm[a], a)),
            "leaderboard": rows_out, "board": board}


@functools.lru_cache(maxsize=64)
def _paper_subset(chosen: tuple[str, ...], reps: int) -> dict[str, Any]:
    return _subset_of(paper_scores(), chosen, reps)


def _computed(site: Site, source: str, datasets: Sequence[str] | None) -> dict[str, Any]:
    """:func:`subset`'s result with the leaderboard's DataFrame under ``"board"``."""
    from urllib.parse import urlencode

    scores, left_out = suite(site, source)
    names = sorted(scores["dataset"].unique())
    chosen = tuple(sorted(params.choices("datasets", datasets, names)))
    if len(chosen) < 2:
        raise InvalidQuery("datasets", ", ".join(chosen) or "(none)",
                           f"pick at least 2 of the suite's {len(names)} datasets", names)
    out = (_paper_subset(chosen, site.bootstrap_reps) if source == "paper"
           else _subset_of(scores, chosen, site.bootstrap_reps))
    query = urlencode({"source": source, "datasets": list(chosen)}, doseq=True)
    return {"source": source, **out, "left_out": left_out, "plot": f"/plots/analyze/subset.svg?{query}"}


def subset(site: Site, source: str, datasets: Sequence[str] | None) -> dict[str, Any]:
    """The leaderboard of a subset of ``source``'s datasets and Kendall's τ to the full suite.

    τ is the study's (:func:`~jumpstart_zoo.analysis.metrics.kendall_tau`: ties count 0) between
    the algorithms' IQM on the subset and on the full suite (``tau_iqm``), and between their
    optimality gaps, lower ranking higher (``tau_og``). The leaderboard's intervals are the
    site's seeded 95% bootstrap over the subset's datasets.

    Args:
        site: the site (its zoo's scores for ``source="zoo"``, its bootstrap replicates).
        source: ``"paper"`` or ``"zoo"``.
        datasets: dataset short names of that suite (duplicates dropped; 2 to all of them).

    Returns:
        ``{"source", "datasets", "n_datasets", "suite_size", "algorithms", "left_out",
        "tau_iqm", "tau_og", "winner_iqm", "full_winner_iqm", "leaderboard": [{leaderboard
        columns, "rank_iqm", "full_rank_iqm", "full_iqm", "rank_og", "full_rank_og",
        "full_optimality_gap"}], "plot"}``.

    Raises:
        InvalidQuery: a bad source, an unknown dataset (naming it and the suite's datasets),
            fewer than 2 datasets, or more values than a parameter may carry.
    """
    return {k: v for k, v in _computed(site, source, datasets).items() if k != "board"}


def subset_board(site: Site, source: str, datasets: Sequence[str] | None) -> pd.DataFrame:
    """The subset's leaderboard as a DataFrame (validated and computed as :func:`subset` does)."""
    return _computed(site, source, datasets)["board"]


# ---------------------------------------------------------------- the recommender
#: The valid values of each categorical feature (the catalog's).
CATEGORY_CHOICES: dict[str, tuple[str, ...]] = {
    "collection": COLLECTIONS,
    "domain": tuple(sorted({e.domain for e in catalog.entries()})),
    "expert_source": EXPERT_SOURCES,
    "action_space": ("continuous", "discrete"),
    "variant": tuple(sorted({variant(e.minari_id) for e in catalog.entries()})),
}
#: ``feature: (low, high, whole number)`` — the accepted range of each numeric feature
#: (dimensions and counts are whole numbers; returns are in the environment's reward units).
NUMERIC_RANGES: dict[str, tuple[float, float, bool]] = {
    "obs_dim": (1, 1e8, True), "action_dim": (1, 1e6, True), "max_episode_steps": (1, 1e9, True),
    "total_steps": (1, 1e12, True), "total_episodes": (1, 1e10, True),
    "episode_len_mean": (0, 1e9, False), "episode_len_std": (0, 1e9, False),
    "return_mean": (-1e12, 1e12, False), "return_std": (0, 1e12, False),
    "return_min": (-1e12, 1e12, False), "return_max": (-1e12, 1e12, False),
    "reward_sparsity": (0, 1, False),
}
assert set(CATEGORY_CHOICES) == set(CATEGORICAL) and set(NUMERIC_RANGES) == set(NUMERIC)
_MAX_FIELD = 64  # characters of one numeric field


def _number(name: str, raw: str) -> float:
    lo, hi, whole = NUMERIC_RANGES[name]
    text = raw.strip()
    if len(text) > _MAX_FIELD:
        raise InvalidQuery(name, text, f"longer than {_MAX_FIELD} characters")
    try:
        value = float(text)
    except ValueError:
        raise InvalidQuery(name, raw, "expected a number (empty: unknown)") from None
    if not math.isfinite(value):
        raise InvalidQuery(name, raw, "expected a finite number (empty: unknown)")
    if not lo <= value <= hi:
        raise InvalidQuery(name, raw, f"expected {lo:g} <= {name} <= {hi:g}")
    if whole and value != int(value):
        raise InvalidQuery(name, raw, "expected a whole number")
    return value


def feature_values(dataset: str, raw: Mapping[str, str | None]) -> dict[str, Any]:
    """The features of ``dataset`` with the values a form gave, each validated.

    A feature absent from ``raw`` (None) keeps what the catalog and the shipped environment
    table know of the dataset (:func:`~jumpstart_zoo.analysis.features.dataset_features`, local
    Minari data not read); an empty value means unknown (NaN / None).

    Returns:
        ``{"dataset", "family", <each of CATEGORICAL and NUMERIC>}``.

    Raises:
        InvalidQuery: ``dataset`` is not a catalog name; a category not among
            :data:`CATEGORY_CHOICES`; a number that is not finite, out of :data:`NUMERIC_RANGES`
            or not whole where it must be; ``return_min <= return_mean <= return_max`` broken.
    """
    name = params.choice("dataset", dataset, catalog.names())
    out = dataset_features(name, use_minari=False)
    for c in CATEGORICAL:
        v = raw.get(c)
        if v is not None:
            out[c] = None if v == "" else params.choice(c, v, CATEGORY_CHOICES[c])
    for n in NUMERIC:
        v = raw.get(n)
        if v is not None:
            out[n] = math.nan if v.strip() == "" else _number(n, v)
    lo, mid, hi = out["return_min"], out["return_mean"], out["return_max"]
    for a, b, field in ((lo, mid, "return_mean"), (mid, hi, "return_max"), (lo, hi, "return_max")):
        if not (math.isnan(a) or math.isnan(b)) and a > b:
            raise InvalidQuery(field, b, "expected return_min <= return_mean <= return_max")
    return out


@functools.lru_cache(maxsize=4)
def _training_features(datasets: tuple[str, ...]) -> pd.DataFrame:
    return features_table(list(datasets), use_minari=False)


def _recommend(scores: pd.DataFrame, query: dict[str, Any]) -> dict[str, Any]:
    from jumpstart_zoo.analysis.recommender import FALLBACK_BELOW, recommend

    names = sorted(scores["dataset"].unique())
    train = tuple(d for d in names if d != query["dataset"])
    feats = pd.concat([_training_features(train), pd.DataFrame([query])], ignore_index=True)
    rec = recommend(scores, query["dataset"], features=feats, seed=0)
    return {"dataset": rec.dataset, "method": rec.method, "known_fraction": rec.known_fraction,
            "reason": rec.reason, "fallback_below": FALLBACK_BELOW, "trained_on": len(train),
            "top3": [{"algorithm": a, "predicted_score": s, "confidence": c} for a, s, c in rec.top3]}


@functools.lru_cache(maxsize=128)
def _paper_recommend(key: tuple[tuple[str, Any], ...]) -> dict[str, Any]:
    query = {k: (math.nan if v is None and k in NUMERIC else v) for k, v in key}
    return _recommend(paper_scores(), query)


def recommendation(site: Site, source: str, dataset: str, raw: Mapping[str, str | None]) -> dict[str, Any]:
    """Top-3 algorithms with confidence for a dataset described by ``raw`` features.

    The forests of :func:`~jumpstart_zoo.analysis.recommender.recommend` are fit on every
    dataset of ``source``'s complete suite except ``dataset`` (the CLI's rule); confidence is
    the share of the ensemble's trees whose own top 3 holds the algorithm (1.0 on the global
    leaderboard fallback, used when under 35% of the features are known).

    Returns:
        ``{"dataset", "method", "known_fraction", "reason", "fallback_below", "trained_on",
        "top3": [{"algorithm", "predicted_score", "confidence"}], "features", "source"}``.

    Raises:
        InvalidQuery: a bad source or dataset, or any feature (see :func:`feature_values`).
    """
    scores, _ = suite(site, source)
    query = feature_values(dataset, raw)
    shown = {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in query.items()}
    if source == "paper":
        out = dict(_paper_recommend(tuple(sorted(shown.items()))))
    else:
        out = _recommend(scores, query)
    return {**out, "source": source, "features": shown}

"""A dataset-conditioned recommender: which 3 algorithms to try first on a dataset.

Models, each mapping a dataset's features (:mod:`.features`) to a score per algorithm:

- ``global_mean``: ignores the features; the training datasets' top 3 by mean score;
- ``random_forest`` / ``extra_trees``: scikit-learn multi-output forests on one-hot categoricals
  and raw numerics (NaN for unknown values, which the trees route natively).

Evaluation is leave-one-environment-family-out (every variant of an environment is held out
together, so a model cannot recognize ``hopper-medium`` from ``hopper-expert``); each forest's
settings are tuned by grouped cross-validation (groups = families) inside the training split
only. Per held-out dataset: top-3 overlap, winner-in-top-3, best-of-3 regret, NDCG@3 and
Kendall's τ (the study's, ties count 0); means come with 95% intervals from a bootstrap that
resamples environment families (datasets of a family are not independent).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from .features import CATEGORICAL, NUMERIC, features_table, known_fraction
from .metrics import kendall_tau
from .scores import ScoresError
from .subsets import score_matrix

__all__ = ["MODELS", "METRICS", "FALLBACK_BELOW", "Recommendation", "ranking_metrics",
           "evaluate_recommenders", "recommend"]

MODELS = ("global_mean", "random_forest", "extra_trees")
METRICS = ("top3_overlap", "winner_in_top3", "regret", "ndcg3", "kendall_tau")
FALLBACK_BELOW = 0.35
#: The grid searched by grouped CV for each forest.
GRID = ({"max_depth": None, "min_samples_leaf": 1}, {"max_depth": None, "min_samples_leaf": 3},
        {"max_depth": 4, "min_samples_leaf": 1})


def ranking_metrics(pred: np.ndarray, true: np.ndarray, algos: list[str]) -> dict[str, float]:
    """The five metrics of one dataset: predicted vs true scores, ``(num_algorithms,)`` each."""
    top_p = list(np.argsort(-pred, kind="stable")[:3])
    top_t = list(np.argsort(-true, kind="stable")[:3])
    rel = true - true.min()
    dcg = sum(rel[i] / math.log2(k + 2) for k, i in enumerate(top_p))
    idcg = sum(rel[i] / math.log2(k + 2) for k, i in enumerate(top_t))
    return {"top3_overlap": len(set(top_p) & set(top_t)) / 3,
            "winner_in_top3": float(int(np.argmax(true)) in top_p),
            "regret": float(true.max() - true[top_p].max()),
            "ndcg3": float(dcg / idcg) if idcg > 0 else 1.0,
            "kendall_tau": kendall_tau(dict(zip(algos, pred, strict=True)),
                                       dict(zip(algos, true, strict=True)))}


class _Encoder:
    """One-hot categoricals (categories of the training rows) + numerics with NaN kept."""

    def fit(self, feats: pd.DataFrame) -> _Encoder:
        self.levels = {c: sorted(v for v in feats[c].dropna().unique()) for c in CATEGORICAL}
        return self

    def transform(self, feats: pd.DataFrame) -> np.ndarray:
        cols = [feats[c].to_numpy(dtype=float) for c in NUMERIC]
        for c, levels in self.levels.items():
            for lv in levels:
                cols.append((feats[c] == lv).to_numpy(dtype=float))
        return np.column_stack(cols) if cols else np.zeros((len(feats), 0))


def _forest(name: str, params: dict[str, Any], seed: int, n_estimators: int) -> Any:
    from sklearn.ensemble import ExtraTreesRegressor, RandomForestRegressor

    cls = RandomForestRegressor if name == "random_forest" else ExtraTreesRegressor
    return cls(n_estimators=n_estimators, random_state=seed, n_jobs=1, **params)


def _fit(name: str, x: np.ndarray, y: np.ndarray, groups: np.ndarray, seed: int,
         n_estimators: int) -> tuple[Any, dict[str, Any]]:
    """A forest tuned by grouped CV (NDCG@3) on the training rows only, refit on all of them."""
    from sklearn.model_selection import GroupKFold

    n_groups = len(set(groups))
    best, best_score = GRID[0], -np.inf
    if n_groups >= 3:
        folds = list(GroupKFold(n_splits=min(3, n_groups)).split(x, y, groups))
        for params in GRID:
            vals = []
            for tr, va in folds:
                m = _forest(name, params, seed, n_estimators).fit(x[tr], y[tr])
                p = m.predict(x[va])
                vals += [ranking_metrics(p[i], y[va][i], list(range(y.shape[1])))["ndcg3"]
                         for i in range(len(va))]
            if np.mean(vals) > best_score:
                best, best_score = params, float(np.mean(vals))
    return _forest(name, best, seed, n_estimators).fit(x, y), best


def _cluster_ci(values: pd.DataFrame, rng: np.random.Generator, reps: int) -> dict[str, dict]:
    """Mean of each metric with a 95% bootstrap interval that resamples environment families.

    One replicate draws ``num_families`` families with replacement and averages the metric over
    all their datasets: ``Σ sums[pick] / Σ counts[pick]`` over per-family sums and counts, the
    same draws (one ``rng.integers`` stream, metric by metric) as a loop over replicates.
    """
    fams = values["family"].unique()
    codes = pd.Categorical(values["family"], categories=fams).codes
    counts = np.bincount(codes, minlength=fams.size).astype(float)
    out = {}
    for m in METRICS:
        sums = np.bincount(codes, weights=values[m].to_numpy(dtype=float), minlength=fams.size)
        pick = rng.integers(0, fams.size, size=(reps, fams.size))
        stats = sums[pick].sum(axis=1) / counts[pick].sum(axis=1)
        lo, hi = np.quantile(stats, [0.025, 0.975])
        out[m] = {"mean": float(values[m].mean()), "low": float(lo), "high": float(hi)}
    return out


def evaluate_recommenders(scores: pd.DataFrame, rng: np.random.Generator, *,
                          features: pd.DataFrame | None = None, reps: int = 1000,
                          n_estimators: int = 100, seed: int = 0,
                          progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Leave-one-environment-family-out evaluation of :data:`MODELS`.

    Args:
        scores: a validated scores table, every algorithm on every dataset.
        features: :func:`~.features.features_table` of its datasets (built when None).
        rng: drives the clustered bootstrap.
        reps: bootstrap replicates.
        n_estimators: trees per forest.
        seed: the forests' ``random_state``.
        progress: called ``(done, total)`` after each held-out family and each model's
            bootstrap (``total = num_families + len(MODELS)``).

    Returns:
        ``{"n_datasets", "n_families", "algorithms", "models": {model: {metric: {"mean", "low",
        "high"}}}, "tuned": {model: [{"family", "params"}]}, "folds": [{"held_out_family",
        "train_datasets", "test_datasets"}], "per_dataset": [{"model", "dataset", "family",
        <metrics>}]}``; ``folds`` lists, per held-out family, the datasets every model of that
        fold was fit (and tuned) on and the ones it was scored on.

    Raises:
        ScoresError: fewer than 3 environment families.
    """
    y_all, datasets, algos = score_matrix(scores)
    feats = features if features is not None else features_table(datasets)
    feats = feats.set_index("dataset").loc[datasets].reset_index()
    fam = feats["family"].to_numpy()
    families = sorted(set(fam))
    if len(families) < 3:
        raise ScoresError(f"leave-one-family-out needs at least 3 environment families; found {families}")
    rows, tuned = [], {m: [] for m in MODELS if m != "global_mean"}
    folds = []
    names = np.asarray(datasets)
    total = len(families) + len(MODELS)
    for k, held in enumerate(families):
        te, tr = fam == held, fam != held
        folds.append({"held_out_family": held, "train_datasets": names[tr].tolist(),
                      "test_datasets": names[te].tolist()})
        enc = _Encoder().fit(feats[tr])
        x_tr, x_te = enc.transform(feats[tr]), enc.transform(feats[te])
        preds = {"global_mean": np.tile(y_all[tr].mean(axis=0), (int(te.sum()), 1))}
        for m in tuned:
            model, params = _fit(m, x_tr, y_all[tr], fam[tr], seed, n_estimators)
            preds[m] = model.predict(x_te)
            tuned[m].append({"family": held, "params": params})
        for m, p in preds.items():
            for i, ds in enumerate(names[te]):
                rows.append({"model": m, "dataset": ds, "family": held,
                             **ranking_metrics(p[i], y_all[te][i], algos)})
        if progress is not None:
            progress(k + 1, total)
    per = pd.DataFrame(rows)
    models = {}
    for k, m in enumerate(MODELS):
        models[m] = _cluster_ci(per[per["model"] == m], rng, reps)
        if progress is not None:
            progress(len(families) + k + 1, total)
    return {"n_datasets": len(datasets), "n_families": len(families), "algorithms": algos,
            "models": models, "tuned": tuned, "folds": folds,
            "per_dataset": per.to_dict(orient="records")}


@dataclass
class Recommendation:
    """A top-3 for one dataset.

    Attributes:
        dataset: the query dataset.
        top3: ``[(algorithm, predicted score, confidence)]``; confidence = the share of the
            ensemble's trees (both forests) whose own top 3 contains the algorithm (1.0 for the
            fallback, which is not a prediction).
        method: ``"ensemble"`` or ``"global_leaderboard"`` (fallback).
        known_fraction: share of the dataset's features that are known.
        reason: why the fallback was used, if it was.
    """

    dataset: str
    top3: list[tuple[str, float, float]]
    method: str
    known_fraction: float
    reason: str = ""


def recommend(scores: pd.DataFrame, dataset: str, *, features: pd.DataFrame | None = None,
              n_estimators: int = 200, seed: int = 0) -> Recommendation:
    """Top-3 algorithms for ``dataset`` from forests fit on every dataset of ``scores`` but it.

    Raises:
        DatasetNotFound: ``dataset`` is not in the catalog.
    """
    from .. import catalog

    name = catalog.get(dataset).dataset
    y, datasets, algos = score_matrix(scores)
    keep = [i for i, d in enumerate(datasets) if d != name]
    y, train = y[keep], [datasets[i] for i in keep]
    feats = features if features is not None else features_table(train + [name])
    feats = feats.set_index("dataset")
    query = feats.loc[[name]].reset_index()
    frac = known_fraction(query.iloc[0])
    mean = y.mean(axis=0)
    if frac < FALLBACK_BELOW:
        order = np.argsort(-mean, kind="stable")[:3]
        return Recommendation(name, [(algos[i], float(mean[i]), 1.0) for i in order],
                              "global_leaderboard", frac,
                              f"only {frac:.0%} of the dataset's features are known "
                              f"(< {FALLBACK_BELOW:.0%})")
    tr = feats.loc[train].reset_index()
    enc = _Encoder().fit(tr)
    x_tr, x_q = enc.transform(tr), enc.transform(query)
    trees, preds = [], []
    for m in ("random_forest", "extra_trees"):
        model = _forest(m, GRID[0], seed, n_estimators).fit(x_tr, y)
        preds.append(model.predict(x_q)[0])
        trees += [t.predict(x_q)[0] for t in model.estimators_]
    pred = np.mean(preds, axis=0)
    order = np.argsort(-pred, kind="stable")[:3]
    tops = [set(np.argsort(-t, kind="stable")[:3]) for t in trees]
    return Recommendation(name, [(algos[i], float(pred[i]), float(np.mean([i in s for s in tops])))
                                 for i in order], "ensemble", frac)

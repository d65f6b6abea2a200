"""Median-transfer defaults: one configuration per algorithm from the best trials of many sweeps.

Pool the top 10% of trials (at least one) of every training dataset's sweep; take each numeric
parameter's median — in log space for log-scaled ones, rounded for integers — and each
categorical's mode (ties go to the earlier choice of the search space). The result is a config
file ``jumpstart-zoo train --config`` accepts: ``{"algorithm", "action_space",
"hyperparameters", "source"}``.

Evaluation protocol: ``k`` folds of held-out datasets; a fold's defaults are built without any
trial of its held-out datasets. Training the defaults on the held-out datasets is the honest
test (``jumpstart-zoo analyze defaults --folds-dir D`` writes each fold's config for that);
offline, :func:`defaults_cv` scores each held-out dataset by its *nearest-trial proxy* — the
score of that dataset's own trial closest to the defaults in the normalized search space —
beside the sweep's median and best trial.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .. import catalog, search_spaces
from .scores import ScoresError
from .sensitivity import trials_table

__all__ = ["median_defaults", "defaults_cv", "write_config"]


def _top_trials(t: pd.DataFrame, top_fraction: float) -> pd.DataFrame:
    keep = []
    for _, g in t.groupby("dataset", sort=True):
        k = max(1, int(math.ceil(top_fraction * len(g))))
        keep.append(g.sort_values("normalized_score", ascending=False).head(k))
    return pd.concat(keep) if keep else t.iloc[:0]


def _select(trials: pd.DataFrame, algorithm: str, action_kind: str) -> pd.DataFrame:
    t = trials_table(trials)
    t = t[t["algorithm"] == algorithm]
    kinds = np.array([catalog.get(d).action_space == action_kind for d in t["dataset"]], dtype=bool)
    return t.loc[kinds]


def median_defaults(trials: pd.DataFrame, algorithm: str, action_kind: str = "continuous", *,
                    top_fraction: float = 0.10, exclude: tuple[str, ...] = ()) -> dict[str, Any]:
    """The median-transfer configuration of ``algorithm`` (``action_kind`` search space).

    Args:
        trials: trial rows (``algorithm, dataset, normalized_score, hyperparameters``).
        algorithm: the algorithm whose trials are pooled.
        action_kind: ``continuous`` or ``discrete`` (which search space, which datasets).
        top_fraction: fraction of each dataset's trials pooled (at least one).
        exclude: datasets whose trials are left out (a fold's held-out datasets).

    Returns:
        The config document (see module docstring); ``source`` lists the training datasets and
        the number of pooled trials.

    Raises:
        ScoresError: no scored trials of the algorithm on any training dataset.
    """
    t = _select(trials, algorithm, action_kind)
    t = t[~t["dataset"].isin(exclude)]
    if t.empty:
        raise ScoresError(f"no scored {action_kind} trials of '{algorithm}' to build defaults from")
    top = _top_trials(t, top_fraction)
    params: dict[str, Any] = {}
    for p in search_spaces.params(algorithm, action_kind):
        vals = [h[p["name"]] for h in top["hyperparameters"] if p["name"] in h]
        if not vals:
            continue
        if p["dist"] == "categorical":
            counts = Counter(vals)
            best = max(counts.values())
            params[p["name"]] = next(c for c in p["choices"] if counts.get(c) == best)
        elif p["dist"] == "loguniform":
            params[p["name"]] = float(np.exp(np.median(np.log(np.asarray(vals, dtype=float)))))
        elif p["dist"] == "int":
            params[p["name"]] = int(round(float(np.median(vals))))
        else:
            params[p["name"]] = float(np.median(vals))
    return {"algorithm": algorithm, "action_space": action_kind, "hyperparameters": params,
            "source": {"rule": f"median (log space for log-scaled) / mode of the top "
                               f"{top_fraction:.0%} trials per dataset",
                       "datasets": sorted(set(t["dataset"])), "pooled_trials": int(len(top))}}


def _unit(p: dict[str, Any], v: Any) -> float:
    """A parameter value mapped to [0, 1] of its search range."""
    if p["dist"] == "categorical":
        n = len(p["choices"])
        return p["choices"].index(v) / (n - 1) if n > 1 else 0.0
    lo, hi, x = float(p["low"]), float(p["high"]), float(v)
    if p["dist"] == "loguniform":
        lo, hi, x = math.log(lo), math.log(hi), math.log(x)
    return (x - lo) / (hi - lo) if hi > lo else 0.0


def defaults_cv(trials: pd.DataFrame, algorithm: str, rng: np.random.Generator, *,
                action_kind: str = "continuous", folds: int = 5,
                top_fraction: float = 0.10) -> dict[str, Any]:
    """k-fold held-out evaluation of median-transfer defaults (nearest-trial proxy).

    Returns:
        ``{"algorithm", "folds": [{"fold", "held_out", "config", "datasets": [{"dataset",
        "proxy_score", "median_score", "best_score"}]}], "mean_proxy_score",
        "mean_median_score", "mean_best_score", "beats_median_rate"}``.

    Raises:
        ScoresError: fewer datasets than folds, or folds < 2.
    """
    t = _select(trials, algorithm, action_kind)
    datasets = sorted(set(t["dataset"]))
    if folds < 2 or len(datasets) < folds:
        raise ScoresError(f"{folds} folds need at least {max(folds, 2)} datasets with trials of "
                          f"'{algorithm}'; found {len(datasets)}")
    order = [datasets[i] for i in rng.permutation(len(datasets))]
    space = search_spaces.params(algorithm, action_kind)
    out_folds, rows = [], []
    for f in range(folds):
        held = sorted(order[f::folds])
        cfg = median_defaults(t, algorithm, action_kind, top_fraction=top_fraction,
                              exclude=tuple(held))
        target = cfg["hyperparameters"]
        per = []
        for ds in held:
            g = t[t["dataset"] == ds]
            dist = [sum((_unit(p, h[p["name"]]) - _unit(p, target[p["name"]])) ** 2
                        for p in space if p["name"] in h and p["name"] in target)
                    for h in g["hyperparameters"]]
            scores = g["normalized_score"].to_numpy(dtype=float)
            row = {"dataset": ds, "proxy_score": float(scores[int(np.argmin(dist))]),
                   "median_score": float(np.median(scores)), "best_score": float(scores.max())}
            per.append(row)
            rows.append(row)
        out_folds.append({"fold": f, "held_out": held, "config": cfg, "datasets": per})
    df = pd.DataFrame(rows)
    return {"algorithm": algorithm, "folds": out_folds,
            "mean_proxy_score": float(df["proxy_score"].mean()),
            "mean_median_score": float(df["median_score"].mean()),
            "mean_best_score": float(df["best_score"].mean()),
            "beats_median_rate": float((df["proxy_score"] > df["median_score"]).mean())}


def write_config(doc: dict[str, Any], path: str | Path) -> Path:
    """Write a defaults config (JSON) that ``jumpstart-zoo train --config`` reads."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return path

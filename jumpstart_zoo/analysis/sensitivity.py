"""Which hyperparameters matter: Spearman |ρ| of each parameter against trial score.

Per (algorithm, dataset) sweep, every parameter of the study's search space is encoded —
log-scaled ones (``loguniform``) as ``log(value)``, categorical ones by the rank of their value in
the space's choice list, the rest as is — and correlated with the trials' normalized scores
(Spearman). Its *share* is ``|ρ_h| / Σ_j |ρ_j|`` over that sweep's parameters. Medians across
datasets summarize an algorithm; the top-k cumulative share says how much of the total
sensitivity its k most important parameters carry.

A parameter that is constant within a sweep gets ρ = 0 (it cannot explain anything there); a
sweep with fewer than ``min_trials`` scored trials, or whose ρ are all 0, is left out (and
listed under ``skipped``).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pandas as pd

from .. import catalog, search_spaces
from .scores import ScoresError

__all__ = ["encode", "hyperparameter_sensitivity", "trials_table"]


def encode(p: dict[str, Any], value: Any) -> float:
    """One parameter value as a number: log for log-scaled, choice rank for categorical."""
    if p["dist"] == "categorical":
        try:
            return float(p["choices"].index(value))
        except ValueError:
            raise ScoresError(f"hyperparameter '{p['name']}' = {value!r} is not one of "
                              f"{p['choices']}") from None
    v = float(value)
    if p["dist"] == "loguniform":
        if v <= 0:
            raise ScoresError(f"hyperparameter '{p['name']}' = {value!r}: log-scaled, must be > 0")
        return math.log(v)
    return v


def trials_table(trials: pd.DataFrame) -> pd.DataFrame:
    """Normalize a trials table: ``hyperparameters`` parsed from JSON, unscored rows dropped.

    Raises:
        ScoresError: a required column is missing.
    """
    need = ["algorithm", "dataset", "normalized_score", "hyperparameters"]
    missing = [c for c in need if c not in trials.columns]
    if missing:
        raise ScoresError(f"trials: missing column(s) {missing}; need {need}")
    out = trials.dropna(subset=["normalized_score"]).copy()
    out["hyperparameters"] = [h if isinstance(h, dict) else json.loads(h or "{}")
                              for h in out["hyperparameters"]]
    return out.reset_index(drop=True)


def hyperparameter_sensitivity(trials: pd.DataFrame, *, min_trials: int = 5,
                               top_k: int = 3) -> dict[str, Any]:
    """Spearman |ρ| and shares per sweep, medians per algorithm, top-k cumulative share.

    Args:
        trials: ``algorithm, dataset, normalized_score, hyperparameters`` rows (one per trial).
        min_trials: sweeps with fewer scored trials are skipped.
        top_k: k of the cumulative share.

    Returns:
        ``{"per_dataset": [{"algorithm", "dataset", "param", "rho", "abs_rho", "share",
        "n_trials"}], "summary": {algorithm: [{"param", "median_abs_rho", "median_share",
        "n_datasets"}] (most important first)}, "top_k": k, "top_k_share": {algorithm: float},
        "skipped": [{"algorithm", "dataset", "reason"}]}``.
    """
    from scipy.stats import spearmanr

    t = trials_table(trials)
    rows, skipped = [], []
    for (algo, ds), g in t.groupby(["algorithm", "dataset"], sort=True):
        if len(g) < min_trials:
            skipped.append({"algorithm": algo, "dataset": ds,
                            "reason": f"{len(g)} scored trials < {min_trials}"})
            continue
        space = search_spaces.params(algo, catalog.get(ds).action_space)
        y = g["normalized_score"].to_numpy(dtype=float)
        rhos = {}
        for p in space:
            vals = [h.get(p["name"]) for h in g["hyperparameters"]]
            if any(v is None for v in vals):
                continue  # not sampled in this sweep (fixed by the user)
            x = np.array([encode(p, v) for v in vals])
            if np.ptp(x) == 0 or np.ptp(y) == 0:
                rhos[p["name"]] = 0.0
            else:
                rho = spearmanr(x, y).statistic
                rhos[p["name"]] = 0.0 if not np.isfinite(rho) else float(rho)
        total = sum(abs(r) for r in rhos.values())
        if total == 0:
            skipped.append({"algorithm": algo, "dataset": ds, "reason": "every |rho| is 0"})
            continue
        for name, rho in rhos.items():
            rows.append({"algorithm": algo, "dataset": ds, "param": name, "rho": rho,
                         "abs_rho": abs(rho), "share": abs(rho) / total, "n_trials": len(g)})
    per = pd.DataFrame(rows, columns=["algorithm", "dataset", "param", "rho", "abs_rho", "share",
                                      "n_trials"])
    summary, top = {}, {}
    for algo, g in per.groupby("algorithm", sort=True):
        med = (g.groupby("param").agg(median_abs_rho=("abs_rho", "median"),
                                      median_share=("share", "median"),
                                      n_datasets=("dataset", "nunique"))
               .sort_values("median_share", ascending=False).reset_index())
        summary[algo] = med.to_dict(orient="records")
        shares = med["median_share"].to_numpy()
        top[algo] = float(shares[:top_k].sum() / shares.sum()) if shares.sum() > 0 else 0.0
    return {"per_dataset": per.to_dict(orient="records"), "summary": summary, "top_k": top_k,
            "top_k_share": top, "skipped": skipped}

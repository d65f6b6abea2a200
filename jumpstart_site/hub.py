"""The zoo's index of datasets and algorithms: what the home page links, computed once per manifest.

Per dataset: its policies, its algorithms ranked by the dataset-level score (mean of the top
25% of sweep trials, :func:`jumpstart_zoo.analysis.scores.dataset_scores`; algorithms without
an evaluated trial rank after, by name), and its **strongest baseline**: the ``best`` policy
(:meth:`jumpstart_zoo.Registry.resolve`'s rule) of the first-ranked algorithm that has one.
Per algorithm: its policies and, on each dataset, its score, its rank there and its best policy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import pandas as pd
import pyarrow as pa

from jumpstart_zoo import catalog

from .urls import algorithm_url, dataset_url, policy_url

__all__ = ["ZooHub", "rank_key"]

_COLUMNS = ["policy_id", "algorithm", "dataset", "aliases", "normalized_score"]


def rank_key(algorithm: str, score: float | None) -> tuple[int, float, str]:
    """Sort key of an algorithm on a dataset: scored ones first, higher score first, then name."""
    if score is None or not math.isfinite(score):
        return (1, 0.0, algorithm)
    return (0, -score, algorithm)


def _best_policies(frame: pd.DataFrame) -> dict[tuple[str, str], tuple[str, float | None]]:
    """``{(algorithm, dataset): (policy id, its score)}`` by the registry's ``best`` rule.

    The first row (manifest order) tagged ``best``; else the highest normalized score (ties:
    the smallest id); no entry without either.
    """
    out: dict[tuple[str, str], tuple[str, float | None]] = {}
    if frame.empty:
        return out
    scored = frame[frame["normalized_score"].notna()].sort_values(
        ["normalized_score", "policy_id"], ascending=[False, True], kind="stable")
    for r in scored.drop_duplicates(["algorithm", "dataset"]).itertuples(index=False):
        out[(r.algorithm, r.dataset)] = (r.policy_id, float(r.normalized_score))
    tagged = frame[[a is not None and "best" in list(a) for a in frame["aliases"]]]
    for r in tagged.drop_duplicates(["algorithm", "dataset"]).itertuples(index=False):
        score = None if pd.isna(r.normalized_score) else float(r.normalized_score)
        out[(r.algorithm, r.dataset)] = (r.policy_id, score)
    return out


@dataclass
class ZooHub:
    """Datasets and algorithms of one manifest (published rows) with their rankings.

    Args:
        published: the manifest's published rows (at least :data:`_COLUMNS`).
        scores: dataset-level scores (``dataset, algorithm, score, n_trials``) or None.
    """

    published: pa.Table
    scores: pd.DataFrame | None
    datasets: list[dict[str, Any]] = field(init=False)
    algorithms: list[dict[str, Any]] = field(init=False)

    def __post_init__(self) -> None:
        frame = self.published.select(_COLUMNS).to_pandas()
        best = _best_policies(frame)
        counts = frame.groupby(["algorithm", "dataset"]).size().to_dict()
        score_of: dict[tuple[str, str], tuple[float, int]] = {}
        if self.scores is not None:
            for r in self.scores.itertuples(index=False):
                score_of[(r.algorithm, r.dataset)] = (float(r.score), int(r.n_trials))
        per_dataset: dict[str, list[str]] = {}
        for algo, ds in counts:
            per_dataset.setdefault(ds, []).append(algo)
        self.datasets = []
        ranks: dict[tuple[str, str], tuple[int, int]] = {}
        for ds in sorted(per_dataset):
            algos = sorted(per_dataset[ds], key=lambda a: rank_key(a, score_of.get((a, ds), (None,))[0]))
            for i, a in enumerate(algos):
                ranks[(a, ds)] = (i + 1, len(algos))
            strongest = None
            for a in algos:
                if (a, ds) in best:
                    pid, score = best[(a, ds)]
                    strongest = {"algorithm": a, "policy_id": pid, "url": policy_url(pid),
                                 "normalized_score": score,
                                 "dataset_score": score_of.get((a, ds), (None,))[0]}
                    break
            entry = catalog.get(ds)
            self.datasets.append({
                "dataset": ds, "url": dataset_url(ds), "minari_id": entry.minari_id,
                "collection": entry.collection, "expert_source": entry.expert_source,
                "action_space": entry.action_space,
                "policies": int(sum(counts[(a, ds)] for a in algos)),
                "algorithms": algos, "strongest": strongest})
        per_algo: dict[str, list[str]] = {}
        for algo, ds in counts:
            per_algo.setdefault(algo, []).append(ds)
        self.algorithms = []
        for algo in sorted(per_algo):
            rows = []
            for ds in sorted(per_algo[algo]):
                score, n_trials = score_of.get((algo, ds), (None, 0))
                rank, of = ranks[(algo, ds)]
                pid, best_score = best.get((algo, ds), (None, None))
                rows.append({"dataset": ds, "url": dataset_url(ds), "dataset_score": score,
                             "n_trials": n_trials, "rank": rank, "of": of,
                             "policies": int(counts[(algo, ds)]),
                             "best": None if pid is None else {"policy_id": pid, "url": policy_url(pid),
                                                               "normalized_score": best_score}})
            self.algorithms.append({"algorithm": algo, "url": algorithm_url(algo),
                                    "policies": sum(r["policies"] for r in rows),
                                    "datasets": len(rows),
                                    "first_places": sum(1 for r in rows if r["rank"] == 1
                                                        and r["dataset_score"] is not None),
                                    "per_dataset": rows})

    def dataset(self, name: str) -> dict[str, Any] | None:
        """The index line of one dataset (None: no published policy on it)."""
        return next((d for d in self.datasets if d["dataset"] == name), None)

    def algorithm(self, name: str) -> dict[str, Any] | None:
        """The index line of one algorithm, with its per-dataset rows (None: no policy)."""
        return next((a for a in self.algorithms if a["algorithm"] == name), None)

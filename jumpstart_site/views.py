"""The data of every page, as JSON-able dicts: the HTML pages render them, ``/api/...`` returns them.

Inputs are already validated (:mod:`jumpstart_site.params`); every value shown comes from the
zoo's validated manifest, its verified files, or the analysis library. Values are exact; the
pages round them (:mod:`jumpstart_site.templating`). A policy page's data is
:func:`jumpstart_site.policy_view.policy`.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from typing import Any
from urllib.parse import quote, urlencode

import numpy as np

from jumpstart_zoo.catalog import DatasetEntry

from .hub import rank_key
from .intervals import score_ci
from .paging import page_body, page_slice
from .policy_view import iso, load_snippet, policy
from .search import SearchQuery
from .state import Site
from .summary import records
from .urls import algorithm_url, policy_url

__all__ = ["home", "datasets", "dataset", "algorithms", "algorithm", "policy", "search", "policy_url",
           "p95_row", "alias_row"]

_DATASET_COLUMNS = ["policy_id", "algorithm", "selector", "selector_kind", "trial", "seed", "aliases",
                    "normalized_score", "hyperparameters"]


def _contrib_results(site: Site, **kw: Any) -> list[dict[str, Any]]:
    from .contrib_views import results

    with site.sessions() as s:
        return results(s, **kw)


def _algorithm_line(a: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in a.items() if k != "per_dataset"}


def home(site: Site, group: str) -> dict[str, Any]:
    """Counts, every dataset (with its strongest baseline) and algorithm, the leaderboard."""
    summary = site.summary()
    board = summary.board(group)
    hub = summary.hub()
    counts = {**summary.counts, "site_verified_results": site.verified_results()}
    return {"counts": counts, "group": group, "verified": _contrib_results(site, tier="verified")[:10],
            "datasets": hub.datasets, "algorithms": [_algorithm_line(a) for a in hub.algorithms],
            "bootstrap": {"reps": summary.reps, "confidence": 0.95, "seed": 0,
                          "dataset_score": "mean of the top 25% of trials"},
            "leaderboard": [{**r, "algorithm_url": algorithm_url(r["algorithm"])} for r in records(board)],
            "plot": f"/plots/leaderboard.svg?group={group}" if not board.empty else None}


def datasets(site: Site, page: int, per_page: int) -> dict[str, Any]:
    """One page of the dataset index (by name): policies, ranked algorithms, strongest baseline."""
    lines = site.summary().hub().datasets
    return page_body("datasets", lines[page_slice(page, per_page)], len(lines), page, per_page)


def algorithms(site: Site, page: int, per_page: int) -> dict[str, Any]:
    """One page of the algorithm index (by name): policies, datasets, first places."""
    lines = [_algorithm_line(a) for a in site.summary().hub().algorithms]
    return page_body("algorithms", lines[page_slice(page, per_page)], len(lines), page, per_page)


def algorithm(site: Site, name: str) -> dict[str, Any]:
    """One algorithm on every dataset it has policies on: score, rank there, best policy.

    Raises:
        NotFound: the zoo has no published policy of ``name``.
    """
    from .errors import NotFound

    line = site.summary().hub().algorithm(name)
    if line is None:
        raise NotFound("algorithm", name, [a["algorithm"] for a in site.summary().hub().algorithms],
                       reason="no published policy of it in this zoo")
    return {**line, "search_url": "/search?" + urlencode({"algorithm": name})}


def p95_row(trials: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The evaluated trial at the 95th percentile of score, nearest rank.

    The rule of :func:`jumpstart_zoo.train.baselines.p95_trial`, over rows already in hand.
    """
    rows = sorted((r for r in trials if r["selector_kind"] == "trial" and r["normalized_score"] is not None),
                  key=lambda r: (r["normalized_score"], -r["trial"]))
    if not rows:
        return None
    return rows[max(1, math.ceil(0.95 * len(rows))) - 1]


def _brief(row: dict[str, Any] | None) -> dict[str, Any] | None:
    if row is None:
        return None
    return {"policy_id": row["policy_id"], "url": policy_url(row["policy_id"]),
            "normalized_score": iso(row["normalized_score"]),
            "hyperparameters": json.loads(row["hyperparameters"])}


def _quantiles(scores: list[float]) -> dict[str, float] | None:
    """Min, quartiles and max of a dataset's trial scores (None: no evaluated trial)."""
    if not scores:
        return None
    q = np.quantile(np.asarray(scores, dtype=float), [0, 0.25, 0.5, 0.75, 1])
    return dict(zip(("min", "q1", "median", "q3", "max"), (float(v) for v in q), strict=True))


def alias_row(rows: list[dict[str, Any]], alias: str) -> dict[str, Any] | None:
    """The row an alias of one algorithm and dataset resolves to, among its published rows.

    The rule of :meth:`jumpstart_zoo.Registry.resolve`: the first row carrying the alias; for
    ``best`` without one, the highest normalized score (ties: the smallest id).
    """
    for r in rows:
        if alias in (r["aliases"] or []):
            return r
    scored = [r for r in rows if r["normalized_score"] is not None]
    if alias != "best" or not scored:
        return None
    return min(scored, key=lambda r: (-r["normalized_score"], r["policy_id"]))


def _algorithm_on(site: Site, algo: str, dataset_name: str, rows: list[dict[str, Any]],
                  score: float | None) -> dict[str, Any]:
    trial_scores = sorted(r["normalized_score"] for r in rows
                          if r["selector_kind"] == "trial" and r["normalized_score"] is not None)
    best = alias_row(rows, "best")
    baseline = alias_row(rows, "p95")
    p95 = p95_row(rows)
    load_id = f"{algo}/{dataset_name}/p95" if baseline else (p95 or {}).get("policy_id")
    return {
        "algorithm": algo, "algorithm_url": algorithm_url(algo), "policies": len(rows),
        "dataset_score": score, "n_trials": len(trial_scores),
        "trial_scores": _quantiles(trial_scores),
        # the dataset-level score's seeded 95% bootstrap interval over these trials
        "score_ci": score_ci(trial_scores, site.bootstrap_reps),
        "best": _brief(best), "p95_trial": _brief(p95), "p95_baseline": _brief(baseline),
        "snippet": {
            "load": load_snippet(load_id) if load_id else None,
            "retrain": (f"jumpstart-zoo retrain-p95 --algorithm {algo} --dataset {dataset_name} "
                        "--seeds 5") if p95 else None,
        },
    }


def dataset(site: Site, entry: DatasetEntry) -> dict[str, Any]:
    """A dataset's ranking of algorithms, then per algorithm its details, in the ranking's order.

    ``ranking`` rows: ``rank``, ``algorithm``, ``dataset_score`` (mean of the top 25% of its
    trials) with ``score_ci``, ``best`` and ``p95`` policy (the retrained p95 baseline when there
    is one, else the p95 trial; ``p95_kind`` says which), ``n_trials``. ``algorithms`` holds the
    same algorithms, in the same order, with their details; the trial plot draws them so too.
    """
    table = site.index().rows(SearchQuery(dataset=(entry.dataset,)), _DATASET_COLUMNS)
    scores = site.summary().dataset_scores_of(entry.dataset)
    by_algo: dict[str, list[dict[str, Any]]] = {}
    for r in table.to_pylist():
        by_algo.setdefault(r["algorithm"], []).append(r)
    order = sorted(by_algo, key=lambda a: rank_key(a, scores.get(a, {}).get("score")))
    details = [_algorithm_on(site, a, entry.dataset, by_algo[a], scores.get(a, {}).get("score"))
               for a in order]
    ranking = []
    for i, a in enumerate(details):
        p95 = a["p95_baseline"] or a["p95_trial"]
        ranking.append({"rank": i + 1, "algorithm": a["algorithm"], "algorithm_url": a["algorithm_url"],
                        "dataset_score": a["dataset_score"], "score_ci": a["score_ci"],
                        "best": a["best"], "p95": p95,
                        "p95_kind": ("baseline" if a["p95_baseline"] else "trial") if p95 else None,
                        "n_trials": a["n_trials"], "policies": a["policies"]})
    plot = f"/plots/datasets/{quote(entry.dataset, safe='')}/trials.svg"
    line = site.summary().hub().dataset(entry.dataset)
    return {"dataset": asdict(entry), "strongest": line["strongest"] if line else None,
            "ranking": ranking, "algorithms": details,
            "results": _contrib_results(site, dataset=entry.dataset),
            "search_url": "/search?" + urlencode({"dataset": entry.dataset}),
            "trials_plot": plot if any(a["n_trials"] for a in details) else None}


def search(site: Site, q: SearchQuery) -> dict[str, Any]:
    """One page of search results, each row with its page URL."""
    page = site.index().search(q).to_dict()
    for r in page["rows"]:
        r["url"] = policy_url(r["policy_id"])
    return page


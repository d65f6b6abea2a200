"""The data of every page, as JSON-able dicts: the HTML pages render them, ``/api/...`` returns them.

Inputs are already validated (:mod:`jumpstart_site.params`); every value shown comes from the
zoo's validated manifest, its verified files, or the analysis library.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from typing import Any
from urllib.parse import quote, urlencode

import numpy as np
import pyarrow.compute as pc

from jumpstart_zoo.catalog import DatasetEntry
from jumpstart_zoo.ids import PolicyId, parse_policy_id
from jumpstart_zoo.manifest.schema import ARTIFACT_FILES

from .analyze import mcap_log, score_ci
from .search import SearchQuery
from .state import Site
from .summary import records

__all__ = ["home", "dataset", "policy", "search", "policy_url", "p95_row", "alias_row"]

_DATASET_COLUMNS = ["policy_id", "algorithm", "selector", "selector_kind", "trial", "seed", "aliases",
                    "normalized_score", "hyperparameters"]
#: Manifest fields shown on a policy page (the rest stays in the JSON's ``row``).
POLICY_FIELDS = ["algorithm", "dataset", "minari_id", "collection", "expert_source", "action_space",
                 "selector", "trial", "seed", "aliases", "backend", "search", "study", "gradient_steps",
                 "epochs", "wall_time_s", "normalized_score", "return_mean", "return_std",
                 "n_episodes", "protocol_id", "dataset_sha256", "code_commit", "created_at"]


def policy_url(policy_id: str) -> str:
    """The page of a policy id (each segment percent-quoted)."""
    return "/policies/" + "/".join(quote(p, safe="") for p in policy_id.split("/"))


def _clean(v: Any) -> Any:
    if hasattr(v, "isoformat"):
        return v.isoformat()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def home(site: Site, group: str) -> dict[str, Any]:
    """Counts and the leaderboard of the zoo's trials grouped by ``group``."""
    summary = site.summary()
    board = summary.board(group)
    counts = {**summary.counts, "site_verified_results": site.verified_results()}
    from .contrib_views import results

    with site.sessions() as s:
        verified = results(s, tier="verified")[:10]
    return {"counts": counts, "group": group, "verified": verified,
            "bootstrap": {"reps": summary.reps, "confidence": 0.95, "seed": 0,
                          "dataset_score": "mean of the top 25% of trials"},
            "leaderboard": records(board),
            "plot": f"/plots/leaderboard.svg?group={group}" if not board.empty else None}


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
            "normalized_score": _clean(row["normalized_score"]),
            "hyperparameters": json.loads(row["hyperparameters"])}


def dataset(site: Site, entry: DatasetEntry) -> dict[str, Any]:
    """Per algorithm: top-25% score, trial-score spread, best and p95 policies, how to pull them."""
    table = site.index().rows(SearchQuery(dataset=(entry.dataset,)), _DATASET_COLUMNS)
    scores = site.summary().dataset_scores_of(entry.dataset)
    by_algo: dict[str, list[dict[str, Any]]] = {}
    for r in table.to_pylist():
        by_algo.setdefault(r["algorithm"], []).append(r)
    algorithms = []
    for algo in sorted(by_algo):
        rows = by_algo[algo]
        trial_scores = sorted(r["normalized_score"] for r in rows
                              if r["selector_kind"] == "trial" and r["normalized_score"] is not None)
        best = alias_row(rows, "best")
        baseline = alias_row(rows, "p95")
        p95 = p95_row(rows)
        load_id = f"{algo}/{entry.dataset}/p95" if baseline else (p95 or {}).get("policy_id")
        algorithms.append({
            "algorithm": algo, "policies": len(rows),
            "dataset_score": scores.get(algo, {}).get("score"),
            "n_trials": len(trial_scores),
            "trial_scores": _quantiles(trial_scores),
            # the dataset-level score's seeded 95% bootstrap interval over these trials
            "score_ci": score_ci(trial_scores, site.bootstrap_reps),
            "best": _brief(best), "p95_trial": _brief(p95), "p95_baseline": _brief(baseline),
            "snippet": {
                "load": (f'import jumpstart_zoo as jz\npolicy = jz.load("{load_id}")' if load_id else None),
                "retrain": (f"jumpstart-zoo retrain-p95 --algorithm {algo} --dataset {entry.dataset} "
                            "--seeds 5") if p95 else None,
            },
        })
    has_trials = any(a["n_trials"] for a in algorithms)
    from .contrib_views import results

    with site.sessions() as s:
        submitted = results(s, dataset=entry.dataset)
    return {"dataset": asdict(entry), "algorithms": algorithms, "results": submitted,
            "trials_plot": f"/plots/datasets/{quote(entry.dataset)}/trials.svg" if has_trials else None}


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


def policy(site: Site, pid: PolicyId) -> dict[str, Any]:
    """Model card, config, provenance, files (with sha256 and download URLs), evaluations.

    Raises:
        PolicyNotFound, IntegrityError, ArtifactError: as :meth:`jumpstart_zoo.Registry.info`.
    """
    info = site.registry.info(pid)
    card = site.registry.card(info.policy_id)
    url = policy_url(info.policy_id)
    files = [{"name": name, "sha256": info.row[f"{short}_sha256"], "size": info.row[f"{short}_size"],
              "url": f"{url}/files/{quote(name)}"} for short, name in ARTIFACT_FILES.items()]
    evals = site.evaluations()
    mine = evals.filter(pc.equal(evals.column("policy_id"), info.policy_id)).to_pylist()
    evaluations = []
    for e in mine:  # each with its returns plot and how its MCAP log is offered
        q = urlencode({"protocol": e["protocol_id"]})
        evaluations.append({**{k: _clean(v) for k, v in e.items()},
                            "returns_plot": f"/plots{url}/returns.svg?{q}" if e["returns"] else None,
                            "mcap": mcap_log(site, e["mcap_path"], f"{url}/mcap?{q}")})
    row = {k: _clean(v) for k, v in info.row.items()}
    from .contrib_views import policy_tier

    with site.sessions() as s:
        tier = policy_tier(s, info.policy_id, row.get("protocol_id"), site.protocol.id,
                           {e["protocol_id"] for e in mine})
    parsed = parse_policy_id(info.policy_id)
    submission = parsed.number if parsed.kind == "sub" else None
    return {"policy_id": info.policy_id, "requested": str(pid), "url": url,
            "tier": tier, "site_protocol": site.protocol.id, "submission_id": submission,
            "fields": {k: row.get(k) for k in POLICY_FIELDS},
            "hyperparameters": info.config["hyperparameters"], "config": info.config,
            "provenance": info.provenance, "card": card, "files": files,
            "evaluations": evaluations, "row": row}


def search(site: Site, q: SearchQuery) -> dict[str, Any]:
    """One page of search results, each row with its page URL."""
    page = site.index().search(q).to_dict()
    for r in page["rows"]:
        r["url"] = policy_url(r["policy_id"])
    return page

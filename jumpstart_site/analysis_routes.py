"""URLs of the site's analyses: the analyze page's forms, their JSON twins, plots, audit logs.

- ``/analyze`` (page): the paper's table beside the zoo, a subset form and a recommender form;
- ``/api/analyze/subset``, ``/api/analyze/recommend``: the two forms' results as JSON;
- ``/plots/analyze/subset.svg``, ``/plots/datasets/<dataset>/trials.svg``,
  ``/plots/policies/<algorithm>/<dataset>/<selector>/returns.svg?protocol=<id>``: figures drawn
  on the server (:mod:`jumpstart_site.plots`), served as ``image/svg+xml`` under a
  Content-Security-Policy that runs nothing;
- ``/policies/<algorithm>/<dataset>/<selector>/mcap?protocol=<id>``: an evaluation's MCAP log,
  only when it is a file inside the zoo's folder (:func:`jumpstart_site.zoo_files.read_mcap`).

Every input is validated (:mod:`jumpstart_site.params`, :mod:`jumpstart_site.analyze`) before
anything is read; a bad value is one :class:`~jumpstart_site.errors.InvalidQuery` (HTTP 422)
naming it and the valid choices.
"""

from __future__ import annotations

import re
from typing import Annotated, Any

import pyarrow.compute as pc
from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse, Response

from jumpstart_zoo import catalog
from jumpstart_zoo.analysis.features import CATEGORICAL, FEATURES, NUMERIC
from jumpstart_zoo.ids import PolicyId

from . import analyze as an
from . import params, plots, schemas
from .errors import InvalidQuery, NotFound
from .search import SearchQuery
from .state import Site
from .templating import html
from .zoo_files import read_mcap

__all__ = ["router", "evaluation_row", "feature_args"]

router = APIRouter()

_PLOT_HEADERS = {"Content-Security-Policy": "default-src 'none'; style-src 'unsafe-inline'"}
_Multi = Annotated[list[str] | None, Query()]
SourceQ = Annotated[str, Query(description="Scores to analyze: " + " | ".join(an.SOURCES))]
_FORMS = ("subset", "recommend")
_FEATURES_DOC = ("Dataset features as query parameters, each optional (absent: what the catalog "
                 "knows of the dataset; empty: unknown): " + ", ".join(FEATURES) + ".")


def _feature_doc(name: str) -> str:
    if name in an.CATEGORY_CHOICES:
        return f"dataset feature {name}: one of " + ", ".join(an.CATEGORY_CHOICES[name]) + " (empty: unknown)"
    lo, hi, whole = an.NUMERIC_RANGES[name]
    return f"dataset feature {name}: a {'whole ' if whole else ''}number in {lo:g}..{hi:g} (empty: unknown)"


#: The features as OpenAPI query parameters (the handler reads them from the query string).
_FEATURE_PARAMS = {"parameters": [{"name": f, "in": "query", "required": False, "schema": {"type": "string"},
                                   "description": _feature_doc(f)} for f in FEATURES]}


def _site(request: Request) -> Site:
    return request.app.state.site


def feature_args(request: Request) -> dict[str, str | None]:
    """The dataset features a request carries (``{feature: raw text or None}``).

    Raises:
        InvalidQuery: a feature given more than once.
    """
    out: dict[str, str | None] = {}
    for name in FEATURES:
        values = request.query_params.getlist(name)
        if len(values) > 1:
            raise InvalidQuery(name, f"{len(values)} values", "give each feature once")
        out[name] = values[0] if values else None
    return out


def evaluation_row(site: Site, pid: PolicyId, protocol: str | None) -> dict[str, Any]:
    """The evaluation row of a policy (aliases resolve) under ``protocol``.

    Raises:
        PolicyNotFound: no such published policy.
        NotFound: the policy has no recorded evaluation.
        InvalidQuery: ``protocol`` missing or not one the policy was evaluated under (naming those).
    """
    policy_id = site.registry.resolve(pid)["policy_id"]
    evals = site.evaluations()
    rows = evals.filter(pc.equal(evals.column("policy_id"), policy_id)).to_pylist()
    if not rows:
        raise NotFound("evaluation", policy_id, reason="no re-evaluation is recorded for this policy")
    protocols = [r["protocol_id"] for r in rows]
    if protocol is None or protocol == "":
        raise InvalidQuery("protocol", "", "give the protocol id of one of this policy's evaluations",
                           protocols)
    params.choice("protocol", protocol, protocols)
    return rows[protocols.index(protocol)]


def _svg(data: bytes) -> Response:
    return Response(data, media_type="image/svg+xml", headers=_PLOT_HEADERS)


def _suites(site: Site) -> list[dict[str, Any]]:
    """Each source's datasets for the subset form, or why it cannot be analyzed."""
    out = []
    for source in an.SOURCES:
        try:
            scores, left_out = an.suite(site, source)
        except InvalidQuery as exc:
            out.append({"source": source, "datasets": [], "left_out": [], "unavailable": str(exc)})
            continue
        out.append({"source": source, "datasets": sorted(scores["dataset"].unique()),
                    "left_out": left_out, "unavailable": None})
    return out


# ---------------------------------------------------------------- JSON
@router.get("/api/analyze/subset", tags=["api"], response_model=schemas.SubsetBody,
            responses=schemas.errors(422, 500),
            summary="Leaderboard of a subset of datasets and Kendall's τ against the full suite")
def api_subset(request: Request, source: SourceQ = "paper",
               datasets: Annotated[list[str] | None, Query(description="2 or more datasets of the "
                                                           "source's suite (repeat the parameter)")] = None,
               ) -> dict[str, Any]:
    """IQM and optimality gap with 95% CIs on the subset, ranks beside the full suite's, τ of both."""
    return an.subset(_site(request), source, datasets)


@router.get("/api/analyze/recommend", tags=["api"], response_model=schemas.RecommendBody,
            responses=schemas.errors(422, 500),
            summary="Top-3 algorithms with confidence for a dataset's features",
            description=_FEATURES_DOC, openapi_extra=_FEATURE_PARAMS)
@params.allow_query(*FEATURES)
def api_recommend(request: Request, dataset: Annotated[str, Query(description="a catalog dataset: "
                                                                  "held out of the training suite")],
                  source: SourceQ = "paper") -> dict[str, Any]:
    """The recommender's forest ensemble on the given features (global fallback below 35% known)."""
    return an.recommendation(_site(request), source, dataset, feature_args(request))


# ---------------------------------------------------------------- the analyze page
@router.get("/analyze", response_class=HTMLResponse, include_in_schema=False)
@params.allow_query(*FEATURES)
def analyze_page(request: Request, group: str = "collection", form: str | None = None,
                 source: str = "paper", datasets: _Multi = None,
                 dataset: str | None = None) -> HTMLResponse:
    """The paper's table beside the zoo; the subset and recommender forms and their results."""
    site = _site(request)
    group = params.choice("group", group, params.LEADERBOARD_GROUPS)
    if form is not None:
        form = params.choice("form", form, _FORMS)
    data = an.analyze(site, group)
    picked = an.subset(site, source, datasets) if form == "subset" else None
    rec = None
    if form == "recommend" and dataset:
        rec = an.recommendation(site, source, dataset, feature_args(request))
    return html(request, "analyze.html", {
        "data": data, "groups": params.LEADERBOARD_GROUPS, "suites": _suites(site),
        "subset": picked, "rec": rec, "rec_source": source if form == "recommend" else "paper",
        "all_datasets": catalog.names(), "categorical": {c: an.CATEGORY_CHOICES[c] for c in CATEGORICAL},
        "numeric": {n: an.NUMERIC_RANGES[n] for n in NUMERIC}, "sources": an.SOURCES})


# ---------------------------------------------------------------- plots
@router.get("/plots/analyze/subset.svg", include_in_schema=False)
def subset_plot(request: Request, source: str = "paper", datasets: _Multi = None) -> Response:
    """The subset's leaderboard, drawn by the analysis library."""
    return _svg(plots.leaderboard_svg(an.subset_board(_site(request), source, datasets)))


@router.get("/plots/datasets/{dataset}/trials.svg", include_in_schema=False)
def trials_plot(request: Request, dataset: str) -> Response:
    """Each algorithm's distribution of trial scores on one dataset (one marker per trial).

    Algorithms are drawn in the dataset page's ranking order, the first on top.
    """
    entry = params.dataset_entry(dataset)
    site = _site(request)
    table = site.index().rows(SearchQuery(dataset=(entry.dataset,)),
                              ["algorithm", "selector_kind", "normalized_score"])
    found: dict[str, list[float]] = {}
    for r in table.to_pylist():
        if r["selector_kind"] == "trial" and r["normalized_score"] is not None:
            found.setdefault(r["algorithm"], []).append(r["normalized_score"])
    if not found:
        raise NotFound("plot", entry.dataset, reason="no evaluated sweep trial on this dataset")
    line = site.summary().hub().dataset(entry.dataset)
    order = [a for a in (line["algorithms"] if line else sorted(found)) if a in found]
    return _svg(plots.trial_scores_svg({a: found[a] for a in order}, entry.dataset))


@router.get("/plots/policies/{algorithm}/{dataset}/{selector}/returns.svg", include_in_schema=False)
def returns_plot(request: Request, algorithm: str, dataset: str, selector: str,
                 protocol: str | None = None) -> Response:
    """The per-episode returns of one recorded evaluation of a policy."""
    row = evaluation_row(_site(request), params.policy_id(algorithm, dataset, selector), protocol)
    if not row["returns"]:
        raise NotFound("plot", row["protocol_id"], reason="the evaluation recorded no episode")
    title = f"{row['policy_id']} under {row['protocol_id'][:80]}: {len(row['returns'])} episodes"
    return _svg(plots.episode_returns_svg(row["returns"], row["seeds"], title))


# ---------------------------------------------------------------- audit logs
@router.get("/policies/{algorithm}/{dataset}/{selector}/mcap", include_in_schema=False)
def mcap_download(request: Request, algorithm: str, dataset: str, selector: str,
                  protocol: str | None = None) -> Response:
    """An evaluation's MCAP audit log, when it is a file inside the zoo (with its sha256)."""
    site = _site(request)
    row = evaluation_row(site, params.policy_id(algorithm, dataset, selector), protocol)
    data, sha = read_mcap(site, row["mcap_path"])
    name = re.sub(r"[^A-Za-z0-9._-]", "_", f"{row['policy_id']}-{row['protocol_id']}")[:120]
    return Response(data, media_type="application/octet-stream", headers={
        "Content-Disposition": f'attachment; filename="{name}.mcap"', "X-Content-SHA256": sha,
        "X-Policy-Id": row["policy_id"], "X-Content-Type-Options": "nosniff"})

"""The JSON API under ``/api``: the data of every page, each route with its response model.

Every handler validates its inputs with :mod:`jumpstart_site.params` before it reads anything;
a path segment only ever selects among known names, never a file. Lists are paged one way
(:mod:`jumpstart_site.paging`); an unknown query parameter is a 422
(:func:`jumpstart_site.params.reject_unknown_query`, app-wide). The HTML pages are
:mod:`jumpstart_site.pages`.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request

from . import params, schemas, views
from .deps import site_of
from .paging import PageQ, PerPageQ
from .search import ORDERS, SORTS, STATUSES

__all__ = ["api_router", "GroupQ", "Multi", "search_args"]

api_router = APIRouter(prefix="/api", tags=["api"])

GroupQ = Annotated[str, Query(description="Leaderboard grouping: " + ", ".join(params.LEADERBOARD_GROUPS))]
Multi = Annotated[list[str] | None, Query()]
_E = schemas.errors


def search_args(algorithm: list[str] | None, dataset: list[str] | None, collection: list[str] | None,
                expert_source: list[str] | None, status: str, min_score: str | None,
                max_score: str | None, sort: str, order: str, page: int, per_page: int) -> dict[str, Any]:
    """The search's raw parameters as :func:`jumpstart_site.params.search_query` takes them."""
    return {"algorithm": algorithm, "dataset": dataset, "collection": collection,
            "expert_source": expert_source, "status": status, "min_score": min_score,
            "max_score": max_score, "sort": sort, "order": order, "page": page, "per_page": per_page}


@api_router.get("/home", response_model=schemas.HomeBody, responses=_E(422, 500),
                summary="Counts, every dataset (with its strongest baseline) and algorithm, the "
                        "leaderboard (IQM, optimality gap, 95% CIs)")
def api_home(request: Request, group: GroupQ = "action_space") -> dict[str, Any]:
    """The home page's data."""
    return views.home(site_of(request), params.choice("group", group, params.LEADERBOARD_GROUPS))


@api_router.get("/datasets", response_model=schemas.DatasetsPage, responses=_E(422, 500),
                summary="The dataset index: policies, ranked algorithms, strongest baseline (paged)")
def api_datasets(request: Request, page: PageQ = 1, per_page: PerPageQ = 50) -> dict[str, Any]:
    """Datasets with published policies, by name."""
    return views.datasets(site_of(request), page, per_page)


@api_router.get("/datasets/{dataset}", response_model=schemas.DatasetBody, responses=_E(404, 422, 500),
                summary="A dataset's ranking (score with CI, best and p95 policies, trials), then "
                        "each algorithm's details")
def api_dataset(request: Request, dataset: str) -> dict[str, Any]:
    """A dataset page's data."""
    return views.dataset(site_of(request), params.dataset_entry(dataset))


@api_router.get("/algorithms", response_model=schemas.AlgorithmsPage, responses=_E(422, 500),
                summary="The algorithm index: policies, datasets, first places (paged)")
def api_algorithms(request: Request, page: PageQ = 1, per_page: PerPageQ = 50) -> dict[str, Any]:
    """Algorithms with published policies, by name."""
    return views.algorithms(site_of(request), page, per_page)


@api_router.get("/algorithms/{algorithm}", response_model=schemas.AlgorithmBody,
                responses=_E(404, 422, 500),
                summary="An algorithm on each of its datasets: score, rank there, best policy")
def api_algorithm(request: Request, algorithm: str) -> dict[str, Any]:
    """An algorithm page's data."""
    return views.algorithm(site_of(request), algorithm[:100])


@api_router.get("/policies/{algorithm}/{dataset}/{selector}", response_model=schemas.PolicyBody,
                responses=_E(404, 422, 500),
                summary="A policy: files (each verified), tier, score with its CI, videos, "
                        "evaluations, card, config")
def api_policy(request: Request, algorithm: str, dataset: str, selector: str) -> dict[str, Any]:
    """A policy page's data (every file read back and checked against the manifest)."""
    return views.policy(site_of(request), params.policy_id(algorithm, dataset, selector))


@api_router.get("/search", response_model=schemas.SearchBody, responses=_E(422, 500),
                summary="Filter, sort and paginate the zoo's policies")
def api_search(
    request: Request,
    algorithm: Multi = None, dataset: Multi = None, collection: Multi = None,
    expert_source: Multi = None,
    status: Annotated[str, Query(description=" | ".join(STATUSES))] = "published",
    min_score: Annotated[str | None, Query(description="finite number")] = None,
    max_score: Annotated[str | None, Query(description="finite number")] = None,
    sort: Annotated[str, Query(description=" | ".join(SORTS))] = "score",
    order: Annotated[str, Query(description=" | ".join(ORDERS))] = "desc",
    page: PageQ = 1, per_page: PerPageQ = 50,
) -> dict[str, Any]:
    """One page of matching policies."""
    q = params.search_query(**search_args(algorithm, dataset, collection, expert_source, status,
                                          min_score, max_score, sort, order, page, per_page))
    return views.search(site_of(request), q)


@api_router.get("/analyze", response_model=schemas.AnalyzeBody, responses=_E(422, 500),
                summary="The paper's leaderboard beside the zoo's, and per-dataset differences")
def api_analyze(request: Request, group: GroupQ = "collection") -> dict[str, Any]:
    """The analyze page's data."""
    from .analyze import analyze

    return analyze(site_of(request), params.choice("group", group, params.LEADERBOARD_GROUPS))

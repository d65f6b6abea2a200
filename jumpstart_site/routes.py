"""URLs: each page at a real address, and the same data as JSON under ``/api``.

Every handler validates its inputs with :mod:`jumpstart_site.params` before it reads anything;
a path segment only ever selects among known names, never a file.
"""

from __future__ import annotations

from typing import Annotated, Any
from urllib.parse import urlencode

from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse, Response

from . import params, views
from .app import html
from .downloads import MEDIA_TYPES, read_verified
from .errors import NotFound
from .search import MAX_PER_PAGE, ORDERS, SORTS, STATUSES
from .state import Site

__all__ = ["api_router", "page_router"]

api_router = APIRouter(prefix="/api", tags=["api"])
page_router = APIRouter(include_in_schema=False)

GroupQ = Annotated[str, Query(description="Leaderboard grouping: " + ", ".join(params.LEADERBOARD_GROUPS))]
_Multi = Annotated[list[str] | None, Query()]


def _site(request: Request) -> Site:
    return request.app.state.site


def _search_args(algorithm: list[str] | None, dataset: list[str] | None, collection: list[str] | None,
                 expert_source: list[str] | None, status: str, min_score: str | None,
                 max_score: str | None, sort: str, order: str, page: int, per_page: int) -> dict[str, Any]:
    return {"algorithm": algorithm, "dataset": dataset, "collection": collection,
            "expert_source": expert_source, "status": status, "min_score": min_score,
            "max_score": max_score, "sort": sort, "order": order, "page": page, "per_page": per_page}


# ---------------------------------------------------------------- JSON
@api_router.get("/home", summary="Counts and the leaderboard (IQM, optimality gap, 95% CIs)")
def api_home(request: Request, group: GroupQ = "action_space") -> dict[str, Any]:
    """The home page's data."""
    return views.home(_site(request), params.choice("group", group, params.LEADERBOARD_GROUPS))


@api_router.get("/datasets/{dataset}", summary="Per-algorithm scores, best and p95 policies of a dataset")
def api_dataset(request: Request, dataset: str) -> dict[str, Any]:
    """A dataset page's data."""
    return views.dataset(_site(request), params.dataset_entry(dataset))


@api_router.get("/policies/{algorithm}/{dataset}/{selector}", summary="A policy: card, config, files")
def api_policy(request: Request, algorithm: str, dataset: str, selector: str) -> dict[str, Any]:
    """A policy page's data (files verified against the manifest)."""
    return views.policy(_site(request), params.policy_id(algorithm, dataset, selector))


@api_router.get("/search", summary="Filter, sort and paginate the zoo's policies")
def api_search(
    request: Request,
    algorithm: _Multi = None, dataset: _Multi = None, collection: _Multi = None,
    expert_source: _Multi = None,
    status: Annotated[str, Query(description=" | ".join(STATUSES))] = "published",
    min_score: Annotated[str | None, Query(description="finite number")] = None,
    max_score: Annotated[str | None, Query(description="finite number")] = None,
    sort: Annotated[str, Query(description=" | ".join(SORTS))] = "score",
    order: Annotated[str, Query(description=" | ".join(ORDERS))] = "desc",
    page: Annotated[int, Query(ge=1, le=1_000_000)] = 1,
    per_page: Annotated[int, Query(ge=1, le=MAX_PER_PAGE)] = 50,
) -> dict[str, Any]:
    """One page of matching policies."""
    q = params.search_query(**_search_args(algorithm, dataset, collection, expert_source, status,
                                           min_score, max_score, sort, order, page, per_page))
    return views.search(_site(request), q)


@api_router.get("/analyze", summary="The paper's leaderboard beside the zoo's, and per-dataset differences")
def api_analyze(request: Request, group: GroupQ = "collection") -> dict[str, Any]:
    """The analyze page's data."""
    from .analyze import analyze

    return analyze(_site(request), params.choice("group", group, params.LEADERBOARD_GROUPS))


# ---------------------------------------------------------------- pages
@page_router.get("/docs", response_class=HTMLResponse)
def docs_page(request: Request) -> HTMLResponse:
    """The API documentation, rendered from the app's OpenAPI document (no script, no CDN)."""
    spec = request.app.openapi()
    ops = []
    for path, methods in sorted(spec["paths"].items()):
        for method, op in sorted(methods.items()):
            rows = []
            for p in op.get("parameters", []):
                schema = p.get("schema", {})
                kinds = [schema["type"]] if "type" in schema else \
                    [s.get("type", "") for s in schema.get("anyOf", [])]
                rows.append({"name": p["name"], "in": p["in"], "required": p.get("required", False),
                             "type": " | ".join(k for k in kinds if k), "default": schema.get("default"),
                             "description": p.get("description", "")})
            ops.append({"method": method.upper(), "path": path, "summary": op.get("summary", ""),
                        "description": op.get("description", ""), "parameters": rows})
    return html(request, "docs.html", {"info": spec["info"], "version": spec["openapi"], "ops": ops})


@page_router.get("/", response_class=HTMLResponse)
def home_page(request: Request, group: str = "action_space") -> HTMLResponse:
    """Home: counts and leaderboards."""
    group = params.choice("group", group, params.LEADERBOARD_GROUPS)
    return html(request, "home.html", {"data": views.home(_site(request), group),
                                       "groups": params.LEADERBOARD_GROUPS})


@page_router.get("/plots/leaderboard.svg")
def leaderboard_plot(request: Request, group: str = "action_space") -> Response:
    """The leaderboard drawn by the analysis library (SVG, served as an image)."""
    group = params.choice("group", group, params.LEADERBOARD_GROUPS)
    svg = _site(request).summary().plot_svg(group)
    if svg is None:
        raise NotFound("plot", group, reason="the zoo has no evaluated trials yet")
    return Response(svg, media_type="image/svg+xml",
                    headers={"Content-Security-Policy": "default-src 'none'; style-src 'unsafe-inline'"})


@page_router.get("/datasets/{dataset}", response_class=HTMLResponse)
def dataset_page(request: Request, dataset: str) -> HTMLResponse:
    """A dataset: each algorithm's score, best and p95 policies, the pull-this-baseline snippet."""
    data = views.dataset(_site(request), params.dataset_entry(dataset))
    return html(request, "dataset.html", {"data": data})


@page_router.get("/policies/{algorithm}/{dataset}/{selector}", response_class=HTMLResponse)
def policy_page(request: Request, algorithm: str, dataset: str, selector: str) -> HTMLResponse:
    """A policy: model card, config, provenance, evaluations, files."""
    data = views.policy(_site(request), params.policy_id(algorithm, dataset, selector))
    return html(request, "policy.html", {"data": data})


@page_router.get("/policies/{algorithm}/{dataset}/{selector}/files/{name}")
def download(request: Request, algorithm: str, dataset: str, selector: str, name: str) -> Response:
    """One artifact file, verified against the manifest's sha256 before it is sent."""
    pid = params.policy_id(algorithm, dataset, selector)
    name = params.artifact_name(name)
    f = read_verified(_site(request).registry, pid, name)
    return Response(f.data, media_type=MEDIA_TYPES[name], headers={
        "Content-Disposition": f'attachment; filename="{name}"',
        "X-Content-SHA256": f.sha256, "X-Policy-Id": f.policy_id,
        "X-Content-Type-Options": "nosniff"})


@page_router.get("/search", response_class=HTMLResponse)
def search_page(
    request: Request,
    algorithm: _Multi = None, dataset: _Multi = None, collection: _Multi = None,
    expert_source: _Multi = None, status: str = "published", min_score: str | None = None,
    max_score: str | None = None, sort: str = "score", order: str = "desc",
    page: Annotated[int, Query(ge=1, le=1_000_000)] = 1,
    per_page: Annotated[int, Query(ge=1, le=MAX_PER_PAGE)] = 50,
) -> HTMLResponse:
    """Search: filters, sort, pages."""
    from jumpstart_zoo import catalog
    from jumpstart_zoo.catalog import COLLECTIONS, EXPERT_SOURCES
    from jumpstart_zoo.ids import ALGORITHMS

    q = params.search_query(**_search_args(algorithm, dataset, collection, expert_source, status,
                                           min_score, max_score, sort, order, page, per_page))
    data = views.search(_site(request), q)
    datasets = _site(request).index().values("dataset") or catalog.names()
    options = {"algorithm": ALGORITHMS, "dataset": datasets,
               "collection": COLLECTIONS, "expert_source": EXPERT_SOURCES, "status": STATUSES,
               "sort": list(SORTS), "order": ORDERS}
    pages = {n: "/search?" + urlencode({**q.to_params(), "page": n}, doseq=True)
             for n in (q.page - 1, q.page + 1) if 1 <= n <= data["pages"]}
    return html(request, "search.html", {"data": data, "q": q, "options": options,
                                         "prev": pages.get(q.page - 1), "next": pages.get(q.page + 1)})

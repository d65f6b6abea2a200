"""The HTML pages: each at a real address, rendering the same data ``/api`` returns (numbers rounded).

- ``/``: every dataset (with its strongest baseline, one click to its policy page) and every
  algorithm, then the leaderboards; ``/datasets`` and ``/algorithms``: the indexes (paged);
- ``/datasets/<dataset>``: the ranking table first, then each algorithm in the same order;
- ``/algorithms/<algorithm>``: the algorithm on each of its datasets;
- ``/policies/<algorithm>/<dataset>/<selector>``: the ``jz.load`` line, the tier, a warning
  when a file fails verification, the rollout videos, the score with its CI, files, evaluations;
  ``.../files/<name>``: a download, verified before it is sent;
- ``/search``, ``/docs`` (the OpenAPI document without scripts), ``/plots/leaderboard.svg``.
"""

from __future__ import annotations

from urllib.parse import urlencode

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, Response

from . import params, views
from .deps import is_head, site_of
from .downloads import MEDIA_TYPES, describe_listed, read_verified
from .errors import NotFound
from .paging import PageQ, PerPageQ
from .routes import Multi, search_args
from .search import ORDERS, SORTS, STATUSES
from .templating import html

__all__ = ["page_router"]

page_router = APIRouter(include_in_schema=False)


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
            content = (op.get("requestBody") or {}).get("content", {})
            responses = [{"status": code, "description": r.get("description", ""),
                          "schema": _schema_name(r)} for code, r in sorted(op.get("responses", {}).items())]
            ops.append({"method": method.upper(), "path": path, "summary": op.get("summary", ""),
                        "description": op.get("description", ""), "parameters": rows,
                        "body": sorted(content), "responses": responses})
    return html(request, "docs.html", {"info": spec["info"], "version": spec["openapi"], "ops": ops})


def _schema_name(response: dict) -> str:
    schema = response.get("content", {}).get("application/json", {}).get("schema", {})
    ref = schema.get("$ref", "")
    return ref.rsplit("/", 1)[-1] if ref else ""


@page_router.get("/", response_class=HTMLResponse)
def home_page(request: Request, group: str = "action_space") -> HTMLResponse:
    """Home: every dataset and algorithm, the strongest baselines, counts and leaderboards."""
    group = params.choice("group", group, params.LEADERBOARD_GROUPS)
    return html(request, "home.html", {"data": views.home(site_of(request), group),
                                       "groups": params.LEADERBOARD_GROUPS})


@page_router.get("/plots/leaderboard.svg")
def leaderboard_plot(request: Request, group: str = "action_space") -> Response:
    """The leaderboard drawn by the analysis library (SVG, served as an image)."""
    group = params.choice("group", group, params.LEADERBOARD_GROUPS)
    svg = site_of(request).summary().plot_svg(group)
    if svg is None:
        raise NotFound("plot", group, reason="the zoo has no evaluated trials yet")
    return Response(svg, media_type="image/svg+xml",
                    headers={"Content-Security-Policy": "default-src 'none'; style-src 'unsafe-inline'"})


def _pages(path: str, page: int, pages: int, per_page: int) -> dict[str, str | None]:
    def link(n: int) -> str | None:
        if not 1 <= n <= pages:
            return None
        q = {"page": n, **({"per_page": per_page} if per_page != 50 else {})}
        return f"{path}?{urlencode(q)}"

    return {"prev": link(page - 1), "next": link(page + 1)}


@page_router.get("/datasets", response_class=HTMLResponse)
def datasets_page(request: Request, page: PageQ = 1, per_page: PerPageQ = 50) -> HTMLResponse:
    """The dataset index: each dataset's policies, ranked algorithms and strongest baseline."""
    data = views.datasets(site_of(request), page, per_page)
    return html(request, "datasets.html",
                {"data": data, **_pages("/datasets", page, data["pages"], per_page)})


@page_router.get("/datasets/{dataset}", response_class=HTMLResponse)
def dataset_page(request: Request, dataset: str) -> HTMLResponse:
    """A dataset: the ranking table, the trial distribution, each algorithm's details."""
    data = views.dataset(site_of(request), params.dataset_entry(dataset))
    return html(request, "dataset.html", {"data": data})


@page_router.get("/algorithms", response_class=HTMLResponse)
def algorithms_page(request: Request, page: PageQ = 1, per_page: PerPageQ = 50) -> HTMLResponse:
    """The algorithm index."""
    data = views.algorithms(site_of(request), page, per_page)
    return html(request, "algorithms.html",
                {"data": data, **_pages("/algorithms", page, data["pages"], per_page)})


@page_router.get("/algorithms/{algorithm}", response_class=HTMLResponse)
def algorithm_page(request: Request, algorithm: str) -> HTMLResponse:
    """An algorithm on each of its datasets."""
    return html(request, "algorithm.html", {"data": views.algorithm(site_of(request), algorithm[:100])})


@page_router.get("/policies/{algorithm}/{dataset}/{selector}", response_class=HTMLResponse)
def policy_page(request: Request, algorithm: str, dataset: str, selector: str) -> HTMLResponse:
    """A policy: load line, tier, integrity, videos, score, files, evaluations, card, config."""
    data = views.policy(site_of(request), params.policy_id(algorithm, dataset, selector))
    return html(request, "policy.html", {"data": data})


@page_router.get("/policies/{algorithm}/{dataset}/{selector}/files/{name}")
def download(request: Request, algorithm: str, dataset: str, selector: str, name: str) -> Response:
    """One artifact file, verified against the manifest's sha256 before it is sent."""
    pid = params.policy_id(algorithm, dataset, selector)
    name = params.artifact_name(name)
    if is_head(request):  # GET's headers from the manifest row; only a GET reads and hashes the file
        listed = describe_listed(site_of(request).registry, pid, name)
        return Response(b"", media_type=MEDIA_TYPES[name], headers={
            "Content-Disposition": f'attachment; filename="{name}"', "Content-Length": str(listed.size),
            "X-Content-SHA256": listed.sha256, "X-Policy-Id": listed.policy_id,
            "X-Content-Type-Options": "nosniff"})
    f = read_verified(site_of(request).registry, pid, name)
    return Response(f.data, media_type=MEDIA_TYPES[name], headers={
        "Content-Disposition": f'attachment; filename="{name}"',
        "X-Content-SHA256": f.sha256, "X-Policy-Id": f.policy_id,
        "X-Content-Type-Options": "nosniff"})


@page_router.get("/search", response_class=HTMLResponse)
def search_page(
    request: Request,
    algorithm: Multi = None, dataset: Multi = None, collection: Multi = None,
    expert_source: Multi = None, status: str = "published", min_score: str | None = None,
    max_score: str | None = None, sort: str = "score", order: str = "desc",
    page: PageQ = 1, per_page: PerPageQ = 50,
) -> HTMLResponse:
    """Search: filters, sort, pages."""
    from jumpstart_zoo import catalog
    from jumpstart_zoo.catalog import COLLECTIONS, EXPERT_SOURCES
    from jumpstart_zoo.ids import ALGORITHMS

    q = params.search_query(**search_args(algorithm, dataset, collection, expert_source, status,
                                          min_score, max_score, sort, order, page, per_page))
    data = views.search(site_of(request), q)
    datasets = site_of(request).index().values("dataset") or catalog.names()
    options = {"algorithm": ALGORITHMS, "dataset": datasets,
               "collection": COLLECTIONS, "expert_source": EXPERT_SOURCES, "status": STATUSES,
               "sort": list(SORTS), "order": ORDERS}
    pages = {n: "/search?" + urlencode({**q.to_params(), "page": n}, doseq=True)
             for n in (q.page - 1, q.page + 1) if 1 <= n <= data["pages"]}
    return html(request, "search.html", {"data": data, "q": q, "options": options,
                                         "prev": pages.get(q.page - 1), "next": pages.get(q.page + 1)})


"""Validation of everything a URL carries: query parameters, path names, policy ids.

Each function takes the raw text and returns a typed value or raises
:class:`~jumpstart_site.errors.InvalidQuery` (a bad query parameter, HTTP 422) or
:class:`~jumpstart_site.errors.NotFound` / the library's id errors (a path naming nothing,
HTTP 404), with one message naming the valid choices. Nothing here touches the filesystem:
a name from a URL only ever selects among values known in advance.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

from fastapi import Request

from jumpstart_zoo import catalog
from jumpstart_zoo.catalog import COLLECTIONS, EXPERT_SOURCES, DatasetEntry
from jumpstart_zoo.ids import ALGORITHMS, PolicyId, parse_policy_id
from jumpstart_zoo.manifest.schema import ARTIFACT_FILES

from .errors import InvalidQuery, NotFound
from .search import MAX_PER_PAGE, ORDERS, SORTS, STATUSES, SearchQuery

__all__ = ["choice", "choices", "score_bound", "search_query", "dataset_entry", "policy_id",
           "artifact_name", "row_id", "MAX_ROW_ID", "LEADERBOARD_GROUPS", "allow_query",
           "reject_unknown_query", "declared_query"]

#: How the home page's leaderboard can be grouped (catalog columns).
LEADERBOARD_GROUPS = ("action_space", "collection", "expert_source")
_MAX_VALUES = 200  # values of one repeatable parameter
_MAX_SEGMENT = 100  # characters of one part of a policy id in a URL
_F = TypeVar("_F", bound=Callable[..., Any])
#: The largest id a URL may name: the store's ids are signed 64-bit at most (SQLite's INTEGER,
#: PostgreSQL's bigint); a larger number cannot even be bound as a query parameter.
MAX_ROW_ID = 2**63 - 1


def choice(param: str, value: str, valid: Sequence[str]) -> str:
    """``value`` if it is one of ``valid``.

    Raises:
        InvalidQuery: names ``param``, the closest valid values and all of them.
    """
    if value not in valid:
        raise InvalidQuery(param, value, "not one of its values", list(valid))
    return value


def choices(param: str, values: Sequence[str] | None, valid: Sequence[str]) -> tuple[str, ...]:
    """Every value of a repeatable parameter checked by :func:`choice` (duplicates dropped).

    Empty values are dropped: a form's "any" option submits ``name=``.

    Raises:
        InvalidQuery: a value is not valid, or more than 200 values were given.
    """
    values = [v for v in values or () if v != ""]
    if not values:
        return ()
    if len(values) > _MAX_VALUES:
        raise InvalidQuery(param, f"{len(values)} values", f"at most {_MAX_VALUES} values")
    allowed = set(valid)
    for v in values:
        if v not in allowed:
            choice(param, v, valid)
    return tuple(dict.fromkeys(values))


def score_bound(param: str, value: str | None) -> float | None:
    """A finite number (or None when absent or empty).

    Raises:
        InvalidQuery: not a number, or NaN/infinite.
    """
    if value is None or value.strip() == "":
        return None
    try:
        out = float(value)
    except ValueError:
        raise InvalidQuery(param, value, "expected a number, e.g. 0.5") from None
    if not math.isfinite(out):
        raise InvalidQuery(param, value, "expected a finite number")
    return out


def search_query(*, algorithm: Sequence[str] | None = None, dataset: Sequence[str] | None = None,
                 collection: Sequence[str] | None = None,
                 expert_source: Sequence[str] | None = None, status: str = "published",
                 min_score: str | None = None, max_score: str | None = None, sort: str = "score",
                 order: str = "desc", page: int = 1, per_page: int = 50) -> SearchQuery:
    """A :class:`~jumpstart_site.search.SearchQuery` from raw parameters, every one checked.

    Raises:
        InvalidQuery: the first invalid parameter, with its valid values.
    """
    lo = score_bound("min_score", min_score)
    hi = score_bound("max_score", max_score)
    if lo is not None and hi is not None and lo > hi:
        raise InvalidQuery("min_score", lo, f"greater than max_score {hi}")
    if not 1 <= page <= 1_000_000:
        raise InvalidQuery("page", page, "expected 1 <= page <= 1000000")
    if not 1 <= per_page <= MAX_PER_PAGE:
        raise InvalidQuery("per_page", per_page, f"expected 1 <= per_page <= {MAX_PER_PAGE}")
    return SearchQuery(
        algorithm=choices("algorithm", algorithm, ALGORITHMS),
        dataset=choices("dataset", dataset, catalog.names()),
        collection=choices("collection", collection, COLLECTIONS),
        expert_source=choices("expert_source", expert_source, EXPERT_SOURCES),
        status=choice("status", status, STATUSES), min_score=lo, max_score=hi,
        sort=choice("sort", sort, list(SORTS)), order=choice("order", order, ORDERS),
        page=page, per_page=per_page)


def dataset_entry(name: str) -> DatasetEntry:
    """The catalog entry of a dataset short name from a URL path.

    Raises:
        DatasetNotFound: not a short name of the catalog (the message names the closest).
    """
    from jumpstart_zoo.errors import DatasetNotFound

    if name not in catalog.names():  # Minari ids are not URL names
        raise DatasetNotFound(name[:100], catalog.names())
    return catalog.get(name)


def policy_id(algorithm: str, dataset: str, selector: str) -> PolicyId:
    """A policy id from the three path segments of a policy URL, parsed by the id grammar.

    Raises:
        InvalidPolicyId: a part is malformed or unknown (names the part and close matches);
            a revision (``@...``) is refused: the site serves one revision of one zoo.
    """
    from jumpstart_zoo.errors import InvalidPolicyId

    for part, value in (("algorithm", algorithm), ("dataset", dataset), ("selector", selector)):
        if len(value) > _MAX_SEGMENT:
            raise InvalidPolicyId(value[:40] + "…", part,
                                  f"the {part} is longer than {_MAX_SEGMENT} characters")
    text = f"{algorithm}/{dataset}/{selector}"
    if "@" in text:
        raise InvalidPolicyId(text, "revision", "this site serves one revision of its zoo; drop '@...'")
    return parse_policy_id(text)


def artifact_name(name: str) -> str:
    """One of the four artifact file names (the only names a download URL may carry).

    Raises:
        NotFound: any other name.
    """
    files = list(ARTIFACT_FILES.values())
    if name not in files:
        raise NotFound("artifact file", name, files)
    return name


def row_id(what: str, value: int) -> int:
    """A store id from a URL path (``/submissions/<id>``, ``/api/results/<id>/flag``, ...).

    Raises:
        NotFound: not in 1..2**63-1, so it names no row (checked before any query: SQLite
            cannot bind an integer past 64 bits).
    """
    if not 1 <= value <= MAX_ROW_ID:
        shown = str(value) if len(str(value)) <= 30 else str(value)[:30] + "…"
        raise NotFound(what, shown, reason=f"ids are integers from 1 to {MAX_ROW_ID}")
    return value


# ---------------------------------------------------------------- unknown query parameters
def allow_query(*names: str) -> Callable[[_F], _F]:
    """Mark a route handler as reading ``names`` from the query string itself.

    For parameters a handler takes from ``request.query_params`` rather than its signature
    (the recommender's dataset features); apply it below the router's decorator.
    """
    def mark(fn: _F) -> _F:
        fn.extra_query = frozenset(names)  # type: ignore[attr-defined]
        return fn

    return mark


def _query_names(dependant: Any) -> Iterator[str]:
    for field in dependant.query_params:
        yield field.alias
    for sub in dependant.dependencies:
        yield from _query_names(sub)


def declared_query(route: Any) -> frozenset[str]:
    """The query parameters a FastAPI route declares (its handler's and its dependencies')."""
    extra = getattr(route.endpoint, "extra_query", frozenset())
    return frozenset(_query_names(route.dependant)) | extra


def reject_unknown_query(request: Request) -> None:
    """The app-wide dependency that refuses a query parameter the route does not take.

    Every route of the app gets it, so a misspelt parameter (``?sortt=score``) is one 422
    naming it and the route's parameters instead of being silently ignored.

    Raises:
        InvalidQuery: the first unknown parameter (its name, the close and the valid names).
    """
    route = request.scope.get("route")
    if route is None or not hasattr(route, "dependant"):
        return
    names = declared_query(route)
    for key in request.query_params:
        if key not in names:
            valid = sorted(names)
            raise InvalidQuery("query parameter", key[:60],
                               "not a parameter of this URL" if valid else
                               "this URL takes no query parameters", valid)

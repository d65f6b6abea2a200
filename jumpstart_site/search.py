"""The search index: a manifest's filter and sort columns as numpy arrays, built once per manifest.

A query is a boolean mask over integer codes and float columns, then a walk of a precomputed
sort permutation (built on first use per key and direction), then one page taken from a
projection of the table: a few milliseconds at the study's 162,864 rows. The index is rebuilt
whenever the registry hands out a new manifest table (the manifest file changed).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from .paging import MAX_PER_PAGE

__all__ = ["SORTS", "ORDERS", "STATUSES", "MAX_PER_PAGE", "SearchQuery", "SearchPage", "SearchIndex"]

#: Sort names → manifest columns.
SORTS: dict[str, str] = {"score": "normalized_score", "return": "return_mean", "created": "created_at",
                         "id": "policy_id", "trial": "trial", "seed": "seed"}
ORDERS = ("desc", "asc")
#: Row statuses a search can ask for (``any`` for both).
STATUSES = ("published", "failed", "any")
#: The columns a search result row carries.
RESULT_COLUMNS = ["policy_id", "algorithm", "dataset", "collection", "expert_source", "action_space",
                  "selector", "aliases", "status", "normalized_score", "return_mean", "return_std",
                  "n_episodes", "protocol_id", "created_at"]
_CATEGORICAL = ("algorithm", "dataset", "collection", "expert_source", "status")


@dataclass(frozen=True)
class SearchQuery:
    """A validated search (see :func:`jumpstart_site.params.search_query`).

    Attributes:
        algorithm, dataset, collection, expert_source: accepted values (empty: any).
        status: ``published``, ``failed`` or ``any``.
        min_score, max_score: inclusive bounds on the normalized score (rows without one fail
            any bound).
        sort: a key of :data:`SORTS`; order ``desc`` or ``asc`` (nulls last either way, ties by id).
        page: 1-based page; per_page: rows per page (1..:data:`MAX_PER_PAGE`).
    """

    algorithm: tuple[str, ...] = ()
    dataset: tuple[str, ...] = ()
    collection: tuple[str, ...] = ()
    expert_source: tuple[str, ...] = ()
    status: str = "published"
    min_score: float | None = None
    max_score: float | None = None
    sort: str = "score"
    order: str = "desc"
    page: int = 1
    per_page: int = 50

    def to_params(self) -> dict[str, Any]:
        """The query as URL parameters (defaults left out), for links to other pages."""
        out: dict[str, Any] = {}
        for name in ("algorithm", "dataset", "collection", "expert_source"):
            if getattr(self, name):
                out[name] = list(getattr(self, name))
        default = SearchQuery()
        for name in ("status", "min_score", "max_score", "sort", "order", "per_page"):
            if getattr(self, name) != getattr(default, name):
                out[name] = getattr(self, name)
        return out


@dataclass
class SearchPage:
    """One page of results: ``rows`` (dicts of :data:`RESULT_COLUMNS`) of ``total`` matches."""

    query: SearchQuery
    total: int
    rows: list[dict[str, Any]] = field(default_factory=list)

    @property
    def pages(self) -> int:
        """Number of pages (at least 1)."""
        return max(1, math.ceil(self.total / self.query.per_page))

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {"total": self.total, "page": self.query.page, "per_page": self.query.per_page,
                "pages": self.pages, "query": self.query.to_params(), "rows": self.rows}


class SearchIndex:
    """Filter and sort arrays of one manifest table.

    Args:
        table: a validated manifest (:meth:`jumpstart_zoo.Registry.manifest`).
    """

    def __init__(self, table: pa.Table):
        self.table = table
        self.num_rows = table.num_rows
        self._codes: dict[str, tuple[np.ndarray, dict[str, int]]] = {}
        for name in _CATEGORICAL:
            enc = pc.dictionary_encode(table.column(name)).combine_chunks()
            codes = enc.indices.to_numpy(zero_copy_only=False).astype(np.int32, copy=False)
            self._codes[name] = (codes, {v: i for i, v in enumerate(enc.dictionary.to_pylist())})
        self._score = _floats(table.column("normalized_score"))
        self._rows = table.select(RESULT_COLUMNS)
        self._orders: dict[tuple[str, str], np.ndarray] = {}
        self._id_rank: np.ndarray | None = None
        self._lock = threading.Lock()

    def values(self, column: str) -> list[str]:
        """The distinct values of a categorical column present in this manifest, sorted."""
        return sorted(self._codes[column][1])

    def _id_ranks(self) -> np.ndarray:
        if self._id_rank is None:
            order = pc.sort_indices(self.table.column("policy_id")).to_numpy()
            rank = np.empty(self.num_rows, dtype=np.int64)
            rank[order] = np.arange(self.num_rows)
            self._id_rank = rank
        return self._id_rank

    def order(self, sort: str, order: str) -> np.ndarray:
        """Row indices in ``sort`` order (nulls last, ties by policy id), cached."""
        key = (sort, order)
        with self._lock:
            cached = self._orders.get(key)
            if cached is not None:
                return cached
            rank = self._id_ranks()
            if sort == "id":
                perm = np.argsort(rank)
                perm = perm if order == "asc" else perm[::-1].copy()
            else:
                values = _floats(self.table.column(SORTS[sort]))
                keyed = values if order == "asc" else -values  # NaN stays NaN: sorted last
                perm = np.lexsort((rank, keyed))
            self._orders[key] = perm
            return perm

    def mask(self, q: SearchQuery) -> np.ndarray:
        """Boolean mask of the rows matching ``q``'s filters."""
        mask = np.ones(self.num_rows, dtype=bool)
        status = () if q.status == "any" else (q.status,)
        for name, wanted in (("algorithm", q.algorithm), ("dataset", q.dataset),
                             ("collection", q.collection), ("expert_source", q.expert_source),
                             ("status", status)):
            if not wanted:
                continue
            codes, lookup = self._codes[name]
            present = [lookup[v] for v in wanted if v in lookup]
            mask &= np.isin(codes, np.asarray(present, dtype=np.int32))
        if q.min_score is not None:
            mask &= self._score >= q.min_score  # NaN compares False: unscored rows drop out
        if q.max_score is not None:
            mask &= self._score <= q.max_score
        return mask

    def rows(self, q: SearchQuery, columns: list[str]) -> pa.Table:
        """All rows matching ``q``'s filters (manifest order), projected to ``columns``."""
        return self.table.select(columns).filter(pa.array(self.mask(q), type=pa.bool_()))

    def search(self, q: SearchQuery) -> SearchPage:
        """The page of rows ``q`` asks for, and how many match in all."""
        mask = self.mask(q)
        total = int(np.count_nonzero(mask))
        perm = self.order(q.sort, q.order)
        hits = perm[mask[perm]]
        start = (q.page - 1) * q.per_page
        page = hits[start:start + q.per_page]
        rows = self._rows.take(pa.array(page, type=pa.int64())).to_pylist() if page.size else []
        return SearchPage(q, total, [_jsonable(r) for r in rows])


def _floats(column: pa.ChunkedArray) -> np.ndarray:
    """A numeric or timestamp column as float64 with NaN for nulls."""
    arr = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if pa.types.is_timestamp(arr.type):
        arr = arr.cast(pa.int64())
    return arr.cast(pa.float64()).to_numpy(zero_copy_only=False)


def _jsonable(row: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in row.items():
        if hasattr(v, "isoformat"):
            v = v.isoformat()
        elif isinstance(v, float) and not math.isfinite(v):
            v = None
        out[k] = v
    return out

"""The one pagination scheme of every list endpoint: ``page`` and ``per_page`` in, ``total`` out.

A list body is ``{"total", "page", "per_page", "pages", <items>: [...]}`` — ``total`` counts
every match, ``pages`` is at least 1, and a page past the last holds no items (never an
error). The items' key names the resource (``rows`` of a search, ``datasets``, ...).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Any

from fastapi import Query

__all__ = ["MAX_PAGE", "MAX_PER_PAGE", "PageQ", "PerPageQ", "page_body", "page_slice"]

MAX_PAGE = 1_000_000
#: Most items on one page of any list.
MAX_PER_PAGE = 200

PageQ = Annotated[int, Query(ge=1, le=MAX_PAGE, description="1-based page number")]
PerPageQ = Annotated[int, Query(ge=1, le=MAX_PER_PAGE,
                                description=f"items per page (1 to {MAX_PER_PAGE})")]


def page_slice(page: int, per_page: int) -> slice:
    """The slice of a full list that page ``page`` of ``per_page`` items shows."""
    start = (page - 1) * per_page
    return slice(start, start + per_page)


def page_body(key: str, items: Sequence[Any], total: int, page: int, per_page: int,
              **extra: Any) -> dict[str, Any]:
    """A list body: ``items`` (already one page) under ``key``, with the page's numbers."""
    return {"total": total, "page": page, "per_page": per_page,
            "pages": max(1, math.ceil(total / per_page)), **extra, key: list(items)}

"""Filtering, sorting and top-k over a manifest table (pyarrow compute, then pandas)."""

from __future__ import annotations

import fnmatch
from collections.abc import Sequence
from typing import TYPE_CHECKING

import pyarrow as pa
import pyarrow.compute as pc

from ..errors import ManifestError

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["LIST_COLUMNS", "SORT_KEYS", "filter_table", "to_frame"]

#: The columns ``list_policies`` shows by default.
LIST_COLUMNS = [
    "policy_id", "algorithm", "dataset", "collection", "expert_source", "selector", "trial",
    "seed", "aliases", "normalized_score", "return_mean", "return_std", "protocol_id",
    "status", "created_at",
]
#: Friendly sort names → columns.
SORT_KEYS = {"score": "normalized_score", "return": "return_mean", "created": "created_at",
             "id": "policy_id", "trial": "trial", "seed": "seed"}


def _match(table: pa.Table, column: str, value: str | Sequence[str]) -> pa.ChunkedArray:
    """Boolean mask: column equals value, matches an fnmatch pattern, or is in a list."""
    col = table.column(column)
    values = [value] if isinstance(value, str) else list(value)
    masks = []
    for v in values:
        if any(ch in v for ch in "*?["):
            # fnmatch's regex ends in \Z, which RE2 (Arrow) spells $; anchor the start too.
            regex = "^" + fnmatch.translate(v).removesuffix(r"\Z") + "$"
            masks.append(pc.match_substring_regex(col, regex))
        else:
            masks.append(pc.equal(col, v))
    mask = masks[0]
    for m in masks[1:]:
        mask = pc.or_(mask, m)
    return mask


def filter_table(
    table: pa.Table,
    *,
    algorithm: str | Sequence[str] | None = None,
    dataset: str | Sequence[str] | None = None,
    collection: str | Sequence[str] | None = None,
    expert_source: str | Sequence[str] | None = None,
    min_score: float | None = None,
    max_score: float | None = None,
    status: str | None = "published",
    sort: str | None = None,
    ascending: bool = False,
    top: int | None = None,
) -> pa.Table:
    """Rows matching every given filter, optionally sorted and cut to ``top``.

    String filters accept an exact value, an fnmatch pattern (``"antmaze-*"``) or a list of
    either. Score bounds are inclusive; rows without a score never pass a score bound.
    Sorting puts rows with a null key last whichever the direction.

    Raises:
        ManifestError: unknown sort key (or a list column), or ``top`` < 1.
    """
    mask = None
    for column, value in (("algorithm", algorithm), ("dataset", dataset),
                          ("collection", collection), ("expert_source", expert_source),
                          ("status", status)):
        if value is None:
            continue
        m = _match(table, column, value)
        mask = m if mask is None else pc.and_(mask, m)
    score = table.column("normalized_score")
    if min_score is not None:
        m = pc.greater_equal(score, float(min_score))
        mask = m if mask is None else pc.and_(mask, m)
    if max_score is not None:
        m = pc.less_equal(score, float(max_score))
        mask = m if mask is None else pc.and_(mask, m)
    if mask is not None:
        table = table.filter(pc.fill_null(mask, False))
    if sort is not None:
        column = SORT_KEYS.get(sort, sort)
        if column not in table.column_names:
            raise ManifestError(f"unknown sort key '{sort}'; use one of {sorted(SORT_KEYS)} "
                                "or a manifest column")
        kind = table.schema.field(column).type
        if pa.types.is_nested(kind):
            raise ManifestError(f"cannot sort by '{sort}': it holds lists; use one of "
                                f"{sorted(SORT_KEYS)} or a column of numbers or text")
        order = "ascending" if ascending else "descending"
        idx = pc.sort_indices(table, sort_keys=[(column, order, "at_end"),
                                                ("policy_id", "ascending", "at_end")])
        table = table.take(idx)
    if top is not None:
        if top < 1:
            raise ManifestError(f"top must be >= 1, got {top}")
        table = table.slice(0, min(int(top), table.num_rows))
    return table


def to_frame(table: pa.Table, columns: Sequence[str] | None = LIST_COLUMNS) -> pd.DataFrame:
    """Convert (a projection of) a manifest table to pandas, index reset."""
    if columns is not None:
        unknown = [c for c in columns if c not in table.column_names]
        if unknown:
            from ..errors import close_matches

            near = close_matches(str(unknown[0]), table.column_names)
            raise ManifestError(f"unknown manifest column {unknown[0]!r}"
                                + (f"; did you mean {' or '.join(repr(n) for n in near)}?" if near
                                   else f"; columns: {', '.join(LIST_COLUMNS)}, ..."))
        table = table.select(list(columns))
    return table.to_pandas()

"""Every manifest row is data to check, on every read and before every write.

A manifest is a file anyone can craft (a downloaded ``hf://`` zoo, a zoo folder someone sent).
:func:`validate_table` checks the whole table with vectorized Arrow compute (fast at the
study's 162,864 rows) before any row is used:

- ``policy_id`` is unique, well-formed (``<algorithm>/<dataset>/trial-<n>|seed-<k>|sub-<n>``, a known
  algorithm and a catalog dataset) and equals ``algorithm/dataset/selector``;
- ``status`` is ``published`` or ``failed``; ``aliases`` are known aliases; scores, returns and
  wall times are finite (or null);
- a published row has every file's sha256 (64 lower-case hex) and a non-negative size, and an
  ``artifact_path`` of the canonical shape for its id (``policies/<id>/<32 hex>``; the legacy
  ``policies/<id>`` of zoos written before content addressing only where the caller allows it:
  a one-file Parquet manifest, never a Delta zoo's rows): no ``..``, no absolute path, nothing
  outside ``policies/<id>``. Whether the digest matches the row's hashes is checked when the
  row is used (:func:`check_row_path`), as are the files themselves;
- a failed row names no files.

The first bad row raises :class:`~jumpstart_zoo.errors.ManifestError` naming the row (its
policy id, shortened) and the column.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Mapping
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from .. import catalog
from ..artifacts.layout import DIGEST_CHARS, POLICIES_DIR, canonical_paths
from ..errors import ManifestError
from ..ids import ALGORITHMS, ALIASES
from .schema import ARTIFACT_FILES, OPTIONAL_FILES

__all__ = ["STATUSES", "validate_table", "check_row_path"]

STATUSES = ("published", "failed")
_ID_RE = (r"^(" + "|".join(ALGORITHMS) + r")/[a-z0-9][a-z0-9._-]{0,127}/"
          r"(trial|seed|sub)-(0|[1-9][0-9]{0,17})$")
_SHA_RE = r"^[0-9a-f]{64}$"
_DIGEST_RE = rf"/[0-9a-f]{{{DIGEST_CHARS}}}$"


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _fail(table: pa.Table, bad: pa.ChunkedArray | pa.Array, column: str, source: str, why: str) -> None:
    """Raise for the first row where ``bad`` is true (null counts as bad)."""
    mask = pc.fill_null(bad, True)
    if not pc.any(mask).as_py():
        return
    i = pc.index(mask, True).as_py()
    pid = table.column("policy_id")[i].as_py() if "policy_id" in table.column_names else None
    try:
        value = table.column(column)[i].as_py()
    except (ValueError, OverflowError):  # e.g. a timestamp outside Python's datetime range
        value = table.column(column).cast(pa.int64())[i].as_py()
    raise ManifestError(f"{source}: row {i} ({_shown(pid)}): column {column} = {_shown(value)} "
                        f"{why}")


def validate_table(table: pa.Table, source: str, *, legacy_paths: bool = False) -> pa.Table:
    """Check every row of a manifest table (already of the manifest schema); return it.

    Args:
        table: the rows.
        source: where they come from (for messages).
        legacy_paths: admit the legacy ``policies/<id>`` folder (no digest) as a published
            row's ``artifact_path``: only for a one-file Parquet manifest (a zoo of an earlier
            version, an ``hf://`` snapshot); a Delta zoo's rows name content-addressed folders.

    Raises:
        ManifestError: the first bad row, naming it and its column.
    """
    if table.num_rows == 0:
        return table
    for f in table.schema:
        if not f.nullable and table.column(f.name).null_count:
            _fail(table, pc.is_null(table.column(f.name)), f.name, source,
                  "is null in a column that requires a value")
    created = table.column("created_at")
    lo = pa.scalar(_dt.datetime(1970, 1, 1, tzinfo=_dt.UTC), created.type)
    hi = pa.scalar(_dt.datetime(9000, 1, 1, tzinfo=_dt.UTC), created.type)
    _fail(table, pc.or_(pc.less(created, lo), pc.greater(created, hi)), "created_at", source,
          "is not a timestamp between 1970 and 9000")
    pid = table.column("policy_id")
    _fail(table, pc.invert(pc.match_substring_regex(pid, _ID_RE)), "policy_id", source,
          "is not '<algorithm>/<dataset>/trial-<n>|seed-<k>|sub-<n>' with a known algorithm")
    joined = pc.binary_join_element_wise(table.column("algorithm"), table.column("dataset"),
                                         table.column("selector"), "/")
    _fail(table, pc.not_equal(joined, pid), "policy_id", source,
          "disagrees with its algorithm, dataset and selector columns")
    _fail(table, pc.invert(pc.is_in(table.column("dataset"),
                                    value_set=pa.array(catalog.names()))),
          "dataset", source, "is not in the dataset catalog")
    if pc.count_distinct(pid).as_py() != table.num_rows:
        counts = pc.value_counts(pid)
        dupes = counts.filter(pc.greater(counts.field("counts"), 1)).field("values")
        _fail(table, pc.is_in(pid, value_set=dupes), "policy_id", source,
              "appears more than once; ids are unique")
    status = table.column("status")
    _fail(table, pc.invert(pc.is_in(status, value_set=pa.array(STATUSES))), "status", source,
          f"is not one of {', '.join(STATUSES)}")
    aliases = pc.list_flatten(table.column("aliases"))
    if len(aliases):
        parents = pc.list_parent_indices(table.column("aliases"))
        bad = pc.invert(pc.is_in(aliases, value_set=pa.array(ALIASES)))
        if pc.any(pc.fill_null(bad, True)).as_py():
            i = parents[pc.index(pc.fill_null(bad, True), True).as_py()].as_py()
            raise ManifestError(f"{source}: row {i} ({_shown(pid[i].as_py())}): column aliases "
                                f"holds {_shown(table.column('aliases')[i].as_py())}; valid: "
                                + ", ".join(ALIASES))
    for column in ("normalized_score", "return_mean", "return_std", "wall_time_s"):
        values = table.column(column)
        finite = pc.fill_null(pc.is_finite(values), True)
        _fail(table, pc.invert(finite), column, source, "is not a finite number (NaN or infinity)")
    published = pc.equal(status, "published")
    path = table.column("artifact_path")
    for short in ARTIFACT_FILES:
        sha = table.column(f"{short}_sha256")
        _fail(table, pc.and_(published, pc.invert(pc.fill_null(pc.match_substring_regex(sha, _SHA_RE),
                                                                False))),
              f"{short}_sha256", source, "is not a sha256 (64 lower-case hex characters)")
        size = table.column(f"{short}_size")
        _fail(table, pc.and_(published, pc.invert(pc.fill_null(pc.greater_equal(size, 0), False))),
              f"{short}_size", source, "is not a non-negative byte count")
    for short in OPTIONAL_FILES:
        sha, size = table.column(f"{short}_sha256"), table.column(f"{short}_size")
        listed = pc.is_valid(sha)
        _fail(table, pc.and_(listed, pc.invert(pc.fill_null(pc.match_substring_regex(sha, _SHA_RE),
                                                            False))),
              f"{short}_sha256", source, "is not a sha256 (64 lower-case hex characters)")
        _fail(table, pc.and_(listed, pc.invert(pc.fill_null(pc.greater_equal(size, 0), False))),
              f"{short}_size", source, "is not a non-negative byte count")
        _fail(table, pc.and_(pc.invert(listed), pc.is_valid(size)), f"{short}_size", source,
              f"is set without {short}_sha256")
        _fail(table, pc.and_(listed, pc.invert(published)), f"{short}_sha256", source,
              "is set on a failed row, which has no files")
    legacy = pc.binary_join_element_wise(pa.scalar(POLICIES_DIR), pid, "/")
    stem = pc.utf8_slice_codeunits(path, 0, -(DIGEST_CHARS + 1))
    addressed = pc.and_(pc.equal(stem, legacy), pc.match_substring_regex(path, _DIGEST_RE))
    is_legacy = pc.fill_null(pc.equal(path, legacy), False)
    if not legacy_paths:
        _fail(table, pc.and_(published, is_legacy), "artifact_path", source,
              "is the legacy folder policies/<id> (no digest), which only a zoo of the one-file "
              "format of earlier versions may name; this zoo's rows name policies/<id>/<digest>")
    shaped = pc.fill_null(pc.or_(is_legacy, addressed), False)
    _fail(table, pc.and_(published, pc.invert(shaped)), "artifact_path", source,
          "is not the canonical folder of its id (policies/<id>/<digest>)")
    _fail(table, pc.and_(pc.invert(published), pc.is_valid(path)), "artifact_path", source,
          "is set on a failed row, which has no files")
    return table


def check_row_path(row: Mapping[str, Any], source: str, *, legacy_paths: bool = True) -> str:
    """The row's ``artifact_path``, once it is shown to be the one its id and hashes give.

    ``legacy_paths`` admits the legacy ``policies/<id>`` too; :func:`validate_table` already
    refused it in every row of a Delta zoo, and a caller that knows its zoo is one passes False
    (the registry does).

    Raises:
        ManifestError: the path is not ``policies/<id>/<digest of the row's hashes>`` (or,
            where admitted, the legacy ``policies/<id>``).
    """
    hashes = {short: row.get(f"{short}_sha256") or "" for short in ARTIFACT_FILES}
    for short in OPTIONAL_FILES:
        if row.get(f"{short}_sha256"):
            hashes[short] = row[f"{short}_sha256"]
    path = row.get("artifact_path")
    addressed, legacy = canonical_paths(str(row.get("policy_id")), hashes)
    if path != addressed and not (legacy_paths and path == legacy):
        raise ManifestError(f"{source}: row {_shown(row.get('policy_id'))}: artifact_path "
                            f"{_shown(path)} is not the content-addressed folder of its files")
    return str(path)

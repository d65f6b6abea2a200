"""Evaluation results of a zoo: one row per (policy id, protocol id), beside the manifest.

``<zoo>/manifests/evaluations.parquet`` is written by the evaluation harness (batch
re-evaluation, ``jumpstart-eval run --record``) and read by ``list_policies(protocol=...)``.
Rows are replaced per key under the zoo lock, so an interrupted batch resumes without
duplicated or lost results.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from ..errors import ManifestError
from .schema import SCHEMA_VERSION, SCHEMA_VERSION_KEY
from .store import read_table_bytes, write_manifest_atomic, zoo_lock

__all__ = ["EVALUATIONS_RELPATH", "evaluations_schema", "read_evaluations", "record_evaluations",
           "join_protocol"]

EVALUATIONS_RELPATH = "manifests/evaluations.parquet"


def evaluations_schema() -> pa.Schema:
    """Schema of the evaluations table."""
    return pa.schema([
        pa.field("policy_id", pa.string(), nullable=False),
        pa.field("protocol_id", pa.string(), nullable=False),
        pa.field("protocol", pa.string(), nullable=False),
        pa.field("normalized_score", pa.float64()),
        pa.field("return_mean", pa.float64(), nullable=False),
        pa.field("return_std", pa.float64(), nullable=False),
        pa.field("n_episodes", pa.int64(), nullable=False),
        pa.field("returns", pa.list_(pa.float64()), nullable=False),
        pa.field("lengths", pa.list_(pa.int64()), nullable=False),
        pa.field("seeds", pa.list_(pa.int64()), nullable=False),
        pa.field("r_random", pa.float64()),
        pa.field("r_expert", pa.float64()),
        pa.field("env_id", pa.string()),
        pa.field("model_sha256", pa.string()),
        pa.field("mcap_path", pa.string()),
        pa.field("steps_per_s", pa.float64()),
        pa.field("created_at", pa.timestamp("us", tz="UTC"), nullable=False),
    ], metadata={SCHEMA_VERSION_KEY: str(SCHEMA_VERSION).encode()})


def read_evaluations(zoo: str | Path) -> pa.Table:
    """The evaluations table of a local zoo (empty if none yet).

    Raises:
        ManifestError: unreadable file or another schema.
    """
    path = Path(zoo) / EVALUATIONS_RELPATH
    read = read_table_bytes(path, "evaluations table")
    if read is None:
        return evaluations_schema().empty_table()
    table = read[0]
    if not table.schema.equals(evaluations_schema(), check_metadata=False):
        raise ManifestError(f"{path} does not have the evaluations schema of this version")
    return _validated(table, str(path))


def _validated(table: pa.Table, source: str) -> pa.Table:
    """Check evaluation rows as data, then return the table.

    No nulls where a value is required, finite scores, counts that agree, one row per
    (policy id, protocol id).

    Raises:
        ManifestError: names the first bad row and column.
    """
    def fail(mask: Any, column: str, why: str) -> None:
        mask = pc.fill_null(mask, True)
        if pc.any(mask).as_py():
            i = pc.index(mask, True).as_py()
            raise ManifestError(f"{source}: row {i} ({table.column('policy_id')[i]}): column "
                                f"{column} {why}")

    if table.num_rows == 0:
        return table
    for f in table.schema:
        if not f.nullable and table.column(f.name).null_count:
            fail(pc.is_null(table.column(f.name)), f.name, "is null")
    for name in ("normalized_score", "return_mean", "return_std", "r_random", "r_expert",
                 "steps_per_s"):
        fail(pc.invert(pc.fill_null(pc.is_finite(table.column(name)), True)), name,
             "is not a finite number")
    n = table.column("n_episodes")
    fail(pc.less(n, 0), "n_episodes", "is negative")
    for name in ("returns", "lengths", "seeds"):
        fail(pc.not_equal(pc.list_value_length(table.column(name)), n), name,
             "does not hold n_episodes values")
    keys = pc.binary_join_element_wise(table.column("policy_id"), table.column("protocol_id"), "\x00")
    if pc.count_distinct(keys).as_py() != table.num_rows:
        counts = pc.value_counts(keys)
        dupes = counts.filter(pc.greater(counts.field("counts"), 1)).field("values")
        fail(pc.is_in(keys, value_set=dupes), "policy_id", "appears twice for one protocol")
    return table


def record_evaluations(zoo: str | Path, rows: list[Mapping[str, Any]]) -> None:
    """Insert or replace rows keyed by (policy_id, protocol_id), atomically under the zoo lock.

    Raises:
        ManifestError: a row does not fit the schema (nothing is written).
    """
    zoo = Path(zoo)
    now = _dt.datetime.now(_dt.UTC)
    full = [{**{"created_at": now}, **dict(r)} for r in rows]
    try:
        new = pa.Table.from_pylist(full, schema=evaluations_schema())
    except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, KeyError) as exc:
        raise ManifestError(f"evaluation rows do not fit the schema: {exc}") from None
    keys = pa.array([f"{r['policy_id']}\x00{r['protocol_id']}" for r in full])
    (zoo / "manifests").mkdir(parents=True, exist_ok=True)
    with zoo_lock(zoo):
        old = read_evaluations(zoo)
        old_keys = pc.binary_join_element_wise(old.column("policy_id"), old.column("protocol_id"), "\x00")
        keep = pc.invert(pc.is_in(old_keys, value_set=keys))
        write_manifest_atomic(pa.concat_tables([old.filter(keep), new]), zoo / EVALUATIONS_RELPATH)


def join_protocol(manifest: pa.Table, evaluations: pa.Table, protocol_id: str) -> pa.Table:
    """The manifest with its score columns taken from ``protocol_id``'s evaluations.

    Policies not evaluated under that protocol get null scores.
    """
    ev = evaluations.filter(pc.equal(evaluations.column("protocol_id"), protocol_id))
    idx = pc.index_in(manifest.column("policy_id"), value_set=ev.column("policy_id"))
    out = manifest
    for name in ("normalized_score", "return_mean", "return_std", "n_episodes"):
        col = ev.column(name).take(idx).cast(manifest.schema.field(name).type)
        out = out.set_column(out.column_names.index(name), manifest.schema.field(name), col)
    proto = pc.if_else(pc.is_valid(idx), pa.scalar(protocol_id), pa.scalar(None, pa.string()))
    return out.set_column(out.column_names.index("protocol_id"), manifest.schema.field("protocol_id"),
                          proto)

"""Test helpers that edit a zoo's manifest the way a forger would: bypassing every check.

The Delta manifest (``jumpstart_zoo.manifest.delta``) is written here directly with delta-rs, so
what the library reads back is exactly what a hostile writer could leave on disk.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pyarrow as pa
from deltalake import write_deltalake

from jumpstart_zoo.manifest.delta import DELTA_RELPATH, REVISION_COLUMN, SCHEMA_VERSION_COLUMN, log_for
from jumpstart_zoo.manifest.schema import SCHEMA_VERSION


def zoo_rows(zoo: Path) -> pa.Table:
    """The zoo's current manifest (latest row of each id, as the library reads it)."""
    return log_for(zoo).read()[0]


def forge(zoo: Path, table: pa.Table, *, schema_version: int = SCHEMA_VERSION) -> None:
    """Make ``table`` the zoo's manifest in one raw Delta commit (no validation, no casts)."""
    from deltalake import DeltaTable

    revision = DeltaTable(str(Path(zoo) / DELTA_RELPATH)).version() + 1
    n = table.num_rows
    raw = table.replace_schema_metadata(None)
    raw = raw.append_column(REVISION_COLUMN, pa.array([revision] * n, pa.int64()))
    raw = raw.append_column(SCHEMA_VERSION_COLUMN, pa.array([schema_version] * n, pa.int64()))
    write_deltalake(str(Path(zoo) / DELTA_RELPATH), raw, mode="overwrite", schema_mode="overwrite")


def to_legacy(zoo: Path) -> Path:
    """Turn a zoo into the one-Parquet-file format of earlier versions; returns that file."""
    log_for(zoo).compact()
    shutil.rmtree(Path(zoo) / DELTA_RELPATH)
    return Path(zoo) / "manifests" / "policies.parquet"

"""Reading and atomically replacing a manifest file (Parquet)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import ManifestError
from .schema import check_schema, empty_table

__all__ = ["MANIFEST_RELPATH", "LOCK_NAME", "read_manifest", "write_manifest_atomic"]

#: Where a zoo keeps its manifest, relative to the zoo root.
MANIFEST_RELPATH = "manifests/policies.parquet"
#: The lock file every writer of a zoo's tables holds, relative to the zoo root.
LOCK_NAME = ".zoo.lock"


def read_manifest(path: str | Path, *, missing_ok: bool = True) -> pa.Table:
    """Read a manifest; a missing file is an empty manifest when ``missing_ok``.

    Raises:
        ManifestError: the file is not Parquet, or not a manifest of a known schema version.
    """
    path = Path(path)
    if not path.exists():
        if missing_ok:
            return empty_table()
        raise ManifestError(f"no manifest at {path}")
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as exc:
        raise ManifestError(f"{path} is not a readable Parquet manifest: {exc}") from None
    return check_schema(table, str(path))


def write_manifest_atomic(table: pa.Table, path: str | Path) -> None:
    """Replace the manifest at ``path`` in one step (temp file, fsync, rename, fsync dir).

    Readers see either the old manifest or the new one, never a partial file. The caller
    holds the zoo lock so two writers cannot interleave.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".policies.", suffix=".parquet.incomplete", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            pq.write_table(table, f, compression="zstd")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)

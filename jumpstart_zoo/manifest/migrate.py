"""Zoos in the one-Parquet-file format of earlier versions, and their migration to Delta.

Before the Delta manifest (:mod:`.delta`) a local zoo's manifest was the single file
``manifests/policies.parquet``, rewritten whole by every publish. Such a zoo stays readable as
it is; writing to it needs one ``jumpstart-zoo migrate``, which builds the Delta table from the
validated rows (table version 0) and keeps the Parquet file as the zoo's snapshot.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import ManifestError
from .delta import DELTA_RELPATH, ManifestLog, is_delta_zoo, log_for
from .store import MANIFEST_RELPATH, read_manifest, zoo_lock

__all__ = ["is_legacy_zoo", "writable_log", "migrate"]


def is_legacy_zoo(zoo: str | Path) -> bool:
    """A zoo with ``manifests/policies.parquet`` and no Delta table."""
    zoo = Path(zoo)
    return not is_delta_zoo(zoo) and (zoo / MANIFEST_RELPATH).exists()


def writable_log(zoo: str | Path) -> ManifestLog | None:
    """The zoo's Delta manifest; None for a zoo without one yet (its first publish creates it).

    Raises:
        ManifestError: the zoo is in the one-file format of earlier versions (run
            ``jumpstart-zoo migrate``).
    """
    if is_delta_zoo(zoo):
        return log_for(zoo)
    if is_legacy_zoo(zoo):
        raise ManifestError(f"zoo {zoo} keeps its manifest in the one-file format of earlier "
                            f"versions ({MANIFEST_RELPATH}); run `jumpstart-zoo migrate --zoo "
                            f"{zoo}` once before writing to it")
    return None


def migrate(zoo: str | Path) -> dict[str, int | bool]:
    """Build the Delta manifest of a one-file zoo (idempotent).

    Returns:
        ``{"migrated": bool, "rows": n, "version": table version}`` (``migrated`` False when
        the zoo already had a Delta manifest).

    Raises:
        ManifestError: the zoo has no manifest, or its rows fail validation (nothing written).
        ZooLocked: another writer holds the zoo.
    """
    zoo = Path(zoo)
    if not (zoo / MANIFEST_RELPATH).exists() and not is_delta_zoo(zoo):
        raise ManifestError(f"{zoo} has no manifest ({MANIFEST_RELPATH} or {DELTA_RELPATH}); "
                            "nothing to migrate")
    with zoo_lock(zoo):
        log = log_for(zoo)
        if is_delta_zoo(zoo):
            table, version = log.read()
            return {"migrated": False, "rows": table.num_rows, "version": version}
        table = read_manifest(zoo / MANIFEST_RELPATH, missing_ok=False)
        log.append(table)
        log.compact()  # files cut by id range (and the snapshot rewritten from the table)
        back, version = log.read()
        if back.num_rows != table.num_rows:  # pragma: no cover - a delta-rs fault
            raise ManifestError(f"migration of {zoo} read back {back.num_rows} rows of "
                                f"{table.num_rows}")
        return {"migrated": True, "rows": back.num_rows, "version": version}

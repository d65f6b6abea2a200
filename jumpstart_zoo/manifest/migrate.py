"""Zoos in the one-Parquet-file format of earlier versions, and their migration to Delta.

Before the Delta manifest (:mod:`.delta`) a local zoo's manifest was the single file
``manifests/policies.parquet``, rewritten whole by every publish. Such a zoo stays readable as
it is; writing to it needs one ``jumpstart-zoo migrate``, which builds the Delta table from the
validated rows (table version 0) and keeps the Parquet file as the zoo's snapshot.

A Delta zoo's rows name content-addressed folders only (``policies/<id>/<digest>``), so rows of
a one-file zoo that still name the folder layout before content addressing (``policies/<id>``,
files directly in it) get their files copied, each read bounded and checked against its sha256,
into the content-addressed folder first; the Delta commit is the moment the zoo switches to
them; the legacy files are deleted only after it. A migration killed before the commit leaves
the one-file zoo as it was (plus copies a rerun reuses); killed after it, the zoo is migrated
and a rerun deletes what is left of the legacy files.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path

import pyarrow as pa

from ..artifacts.layout import artifact_path, legacy_path
from ..errors import IntegrityError, ManifestError
from .delta import DELTA_RELPATH, ManifestLog, is_delta_zoo, log_for
from .schema import ARTIFACT_FILES, OPTIONAL_FILES
from .store import MANIFEST_RELPATH, read_manifest, zoo_lock
from .validate import validate_table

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
        ``{"migrated": bool, "rows": n, "version": table version, "moved": folders}``
        (``migrated`` False when the zoo already had a Delta manifest; ``moved``: legacy
        ``policies/<id>`` folders whose files were moved into content-addressed ones).

    Raises:
        ManifestError: the zoo has no manifest, or its rows fail validation (nothing written).
        IntegrityError, ArtifactError: a legacy folder's file is not the one its row lists
            (nothing committed).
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
            moved = _delete_legacy_files(zoo, table)
            return {"migrated": False, "rows": table.num_rows, "version": version, "moved": moved}
        table = read_manifest(zoo / MANIFEST_RELPATH, missing_ok=False)
        table = _content_addressed(zoo, table)
        # a Delta zoo's rows name content-addressed folders only: checked before anything is written
        validate_table(table, str(zoo / MANIFEST_RELPATH), legacy_paths=False)
        log.append(table)
        log.compact()  # files cut by id range (and the snapshot rewritten from the table)
        back, version = log.read()
        if back.num_rows != table.num_rows:  # pragma: no cover - a delta-rs fault
            raise ManifestError(f"migration of {zoo} read back {back.num_rows} rows of "
                                f"{table.num_rows}")
        moved = _delete_legacy_files(zoo, back)
        return {"migrated": True, "rows": back.num_rows, "version": version, "moved": moved}


def _files(row: dict) -> dict[str, tuple[str, int]]:
    """``{file name: (sha256, size)}`` of a row's files, the optional preview when it has one."""
    out = {name: (row[f"{short}_sha256"], row[f"{short}_size"]) for short, name in ARTIFACT_FILES.items()}
    out.update({name: (row[f"{short}_sha256"], row[f"{short}_size"])
                for short, name in OPTIONAL_FILES.items() if row.get(f"{short}_sha256")})
    return out


def _content_addressed(zoo: Path, table: pa.Table) -> pa.Table:
    """The table with every legacy ``policies/<id>`` row pointing at its content-addressed folder.

    Each legacy folder's files are copied (bounded reads, sha256 checked) into a staging folder
    renamed to ``policies/<id>/<digest>``; a folder already there (a rerun) is checked instead.
    """
    from ..registry.safe_read import hash_listed_file, read_listed_file

    validate_table(table, str(zoo / MANIFEST_RELPATH), legacy_paths=True)
    paths = table.column("artifact_path").to_pylist()
    rows = table.to_pylist()
    for i, row in enumerate(rows):
        if paths[i] != legacy_path(row["policy_id"]):
            continue
        hashes = {short: row[f"{short}_sha256"] for short in (*ARTIFACT_FILES, *OPTIONAL_FILES)}
        target = artifact_path(row["policy_id"], hashes)
        files = _files(row)
        if (zoo / target).is_dir():  # copied by an earlier, interrupted migration: check it
            for name, (sha, size) in files.items():
                if hash_listed_file(zoo, target, name, size) != sha:
                    raise IntegrityError(f"{target}/{name}", sha, "(another file)",
                                         detail="a folder of this digest holds other bytes")
        else:
            staging = Path(tempfile.mkdtemp(prefix=".migrate-", dir=zoo / paths[i]))
            try:
                for name, (sha, size) in files.items():
                    data = read_listed_file(zoo, paths[i], name, size)
                    got = hashlib.sha256(data).hexdigest()
                    if got != sha:
                        raise IntegrityError(f"{paths[i]}/{name}", sha, got)
                    (staging / name).write_bytes(data)
                os.rename(staging, zoo / target)
            finally:
                shutil.rmtree(staging, ignore_errors=True)
        paths[i] = target
    index = table.schema.get_field_index("artifact_path")
    return table.set_column(index, "artifact_path", pa.array(paths, pa.string()))


def _delete_legacy_files(zoo: Path, table: pa.Table) -> int:
    """Delete files left directly in ``policies/<id>`` folders of ids the table lists by digest."""
    moved = 0
    for pid, path in zip(table.column("policy_id").to_pylist(),
                         table.column("artifact_path").to_pylist(), strict=True):
        legacy = zoo / legacy_path(pid)
        if path == legacy_path(pid) or legacy.is_symlink() or not legacy.is_dir():
            continue
        names = set(ARTIFACT_FILES.values()) | set(OPTIONAL_FILES.values())
        left = [f for f in legacy.iterdir() if f.name in names and not f.is_symlink() and f.is_file()]
        for f in left:
            f.unlink()
        moved += bool(left)
    return moved

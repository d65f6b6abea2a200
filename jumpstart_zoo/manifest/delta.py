"""A local zoo's manifest as a Delta Lake table (delta-rs): appends that do not grow with the zoo.

Layout: ``<zoo>/manifests/policies.delta/`` (``_delta_log/`` plus Parquet data files). The table
is an append-only log of manifest rows. A publish appends its rows (new policies, and the rows
whose aliases it moved) in one Delta commit; every row carries

- ``revision``: the table version it was committed at, and
- ``schema_version``: the manifest schema version (:data:`~.schema.SCHEMA_VERSION`),

besides the manifest's own columns (:func:`~.schema.schema`). The manifest at table version
``V`` is, per ``policy_id``, the row with the highest ``revision`` among the files active at
``V``; so ``DeltaTable(version=V)`` (Delta's time travel) gives the zoo as it was, and a
publish writes one small file however large the zoo is. :meth:`ManifestLog.compact` rewrites
the latest rows, sorted by id, into files of about :data:`COMPACT_FILE_BYTES` (a Delta
``overwrite``: older versions stay readable until ``vacuum``) and refreshes the plain-Parquet
snapshot ``manifests/policies.parquet`` that Parquet readers and ``hf://`` zoos use.

Every file is hostile until checked. delta-rs parses only the log (after each log file is
checked to be a regular file within :data:`MAX_LOG_FILE_BYTES`); the data files it lists must be
plain names (``*.parquet``) inside the table folder, of the size the log records, and are read
by us through the bounded reader of :mod:`.store`, their rows validated like any manifest
(:func:`~.validate.validate_table`) before use. A table that needs Delta reader features
(deletion vectors, column mapping) or declares partitions is refused.
"""

from __future__ import annotations

import os
import re
import shutil
import stat
import threading
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from ..errors import ManifestError, RevisionNotFound
from .schema import SCHEMA_VERSION, SCHEMA_VERSION_KEY, check_schema, empty_table, schema

__all__ = ["DELTA_RELPATH", "REVISION_COLUMN", "SCHEMA_VERSION_COLUMN", "COMPACT_EVERY",
           "MAX_LOG_FILE_BYTES", "MAX_DATA_FILES", "ManifestLog", "log_for", "is_delta_zoo",
           "delta_schema", "stamp"]

#: Where a zoo keeps its Delta manifest, relative to the zoo root.
DELTA_RELPATH = "manifests/policies.delta"
#: Column holding the table version a row was committed at.
REVISION_COLUMN = "revision"
#: Column holding the manifest schema version of a row.
SCHEMA_VERSION_COLUMN = "schema_version"
#: A publish compacts the table when it has this many data files or more.
COMPACT_EVERY = 256
#: Size a compaction cuts the table's data files to (bytes; a publish reads about one).
COMPACT_FILE_BYTES = 1024**2
#: Largest ``_delta_log`` file (commit JSON or checkpoint) delta-rs is allowed to parse (bytes).
MAX_LOG_FILE_BYTES = 256 * 1024**2
#: Most data files a table version may list.
MAX_DATA_FILES = 100_000
#: Most rows all data files of one version may hold together.
MAX_TOTAL_ROWS = 20_000_000

_LOG_NAME_RE = re.compile(r"^(\d{20}\.(json|checkpoint\.parquet)|\d{20}\.checkpoint\.\d{10}\.\d{10}"
                          r"\.parquet|_last_checkpoint)$")
_DATA_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,200}\.parquet$")


def delta_schema() -> pa.Schema:
    """The Delta table's schema: the manifest schema plus ``revision`` and ``schema_version``."""
    base = schema()
    return pa.schema(list(base) + [pa.field(REVISION_COLUMN, pa.int64(), nullable=False),
                                   pa.field(SCHEMA_VERSION_COLUMN, pa.int64(), nullable=False)])


def stamp(rows: pa.Table, revision: int | pa.Array) -> pa.Table:
    """Manifest rows with ``revision`` (one value, or one per row) and ``schema_version`` added."""
    n = rows.num_rows
    rev = revision if isinstance(revision, pa.Array) else pa.array([revision] * n, pa.int64())
    table = rows.select(schema().names).cast(schema())
    table = table.append_column(pa.field(REVISION_COLUMN, pa.int64(), nullable=False), rev)
    return table.append_column(pa.field(SCHEMA_VERSION_COLUMN, pa.int64(), nullable=False),
                               pa.array([SCHEMA_VERSION] * n, pa.int64()))


def is_delta_zoo(zoo: str | Path) -> bool:
    """Whether ``zoo`` keeps its manifest as a Delta table."""
    return os.path.isdir(Path(zoo) / DELTA_RELPATH / "_delta_log")


@dataclass
class _File:
    """One data file read and validated: its rows (manifest schema) and their revisions."""

    key: tuple[int, int, int, int]
    rows: pa.Table
    revisions: np.ndarray


@dataclass(frozen=True)
class _Active:
    """A data file the log lists: name, size, and its ``policy_id`` statistics (hints only)."""

    name: str
    size: int
    rows: int | None
    low: str | None  # min policy_id (delta-rs truncates long values: a prefix, still <= min)
    high: str | None  # max policy_id (truncated values are bumped: still >= max)

    def may_hold(self, ids: set[str], prefixes: set[str]) -> bool:
        """Whether rows of ``ids`` or ids starting with one of ``prefixes`` may be in the file."""
        if self.low is None or self.high is None:
            return True
        return (any(self.low <= i <= self.high for i in ids)
                or any(self.low <= p + "\U0010ffff" and self.high >= p for p in prefixes))


@dataclass
class _State:
    """The latest version: its data files (listed, not necessarily read) and, once built, rows."""

    version: int
    active: list[_Active]
    table: pa.Table | None = None  # deduplicated, manifest schema (built on demand)

    @property
    def paths(self) -> list[str]:
        return [a.name for a in self.active]


class ManifestLog:
    """The Delta manifest of one local zoo (one instance per zoo and process: :func:`log_for`).

    Args:
        zoo: the zoo folder.
    """

    def __init__(self, zoo: str | Path):
        self.zoo = Path(zoo)
        self.path = self.zoo / DELTA_RELPATH
        self._lock = threading.RLock()
        self._dt: Any = None
        self._files: dict[str, _File] = {}
        self._log_checked: dict[str, int] = {}
        self._state: _State | None = None
        self._log_identity: tuple[Any, ...] | None = None

    # ---- reading -------------------------------------------------------------------------
    def _check_dirs(self) -> None:
        for folder in (self.zoo / "manifests", self.path, self.path / "_delta_log"):
            if folder.is_symlink():
                raise ManifestError(f"{folder} is a symlink; a zoo's manifest is read from its "
                                    "own folders")

    def _check_log(self) -> None:
        """Every log file delta-rs may parse is a regular file within the size bound."""
        self._check_dirs()
        log = self.path / "_delta_log"
        try:
            st = os.lstat(log)
            entries = list(os.scandir(log))
        except FileNotFoundError:
            raise ManifestError(f"{self.path} has no _delta_log folder") from None
        # The log folder and its oldest entry: a table removed and made anew (or a copy put in
        # its place) is forgotten, even where the filesystem reuses the folder's inode number; a
        # file's ctime cannot be set from user space, so a new file never matches an old one.
        names = sorted(e.name for e in entries if _LOG_NAME_RE.match(e.name))
        try:
            first = os.lstat(log / names[0]) if names else None
        except FileNotFoundError:  # cleaned up since the listing (a vacuum's log cleanup)
            first = None
        identity = (st.st_dev, st.st_ino, names[0] if names else None,
                    first.st_ino if first else None, first.st_ctime_ns if first else None)
        if identity != self._log_identity:
            self._dt, self._files, self._state, self._log_checked = None, {}, None, {}
            self._log_identity = identity
        for entry in entries:
            if not _LOG_NAME_RE.match(entry.name):
                continue  # delta-rs reads only these names (temporary commit files are others)
            st = entry.stat(follow_symlinks=False)
            if self._log_checked.get(entry.name) == st.st_size:
                continue
            if not stat.S_ISREG(st.st_mode):
                raise ManifestError(f"{entry.path} is not a regular file (a symlink, FIFO or "
                                    "folder in the Delta log)")
            if st.st_size > MAX_LOG_FILE_BYTES:
                raise ManifestError(f"{entry.path} is {st.st_size} bytes, more than the "
                                    f"{MAX_LOG_FILE_BYTES} a Delta log file may have")
            self._log_checked[entry.name] = st.st_size

    def _open(self, version: int | None = None) -> Any:
        """The ``DeltaTable`` at ``version`` (latest: the cached one, brought up to date)."""
        from deltalake import DeltaTable

        self._check_log()
        try:
            if version is None:
                if self._dt is None:
                    self._dt = DeltaTable(str(self.path))
                else:
                    self._dt.update_incremental()
                dt = self._dt
            else:
                dt = DeltaTable(str(self.path), version=version)
        except Exception as exc:  # delta-rs raises its own error types for a bad log
            if version is not None:
                raise RevisionNotFound(str(version), str(self.zoo), _first_line(exc)
                                       + self._versions_hint()) from None
            raise ManifestError(f"{self.path} is not a readable Delta table: {_first_line(exc)}") \
                from None
        protocol = dt.protocol()
        if protocol.min_reader_version > 1 or protocol.reader_features:
            raise ManifestError(f"{self.path} needs Delta reader version "
                                f"{protocol.min_reader_version} (features "
                                f"{protocol.reader_features}); this jumpstart-zoo reads version 1 "
                                "tables (no deletion vectors or column mapping)")
        if list(dt.metadata().partition_columns):
            raise ManifestError(f"{self.path} is partitioned by "
                                f"{list(dt.metadata().partition_columns)}; a zoo manifest is not")
        return dt

    def _versions_hint(self) -> str:
        try:
            return f"; table versions of this zoo: 0..{self.latest_version()}"
        except ManifestError:
            return ""

    def _active(self, dt: Any) -> list[_Active]:
        """The data files of a version (names checked), with their ``policy_id`` statistics."""
        actions = pa.table(dt.get_add_actions(flatten=True))
        names = [str(p) for p in actions.column("path").to_pylist()]
        sizes = [int(s) for s in actions.column("size_bytes").to_pylist()]
        n = len(names)

        def stats(column: str) -> list[Any]:
            return actions.column(column).to_pylist() if column in actions.column_names else [None] * n

        rows, low, high = stats("num_records"), stats("min.policy_id"), stats("max.policy_id")
        if len(names) > MAX_DATA_FILES:
            raise ManifestError(f"{self.path} lists {len(names)} data files, more than the "
                                f"{MAX_DATA_FILES} allowed; run `jumpstart-zoo compact`")
        for name in names:
            if not _DATA_NAME_RE.match(name):
                raise ManifestError(f"{self.path}: the Delta log lists data file {name[:200]!r}, "
                                    "which is not a plain '*.parquet' name inside the table "
                                    "folder")
        if sum(r or 0 for r in rows) > MAX_TOTAL_ROWS:
            raise ManifestError(f"{self.path}: its data files declare more than {MAX_TOTAL_ROWS} "
                                "rows")
        return [_Active(nm, sz, r, lo if isinstance(lo, str) else None,
                        hi if isinstance(hi, str) else None)
                for nm, sz, r, lo, hi in zip(names, sizes, rows, low, high, strict=True)]

    def _read_file(self, name: str, size: int) -> _File:
        """One data file: bounded read, schema checked, every row validated (cached)."""
        from .store import read_table_bytes
        from .validate import validate_table

        path = self.path / name
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            raise ManifestError(f"{path} is listed by the Delta log but missing (vacuumed, or "
                                "the table was copied incompletely)") from None
        if stat.S_ISLNK(st.st_mode) or not stat.S_ISREG(st.st_mode):
            raise ManifestError(f"{path} is not a regular file (a symlink, FIFO or folder "
                                "where the Delta log lists a data file)")
        key = (st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size)
        cached = self._files.get(name)
        if cached is not None and cached.key == key:
            return cached
        if st.st_size != size:
            raise ManifestError(f"{path} is {st.st_size} bytes; the Delta log says {size}")
        read = read_table_bytes(path, "manifest data file")
        if read is None:
            raise ManifestError(f"{path} vanished while it was read")
        table, key = read
        source = f"{path}"
        for column in (REVISION_COLUMN, SCHEMA_VERSION_COLUMN):
            if column not in table.column_names or not pa.types.is_integer(table.column(column).type):
                raise ManifestError(f"{source}: no integer column {column}; not a jumpstart-zoo "
                                    "Delta manifest")
            if table.column(column).null_count:
                raise ManifestError(f"{source}: column {column} has nulls")
        versions = pc.unique(table.column(SCHEMA_VERSION_COLUMN)).to_pylist()
        if versions and versions != [SCHEMA_VERSION]:
            raise ManifestError(f"{source} holds manifest schema_version {versions[:3]}; this "
                                f"jumpstart-zoo reads version {SCHEMA_VERSION}: upgrade the package")
        revisions = table.column(REVISION_COLUMN).to_numpy().astype(np.int64)
        rows = table.drop_columns([REVISION_COLUMN, SCHEMA_VERSION_COLUMN])
        meta = {SCHEMA_VERSION_KEY: str(SCHEMA_VERSION).encode()}
        rows = check_schema(rows.replace_schema_metadata(meta), source)
        rows = validate_table(rows, source)
        if len(revisions) and revisions.min() < 0:
            raise ManifestError(f"{source}: a negative revision")
        out = _File(key, rows, revisions)
        self._files[name] = out
        return out

    def _read_all(self, active: list[_Active], version: int) -> list[_File]:
        """Read (or take from the cache) data files, checked, in commit order."""
        files = [self._read_file(a.name, a.size) for a in active]
        # commit order (the log's file order is not): a compacted file first, appends after
        files.sort(key=lambda f: int(f.revisions.max()) if len(f.revisions) else -1)
        total = sum(f.rows.num_rows for f in files)
        if total > MAX_TOTAL_ROWS:
            raise ManifestError(f"{self.path}: its data files hold {total} rows, more than the "
                                f"{MAX_TOTAL_ROWS} allowed")
        for f in files:
            if len(f.revisions) and f.revisions.max() > version:
                raise ManifestError(f"{self.path}: a data file's rows claim revision "
                                    f"{int(f.revisions.max())}, after the table's version {version}")
        return files

    def _unchanged(self) -> bool:
        """Whether every cached data file is still the file read (same lstat identity)."""
        for name, cached in self._files.items():
            try:
                st = os.lstat(self.path / name)
            except OSError:
                return False
            if (st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size) != cached.key:
                return False
        return True

    def latest_version(self) -> int:
        """The newest table version (the log re-read)."""
        with self._lock:
            return self._refresh().version

    def _refresh(self) -> _State:
        """Bring the latest state up to date (only new data files are read).

        A zoo without a table yet is version -1 with no files.
        """
        if not is_delta_zoo(self.zoo):
            self._dt, self._files = None, {}
            self._state = _State(-1, [], table=empty_table())
            return self._state
        dt = self._open()
        version = int(dt.version())
        if self._state is not None and self._state.version == version and self._unchanged():
            return self._state
        active = self._active(dt)
        live = {a.name for a in active}
        for gone in set(self._files) - live:
            del self._files[gone]
        self._state = _State(version, active)
        return self._state

    def read(self, version: int | None = None) -> tuple[pa.Table, int]:
        """The manifest (latest row per id, validated) and the table version it is from.

        Raises:
            ManifestError: the log or a data file is malformed, oversized or fails validation.
            RevisionNotFound: ``version`` is not a version of this table (or was vacuumed).
        """
        with self._lock:
            if version is None:
                state = self._refresh()
                if state.table is None:
                    state.table = _latest(self._read_all(state.active, state.version),
                                          str(self.path))
                return state.table, state.version
            if version < 0:
                raise RevisionNotFound(str(version), str(self.zoo), "a table version is >= 0"
                                       + self._versions_hint())
            if not is_delta_zoo(self.zoo):
                raise RevisionNotFound(str(version), str(self.zoo), "the zoo has no Delta "
                                       "manifest yet (nothing published, or run `jumpstart-zoo "
                                       "migrate`)")
            dt = self._open(version)
            files = self._read_all(self._active(dt), int(dt.version()))
            return _latest(files, f"{self.path}@{version}"), int(dt.version())

    def rows_for(self, ids: list[str], pairs: set[tuple[str, str]]) -> pa.Table:
        """Latest rows of ``ids`` and of every alias holder of the ``(algorithm, dataset)`` pairs.

        Only the data files whose ``policy_id`` statistics may hold such rows are read (a
        publish reads the few files committed since it last looked, not the zoo); every row
        read is validated. The statistics are hints from the log: a log that lies about them
        can hide a row from this check, never make a bad row be used (full reads take every
        file).
        """
        with self._lock:
            state = self._refresh()
            wanted = set(ids)
            prefixes = {f"{a}/{d}/" for a, d in pairs}
            picked = [a for a in state.active if a.may_hold(wanted, prefixes)]
            if not picked:
                return empty_table()
            files = self._read_all(picked, state.version)
            parts, revs = [], []
            for f in files:
                pid = f.rows.column("policy_id")
                mask = pc.is_in(pid, value_set=pa.array(sorted(wanted), pa.string()))
                for p in prefixes:
                    mask = pc.or_(mask, pc.starts_with(pid, p))
                if pc.any(mask).as_py():
                    parts.append(f.rows.filter(mask))
                    revs.append(f.revisions[np.asarray(mask.to_numpy(zero_copy_only=False))])
            if not parts:
                return empty_table()
            latest = _latest([_File((0, 0, 0, 0), t, r) for t, r in zip(parts, revs, strict=True)],
                             str(self.path))
            has_alias = pc.fill_null(pc.greater(pc.list_value_length(latest.column("aliases")), 0),
                                     False)
            keep = pc.or_(pc.is_in(latest.column("policy_id"),
                                   value_set=pa.array(sorted(wanted), pa.string())), has_alias)
            return latest.filter(keep)

    # ---- writing (the caller holds the zoo lock) -----------------------------------------
    def append(self, rows: pa.Table) -> int:
        """Commit manifest rows (already validated) as the next table version; returns it.

        Creates the table when the zoo has none (atomically: built beside, then renamed).

        Raises:
            ManifestError: another writer committed without the zoo lock meanwhile.
        """
        from deltalake import write_deltalake

        with self._lock:
            if not is_delta_zoo(self.zoo):
                self._create(rows)
                return 0
            state = self._refresh()
            target = state.version + 1
            stamped = stamp(rows, target)
            # merge: a table written before a nullable column was added takes it on
            write_deltalake(self._dt, stamped, mode="append", schema_mode="merge")
            got = int(self._dt.version())
            if got != target:
                raise ManifestError(f"{self.path}: commit landed at version {got}, expected "
                                    f"{target}; another writer bypassed the zoo lock")
            self._remember(state.paths, stamped)
            return got

    def _remember(self, before: list[str], stamped: pa.Table) -> None:
        """Take the version just committed as the latest state, and cache its new rows.

        The one new data file's rows are the ones just written: no need to read them back.
        """
        active = self._active(self._dt)
        self._state = _State(int(self._dt.version()), active)
        new = {a.name for a in active} - set(before)
        if len(new) != 1:
            return
        [name] = new
        try:
            st = os.lstat(self.path / name)
        except OSError:
            return
        rows = stamped.drop_columns([REVISION_COLUMN, SCHEMA_VERSION_COLUMN])
        revisions = stamped.column(REVISION_COLUMN).to_numpy().astype(np.int64)
        self._files[name] = _File((st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size), rows,
                                  revisions)

    def _create(self, rows: pa.Table) -> None:
        from deltalake import write_deltalake

        self._check_dirs()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.parent / f".policies.delta.incomplete-{os.getpid()}-{uuid.uuid4().hex}"
        try:
            write_deltalake(str(tmp), stamp(rows, 0), mode="error", name="jumpstart-zoo manifest",
                            description=f"jumpstart-zoo manifest, schema version {SCHEMA_VERSION}")
            os.rename(tmp, self.path)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self._dt = None
        self._state = None

    def needs_compaction(self) -> bool:
        """Whether the state last seen has :data:`COMPACT_EVERY` data files or more.

        Called right after this process's commit, under the lock: that state is the latest.
        """
        with self._lock:
            state = self._state if self._state is not None else self._refresh()
            return len(state.active) >= COMPACT_EVERY

    def compact(self, *, vacuum_hours: float | None = None) -> dict[str, int]:
        """Rewrite the latest rows sorted by id in ~1 MiB files; refresh the Parquet snapshot.

        With ``vacuum_hours``, data files no version newer than that many hours needs are
        deleted (older versions stop being readable) and expired log entries cleaned.

        Returns:
            ``{"version", "rows", "files_before", "vacuumed"}``.
        """
        from deltalake import write_deltalake

        from .store import MANIFEST_RELPATH, write_manifest_atomic

        with self._lock:
            state = self._refresh()
            files = self._read_all(state.active, state.version)
            table = _latest(files, str(self.path))
            before = len(state.active)
            revisions = _revisions_of(files)
            # sorted by id and cut into files of ~COMPACT_FILE_BYTES: each file's policy_id
            # statistics then cover a narrow range, so a publish reads one of them, not all
            order = pc.sort_indices(table, sort_keys=[("policy_id", "ascending")])
            write_deltalake(self._dt, stamp(table.take(order), revisions.take(order)),
                            mode="overwrite", schema_mode="overwrite",
                            target_file_size=COMPACT_FILE_BYTES)
            version = int(self._dt.version())
            snapshot = table.replace_schema_metadata({
                SCHEMA_VERSION_KEY: str(SCHEMA_VERSION).encode(),
                b"jumpstart_zoo.delta_version": str(version).encode()})
            write_manifest_atomic(snapshot, self.zoo / MANIFEST_RELPATH)
            vacuumed = 0
            if vacuum_hours is not None:
                vacuumed = len(self._dt.vacuum(retention_hours=int(vacuum_hours), dry_run=False,
                                               enforce_retention_duration=False))
                self._dt.cleanup_metadata()
            self._refresh()
            return {"version": version, "rows": table.num_rows, "files_before": before,
                    "vacuumed": vacuumed}


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:300]


def _keep(files: list[_File], source: str) -> tuple[pa.Table, np.ndarray]:
    """All rows concatenated and the sorted positions of the latest row of each id."""
    table = pa.concat_tables([f.rows for f in files]) if files else empty_table()
    revisions = np.concatenate([f.revisions for f in files]) if files else np.zeros(0, np.int64)
    if table.num_rows == 0:
        return table, np.zeros(0, np.int64)
    codes = pc.dictionary_encode(table.column("policy_id")).combine_chunks().indices
    codes = codes.to_numpy().astype(np.int64)
    pairs = (codes << 32) | revisions
    if len(np.unique(pairs)) != len(pairs):
        _, first, counts = np.unique(pairs, return_index=True, return_counts=True)
        bad = table.column("policy_id")[int(first[np.argmax(counts > 1)])].as_py()
        raise ManifestError(f"{source}: policy {bad!r} appears twice at the same revision")
    order = np.argsort(revisions, kind="stable")[::-1]
    _, last = np.unique(codes[order], return_index=True)
    return table, np.sort(order[last])


def _latest(files: list[_File], source: str) -> pa.Table:
    """The manifest of a version: per id the row with the highest revision, in commit order."""
    table, keep = _keep(files, source)
    if len(keep) == table.num_rows:
        return table.combine_chunks()
    return table.take(pa.array(keep)).combine_chunks()


def _revisions_of(files: list[_File]) -> pa.Array:
    """The revision of each row of :func:`_latest` of ``files`` (same order)."""
    _, keep = _keep(files, "manifest")
    revisions = np.concatenate([f.revisions for f in files]) if files else np.zeros(0, np.int64)
    return pa.array(revisions[keep], pa.int64())


_LOGS: dict[str, ManifestLog] = {}
_LOGS_LOCK = threading.Lock()


def log_for(zoo: str | Path) -> ManifestLog:
    """The process's :class:`ManifestLog` of a zoo folder (one per resolved path)."""
    key = str(Path(zoo).expanduser().resolve())
    with _LOGS_LOCK:
        log = _LOGS.get(key)
        if log is None:
            log = _LOGS[key] = ManifestLog(key)
        return log

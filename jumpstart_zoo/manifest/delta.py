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
the latest rows into one file (a Delta ``overwrite``: older versions stay readable until
``vacuum``) and refreshes the plain-Parquet snapshot ``manifests/policies.parquet`` that Parquet
readers and ``hf://`` zoos use.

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
from dataclasses import dataclass, field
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


@dataclass
class _State:
    """The latest version's rows: data files in revision order and the latest row of each id."""

    version: int
    paths: list[str]
    table: pa.Table | None = None  # deduplicated, manifest schema (built on demand)
    indexed: set[str] = field(default_factory=set)  # data files the index has taken in
    index: dict[str, tuple[int, str, int]] = field(default_factory=dict)  # id -> (rev, file, row)
    holders: dict[tuple[str, str], set[str]] = field(default_factory=dict)  # (algo, ds) -> ids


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
        self._log_identity: tuple[int, int] | None = None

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
        identity = (st.st_dev, st.st_ino)
        if identity != self._log_identity:  # a table removed and made anew: forget the old one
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

    def _active(self, dt: Any) -> list[tuple[str, int]]:
        """``(file name, size)`` of the data files of a version, checked, in commit order."""
        actions = dt.get_add_actions(flatten=True)
        names = [str(p) for p in _column(actions, "path")]
        sizes = [int(s) for s in _column(actions, "size_bytes")]
        if len(names) > MAX_DATA_FILES:
            raise ManifestError(f"{self.path} lists {len(names)} data files, more than the "
                                f"{MAX_DATA_FILES} allowed; run `jumpstart-zoo compact`")
        for name in names:
            if not _DATA_NAME_RE.match(name):
                raise ManifestError(f"{self.path}: the Delta log lists data file {name[:200]!r}, "
                                    "which is not a plain '*.parquet' name inside the table "
                                    "folder")
        return list(zip(names, sizes, strict=True))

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

    def _files_of(self, dt: Any) -> tuple[list[str], list[_File]]:
        active = self._active(dt)
        files = [self._read_file(name, size) for name, size in active]
        # commit order (the log's file order is not): a compacted file first, appends after
        ranked = sorted(zip(active, files, strict=True),
                        key=lambda p: int(p[1].revisions.max()) if len(p[1].revisions) else -1)
        active, files = [a for a, _ in ranked], [f for _, f in ranked]
        total = sum(f.rows.num_rows for f in files)
        if total > MAX_TOTAL_ROWS:
            raise ManifestError(f"{self.path}: its data files hold {total} rows, more than the "
                                f"{MAX_TOTAL_ROWS} allowed")
        version = dt.version()
        for (name, _), f in zip(active, files, strict=True):
            if len(f.revisions) and f.revisions.max() > version:
                raise ManifestError(f"{self.path / name}: rows claim revision "
                                    f"{int(f.revisions.max())}, after the table's version {version}")
        return [name for name, _ in active], files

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
        names, _ = self._files_of(dt)
        live = set(names)
        for gone in set(self._files) - live:
            del self._files[gone]
        old = self._state
        state = _State(version, names)
        if old is not None and old.indexed <= live:  # only appends since: keep the index
            state.indexed, state.index, state.holders = old.indexed, old.index, old.holders
        self._state = state
        return state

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
                    state.table = _latest(state.paths, [self._files[n] for n in state.paths],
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
            names, files = self._files_of(dt)
            return _latest(names, files, f"{self.path}@{version}"), int(dt.version())

    def rows_for(self, ids: list[str], pairs: set[tuple[str, str]]) -> pa.Table:
        """Latest rows of ``ids`` and of every alias holder of the ``(algorithm, dataset)`` pairs."""
        with self._lock:
            state = self._refresh()
            new = [n for n in state.paths if n not in state.indexed]
            if new:
                _index(state, new, self._files)
            wanted = set(ids)
            for pair in pairs:
                wanted |= state.holders.get(pair, set())
            picks = sorted(state.index[i] for i in wanted if i in state.index)  # commit order
            if not picks:
                return empty_table()
            return pa.concat_tables([self._files[name].rows.slice(r, 1) for _, name, r in picks])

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
        """Cache the rows just committed as the one new data file (no need to read them back)."""
        names = {str(p) for p in _column(self._dt.get_add_actions(flatten=True), "path")}
        new = names - set(before)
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
        """Whether the latest version has :data:`COMPACT_EVERY` data files or more."""
        with self._lock:
            return len(self._refresh().paths) >= COMPACT_EVERY

    def compact(self, *, vacuum_hours: float | None = None) -> dict[str, int]:
        """Rewrite the latest rows as one data file and refresh ``manifests/policies.parquet``.

        With ``vacuum_hours``, data files no version newer than that many hours needs are
        deleted (older versions stop being readable) and expired log entries cleaned.

        Returns:
            ``{"version", "rows", "files_before", "vacuumed"}``.
        """
        from deltalake import write_deltalake

        from .store import MANIFEST_RELPATH, write_manifest_atomic

        with self._lock:
            table, _ = self.read()
            state = self._refresh()
            before = len(state.paths)
            revisions = _revisions_of([self._files[n] for n in state.paths])
            write_deltalake(self._dt, stamp(table, revisions), mode="overwrite",
                            schema_mode="overwrite")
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


def _column(table: Any, name: str) -> list[Any]:
    """A column of the arro3 table delta-rs returns, as Python values."""
    return pa.table(table).column(name).to_pylist()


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


def _latest(names: list[str], files: list[_File], source: str) -> pa.Table:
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


def _index(state: _State, names: list[str], files: dict[str, _File]) -> None:
    """Take data files into ``state.index`` (latest row of each id) and ``state.holders``."""
    touched: set[str] = set()
    for name in names:
        f = files[name]
        ids = f.rows.column("policy_id").to_pylist()
        for r_no, (pid, rev) in enumerate(zip(ids, f.revisions.tolist(), strict=True)):
            old = state.index.get(pid)
            if old is None or rev >= old[0]:
                state.index[pid] = (rev, name, r_no)
                touched.add(pid)
        state.indexed.add(name)
    for pid in touched:
        _, name, r_no = state.index[pid]
        rows = files[name].rows
        pair = (rows.column("algorithm")[r_no].as_py(), rows.column("dataset")[r_no].as_py())
        held = state.holders.setdefault(pair, set())
        if rows.column("aliases")[r_no].as_py():
            held.add(pid)
        else:
            held.discard(pid)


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

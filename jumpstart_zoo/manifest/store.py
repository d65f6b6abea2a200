"""Reading and atomically replacing one Parquet file of a zoo's manifests, and the zoo lock.

The files: ``manifests/policies.parquet`` (the Delta table's snapshot, or the whole manifest of a
zoo in the one-file format of earlier versions), ``manifests/evaluations.parquet``, and each data
file of the Delta table (:mod:`.delta` reads them through :func:`read_table_bytes`).

Readers never see a torn file: the file is opened once, its identity taken from that open
handle (``fstat``: device, inode, mtime, size), its bytes read into memory through the same
handle — at most :data:`MAX_TABLE_BYTES` — and parsed from the buffer. A writer's ``os.replace``
swaps the directory entry, never the bytes behind an open handle, so a reader gets the old file
or the new one whole; the identity key tells a cache which one it holds.
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..errors import ManifestError, ZooLocked
from .schema import check_schema, empty_table

__all__ = ["MANIFEST_RELPATH", "LOCK_NAME", "LOCK_TIMEOUT_S", "MAX_TABLE_BYTES", "zoo_lock",
           "FileKey", "read_table_bytes", "read_manifest", "read_manifest_keyed", "write_manifest_atomic"]

#: Where a zoo keeps its manifest, relative to the zoo root.
MANIFEST_RELPATH = "manifests/policies.parquet"
#: The lock file every writer of a zoo's tables holds, relative to the zoo root.
LOCK_NAME = ".zoo.lock"
#: Seconds a writer waits for the zoo lock before giving up with :class:`ZooLocked`
#: (``JUMPSTART_ZOO_LOCK_TIMEOUT`` overrides it).
LOCK_TIMEOUT_S = 600.0
#: Largest table file read (bytes); the study's 162,864-row manifest is far below it.
MAX_TABLE_BYTES = 1 << 30
#: Most rows a table may declare (the study's manifest has 162,864).
MAX_TABLE_ROWS = 10_000_000
#: Most bytes the text of a table may decode to: a dictionary-encoded column stores a value
#: once and repeats it per row, so a small file could otherwise expand to gigabytes.
MAX_TEXT_BYTES = 1 << 30
#: Longest single text value (bytes).
MAX_TEXT_VALUE_BYTES = 1 << 20

#: ``(st_dev, st_ino, st_mtime_ns, st_size)`` of the file a table was read from.
FileKey = tuple[int, int, int, int]


@contextlib.contextmanager
def zoo_lock(zoo: str | Path, timeout: float | None = None) -> Iterator[None]:
    """Hold ``<zoo>/.zoo.lock`` (every writer of a zoo's tables does).

    Raises:
        ZooLocked: the lock was not free within ``timeout`` seconds (default
            :data:`LOCK_TIMEOUT_S`).
    """
    from filelock import FileLock, Timeout

    if timeout is None:
        try:
            timeout = float(os.environ.get("JUMPSTART_ZOO_LOCK_TIMEOUT", LOCK_TIMEOUT_S))
        except ValueError:
            timeout = LOCK_TIMEOUT_S
    wait = timeout
    lock = FileLock(str(Path(zoo) / LOCK_NAME), timeout=wait)
    try:
        # a publish holds the lock for milliseconds: poll often, or waiters idle between holders
        lock.acquire(poll_interval=0.005)
    except Timeout:
        raise ZooLocked(str(zoo), wait) from None
    try:
        yield
    finally:
        lock.release()


def read_table_bytes(path: str | Path, what: str = "manifest") -> tuple[pa.Table, FileKey] | None:
    """Parse a Parquet file read through one handle; None when it does not exist.

    Raises:
        ManifestError: not a regular file, larger than :data:`MAX_TABLE_BYTES`, or not Parquet.
    """
    path = Path(path)
    if path.parent.is_symlink():
        raise ManifestError(f"{path.parent} is a symlink; a zoo's tables are read from its own "
                            "manifests/ folder")
    try:  # O_NONBLOCK: a FIFO planted as the file must not hang the open
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except FileNotFoundError:
        return None
    except OSError as exc:  # ELOOP: a symlink
        raise ManifestError(f"{path} cannot be opened as a {what} ({exc.strerror}); it must be a "
                            "regular file, not a symlink") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ManifestError(f"{path} is not a regular file")
        if st.st_size > MAX_TABLE_BYTES:
            raise ManifestError(f"{path} is {st.st_size} bytes, more than the {MAX_TABLE_BYTES} "
                                f"a {what} may have")
        with os.fdopen(os.dup(fd), "rb") as f:
            data = f.read(st.st_size + 1)
    finally:
        os.close(fd)
    if len(data) != st.st_size:
        raise ManifestError(f"{path} changed size while it was read")
    try:
        table = _parse_bounded(data, str(path), what)
    except ManifestError:
        raise
    except (pa.ArrowException, OSError, ValueError, KeyError, TypeError) as exc:
        raise ManifestError(f"{path} is not a readable Parquet {what}: "
                            f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    return table, (st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size)


def _text_columns(schema: pa.Schema) -> list[str]:
    return [f.name for f in schema
            if pa.types.is_string(f.type) or pa.types.is_large_string(f.type)
            or (pa.types.is_list(f.type) and pa.types.is_string(f.type.value_type))]


def _parse_bounded(data: bytes, source: str, what: str) -> pa.Table:
    """Parse Parquet bytes with text kept dictionary-encoded until its decoded size is known.

    Raises:
        ManifestError: more rows than :data:`MAX_TABLE_ROWS`, a text value longer than
            :data:`MAX_TEXT_VALUE_BYTES`, or text decoding to more than :data:`MAX_TEXT_BYTES`.
    """
    probe = pq.ParquetFile(pa.BufferReader(data))
    rows = probe.metadata.num_rows
    if rows > MAX_TABLE_ROWS:
        raise ManifestError(f"{source} declares {rows} rows, more than the {MAX_TABLE_ROWS} a "
                            f"{what} may have")
    text = _text_columns(probe.schema_arrow)
    leaves = [probe.schema.column(i).path for i in range(len(probe.schema))
              if probe.schema.column(i).physical_type == "BYTE_ARRAY"
              and probe.schema.column(i).path.split(".")[0] in text]
    table = pq.ParquetFile(pa.BufferReader(data), read_dictionary=leaves).read()
    total = 0
    for name in text:
        for chunk in table.column(name).chunks:
            values = chunk.values if pa.types.is_list(chunk.type) else chunk
            if pa.types.is_dictionary(values.type):
                lengths = pc.binary_length(values.dictionary)
                longest = pc.max(lengths).as_py() or 0
                total += pc.sum(pc.take(lengths, values.indices)).as_py() or 0
            else:
                lengths = pc.binary_length(values)
                longest = pc.max(lengths).as_py() or 0
                total += pc.sum(lengths).as_py() or 0
            if longest > MAX_TEXT_VALUE_BYTES:
                raise ManifestError(f"{source}: column {name} holds a value of {longest} bytes, "
                                    f"more than the {MAX_TEXT_VALUE_BYTES} allowed")
            if total > MAX_TEXT_BYTES:
                raise ManifestError(f"{source}: its text decodes to more than {MAX_TEXT_BYTES} "
                                    "bytes")
    columns = [pc.cast(table.column(f.name), _plain(f.type)) if f.name in text else table.column(f.name)
               for f in table.schema]
    fields = [pa.field(f.name, _plain(f.type), f.nullable) for f in table.schema]
    return pa.Table.from_arrays(columns, schema=pa.schema(fields, metadata=table.schema.metadata))


def _plain(kind: pa.DataType) -> pa.DataType:
    """The type with dictionary encoding removed (``dictionary<string>`` → ``string``)."""
    if pa.types.is_dictionary(kind):
        return kind.value_type
    if pa.types.is_list(kind) and pa.types.is_dictionary(kind.value_type):
        return pa.list_(kind.value_type.value_type)
    return kind


def read_manifest_keyed(path: str | Path, *, missing_ok: bool = True) -> tuple[pa.Table, FileKey | None]:
    """The manifest (validated) and the identity of the file it came from (None: no file).

    Raises:
        ManifestError: unreadable, of an unknown schema version, or a row fails validation.
    """
    from .validate import validate_table

    read = read_table_bytes(path)
    if read is None:
        if missing_ok:
            return empty_table(), None
        raise ManifestError(f"no manifest at {path}")
    table, key = read  # a one-file manifest: a zoo of an earlier version may name legacy folders
    return validate_table(check_schema(table, str(path)), str(path), legacy_paths=True), key


def read_manifest(path: str | Path, *, missing_ok: bool = True) -> pa.Table:
    """Read a manifest; a missing file is an empty manifest when ``missing_ok``.

    Raises:
        ManifestError: the file is not Parquet, not a manifest of a known schema version, or a
            row fails validation (:func:`~jumpstart_zoo.manifest.validate.validate_table`).
    """
    return read_manifest_keyed(path, missing_ok=missing_ok)[0]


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

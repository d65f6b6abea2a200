"""Artifact downloads: the bytes of a listed file, verified, found only through the registry.

The URL names a policy id (parsed by the id grammar) and one of the four artifact file names;
the folder comes from the manifest row, which must be the canonical folder of its id
(:func:`~jumpstart_zoo.manifest.validate.check_row_path`); the file is read within the root's
checks (no symlink, a regular file of exactly the recorded size) and compared with the recorded
sha256 before a byte is sent. No part of the URL is ever joined to a path.

A ``HEAD`` of a download answers from the manifest row alone (:func:`describe_listed`): the
same ``Content-Length``, ``X-Content-SHA256`` and ``X-Policy-Id`` a GET sends, without reading
(or hashing) the file; only a GET reads the bytes, and refuses them if they changed.

:func:`check_files` runs the same verified read over every file of a policy for its page, so
a file that its download would refuse is flagged on the page itself. The check of a large file
(:data:`CACHE_FROM_BYTES`) is cached per file identity (device, inode, size, mtime, ctime): a
page is advice, the download is the gate, and it always reads and hashes the bytes it sends.
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

from jumpstart_zoo.errors import ArtifactError, IntegrityError
from jumpstart_zoo.hashing import sha256_bytes
from jumpstart_zoo.ids import PolicyId
from jumpstart_zoo.manifest.schema import ARTIFACT_FILES, OPTIONAL_FILES
from jumpstart_zoo.manifest.validate import check_row_path
from jumpstart_zoo.registry.registry import Registry

__all__ = ["VerifiedFile", "ListedFile", "read_verified", "describe_listed", "MEDIA_TYPES", "check_files",
           "FILE_PROBLEMS"]

MEDIA_TYPES = {"model.safetensors": "application/octet-stream", "config.json": "application/json",
               "provenance.json": "application/json", "README.md": "text/markdown; charset=utf-8"}
_SHORT = {name: short for short, name in {**ARTIFACT_FILES, **OPTIONAL_FILES}.items()}
_RETRIES = 3  # a publish may replace the manifest (and collect the old folder) mid-read


@dataclass(frozen=True)
class VerifiedFile:
    """A file's bytes with the id and sha256 they were checked against."""

    policy_id: str
    name: str
    sha256: str
    data: bytes


@dataclass(frozen=True)
class ListedFile:
    """A file as its manifest row lists it: the resolved id, name, sha256 and size in bytes."""

    policy_id: str
    name: str
    sha256: str
    size: int


def describe_listed(registry: Registry, pid: PolicyId, name: str) -> ListedFile:
    """What the manifest records of artifact file ``name`` of policy ``pid`` (no file is read).

    Raises:
        PolicyNotFound: no such (published) policy.
        ManifestError: the row's folder is not the canonical folder of its id.
    """
    short = _SHORT[name]
    row = registry.resolve(pid)
    check_row_path(row, registry.url)
    return ListedFile(row["policy_id"], name, row[f"{short}_sha256"], int(row[f"{short}_size"]))


def read_verified(registry: Registry, pid: PolicyId, name: str) -> VerifiedFile:
    """The verified bytes of artifact file ``name`` of policy ``pid`` (aliases resolve).

    Args:
        registry: the site's zoo.
        pid: a parsed policy id.
        name: one of the four artifact file names (checked by the caller,
            :func:`jumpstart_site.params.artifact_name`).

    Raises:
        PolicyNotFound: no such (published) policy.
        IntegrityError: the bytes differ from the recorded sha256; nothing is sent.
        ArtifactError: the file is missing, not regular, or of another size.
    """
    short = _SHORT[name]
    for attempt in range(_RETRIES):
        key = registry.root.stat_key()
        row = registry.resolve(pid)
        path = check_row_path(row, registry.url)
        try:
            data = registry.root.read_file(path, name, int(row[f"{short}_size"]))
        except ArtifactError:
            if attempt == _RETRIES - 1 or registry.root.stat_key() == key:
                raise
            continue
        expected = row[f"{short}_sha256"]
        actual = sha256_bytes(data)
        if actual != expected:
            raise IntegrityError(f"{registry.url}/{path}/{name}", expected, actual)
        return VerifiedFile(row["policy_id"], name, expected, data)
    raise AssertionError("unreachable")  # pragma: no cover


#: What a page says of a file that failed its check (the exception's text may name server paths).
FILE_PROBLEMS = {
    "IntegrityError": "its bytes differ from the sha256 the manifest records",
    "ArtifactError": "missing, not a regular file, a link, or not of the recorded size",
}
_CACHE_SIZE = 4096
#: Files at least this large have their check cached; smaller ones are read back on every page.
CACHE_FROM_BYTES = 8 << 20
_checked: OrderedDict[tuple[Any, ...], str | None] = OrderedDict()
_checked_lock = threading.Lock()


def _identity(registry: Registry, path: str, name: str) -> tuple[Any, ...] | None:
    """A local file's identity for the cache (None: not local, or no such file)."""
    from jumpstart_zoo.registry.roots import LocalRoot

    if not isinstance(registry.root, LocalRoot):
        return None
    try:
        st = os.lstat(registry.root.path / path / name)
    except OSError:
        return None
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def _check(registry: Registry, row: dict[str, Any], path: str, name: str) -> str | None:
    """None if ``name`` reads back with the row's size and sha256, else the error's type name."""
    short = _SHORT[name]
    expected = row[f"{short}_sha256"]
    size = int(row[f"{short}_size"])
    ident = _identity(registry, path, name) if size >= CACHE_FROM_BYTES else None
    key = (registry.url, path, name, expected, ident)
    if ident is not None:
        with _checked_lock:
            if key in _checked:
                _checked.move_to_end(key)
                return _checked[key]
    try:
        data = registry.root.read_file(path, name, size)
        problem = None if sha256_bytes(data) == expected else "IntegrityError"
    except IntegrityError:
        problem = "IntegrityError"
    except ArtifactError:
        problem = "ArtifactError"
    if ident is not None and ident == _identity(registry, path, name):
        with _checked_lock:
            _checked[key] = problem
            while len(_checked) > _CACHE_SIZE:
                _checked.popitem(last=False)
    return problem


def check_files(registry: Registry, row: dict[str, Any]) -> list[dict[str, Any]]:
    """Every file of a policy's row (the four artifact files and a preview) read back and checked.

    The same read as a download (:func:`read_verified`): the row's canonical folder, no link,
    a regular file of the recorded size, the recorded sha256.

    Returns:
        ``[{"name", "sha256", "size", "verified", "problem"}]`` in the manifest's file order;
        ``problem`` is one of :data:`FILE_PROBLEMS`' texts, or None when verified.

    Raises:
        ManifestError: the row's folder is not the canonical one of its id and hashes.
    """
    path = check_row_path(row, registry.url)
    out = []
    for short, name in {**ARTIFACT_FILES, **OPTIONAL_FILES}.items():
        if not row.get(f"{short}_sha256"):
            continue
        problem = _check(registry, row, path, name)
        out.append({"name": name, "sha256": row[f"{short}_sha256"], "size": row[f"{short}_size"],
                    "verified": problem is None,
                    "problem": None if problem is None else FILE_PROBLEMS[problem]})
    return out

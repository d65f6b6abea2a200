"""Zoo roots: a local folder, or a Hugging Face repo read through ``huggingface_hub``.

A zoo root holds its manifest and one content-addressed folder per published version of a
policy, ``policies/<algorithm>/<dataset>/<selector>/<digest>/``
(:mod:`jumpstart_zoo.artifacts.layout`). A local zoo's manifest is the Delta table
``manifests/policies.delta`` (:mod:`jumpstart_zoo.manifest.delta`; its table versions are the
zoo's revisions), or, for a zoo of an earlier version not yet migrated, the one file
``manifests/policies.parquet``. An ``hf://`` zoo is read from that Parquet file, the snapshot
``jumpstart-zoo compact`` writes. A Hugging Face zoo is a model repo with that
layout; files come through ``hf_hub_download`` / ``snapshot_download`` with the requested
``revision``, so the HF cache (``HF_HOME`` / ``HF_HUB_CACHE``) and ``HF_HUB_OFFLINE=1`` are
honoured exactly as huggingface_hub implements them.
"""

from __future__ import annotations

import os
import re
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import pyarrow as pa

from ..errors import RevisionNotFound, ZooNotFound
from ..manifest.delta import is_delta_zoo, log_for
from ..manifest.store import MANIFEST_RELPATH, read_manifest_keyed
from ..paths import default_zoo
from .safe_read import hash_listed_file, read_listed_file

__all__ = ["ZooRoot", "LocalRoot", "HfRoot", "open_root", "HF_PREFIX"]

HF_PREFIX = "hf://"
_HF_REPO_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,95}/[A-Za-z0-9][A-Za-z0-9._-]{0,95}$")


class ZooRoot(ABC):
    """Where a zoo's manifest and artifact folders are read from."""

    url: str
    revision: str | None
    writable: bool

    @abstractmethod
    def manifest_path(self) -> Path:
        """Local path of the manifest file (a local zoo's may not exist yet: no policies)."""

    @abstractmethod
    def fetch(self, artifact_path: str) -> Path:
        """Local folder holding the artifact files at ``artifact_path`` (relative to the root)."""

    @abstractmethod
    def read_file(self, artifact_path: str, name: str, size: int) -> bytes:
        """The bytes of one listed artifact file, read within the checks of :mod:`.safe_read`."""

    @abstractmethod
    def hash_file(self, artifact_path: str, name: str, size: int) -> str:
        """The sha256 (hex) of one listed artifact file, streamed within the same checks."""

    def stat_key(self) -> Any:
        """A cheap fingerprint of the manifest: equal keys, same manifest (None: none yet).

        For a Parquet manifest the file's (device, inode, mtime_ns, size).
        """
        path = self.manifest_path()
        try:
            st = os.stat(path)
        except FileNotFoundError:
            return None
        return (st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size)

    def read_manifest(self) -> tuple[pa.Table, Any]:
        """The manifest, every row validated, and its :meth:`stat_key`."""
        return read_manifest_keyed(self.manifest_path())


class LocalRoot(ZooRoot):
    """A zoo in a local folder (created on first publish)."""

    writable = True

    def __init__(self, path: str | Path, revision: str | int | None = None):
        self.path = Path(path).expanduser().resolve()
        self.url = str(self.path)
        self.version: int | None = None
        if revision is not None:
            text = str(revision)
            if not text.isdigit() or len(text) > 18:
                raise RevisionNotFound(text[:60], self.url, "a local zoo's revisions are its "
                                       "manifest's table versions: 0, 1, 2, ...")
            self.version = int(text)
        self.revision = None if self.version is None else str(self.version)

    def manifest_path(self) -> Path:
        """``<root>/manifests/policies.parquet``: the snapshot, or a not yet migrated manifest."""
        return self.path / MANIFEST_RELPATH

    def stat_key(self) -> Any:
        """``("delta", version)`` for a Delta manifest, else the Parquet file's fingerprint."""
        if is_delta_zoo(self.path):
            if self.version is not None:
                return ("delta", self.version)
            return ("delta", log_for(self.path).latest_version())
        if self.version is not None:
            raise RevisionNotFound(str(self.version), self.url, "this zoo has no Delta manifest "
                                   "(nothing published yet, or run `jumpstart-zoo migrate`)")
        return super().stat_key()

    def read_manifest(self) -> tuple[pa.Table, Any]:
        """The manifest at this root's revision (latest by default) and its key."""
        if is_delta_zoo(self.path):
            table, version = log_for(self.path).read(self.version)
            return table, ("delta", version)
        self.stat_key()  # a revision asked of a zoo without a Delta manifest
        return super().read_manifest()

    def fetch(self, artifact_path: str) -> Path:
        """``<root>/<artifact_path>``."""
        return self.path / artifact_path

    def read_file(self, artifact_path: str, name: str, size: int) -> bytes:
        """``<root>/<artifact_path>/<name>``: no symlink on the way, regular, of ``size`` bytes."""
        return read_listed_file(self.path, artifact_path, name, size)

    def hash_file(self, artifact_path: str, name: str, size: int) -> str:
        """sha256 of ``<root>/<artifact_path>/<name>``, checked as :meth:`read_file`, streamed."""
        return hash_listed_file(self.path, artifact_path, name, size)


class HfRoot(ZooRoot):
    """A zoo in a Hugging Face model repo, read through huggingface_hub (and its cache)."""

    writable = False

    def __init__(self, repo_id: str, revision: str | None = None):
        if not _HF_REPO_RE.match(repo_id) or ".." in repo_id:
            raise ZooNotFound(f"{HF_PREFIX}{repo_id}", "an hf:// zoo is 'hf://<org>/<name>' (letters, "
                                                       "digits, '-', '_', '.'; at most 96 each)")
        self.repo_id = repo_id
        self.revision = revision
        self.url = f"{HF_PREFIX}{repo_id}"
        self._manifest: Path | None = None

    def _translate(self, exc: Exception, what: str) -> Exception:
        from huggingface_hub.errors import (
            EntryNotFoundError,
            LocalEntryNotFoundError,
            RepositoryNotFoundError,
        )
        from huggingface_hub.errors import RevisionNotFoundError as HfRevisionNotFound

        if isinstance(exc, HfRevisionNotFound):
            return RevisionNotFound(self.revision or "main", self.url, "no such revision on the Hub")
        if isinstance(exc, RepositoryNotFoundError):
            return ZooNotFound(self.url, "no such repository on the Hub (or it is private)")
        if isinstance(exc, LocalEntryNotFoundError):
            rev = self.revision or "main"
            return ZooNotFound(self.url, f"{what} of revision '{rev}' is not in the local Hugging "
                                         "Face cache and the Hub cannot be reached (HF_HUB_OFFLINE "
                                         "or no network)")
        if isinstance(exc, EntryNotFoundError):
            return ZooNotFound(self.url, f"{what} is not in the repository")
        from huggingface_hub.errors import HFValidationError

        if isinstance(exc, HFValidationError):
            return ZooNotFound(self.url, f"huggingface_hub refuses it: {str(exc).splitlines()[0][:200]}")
        return exc

    def manifest_path(self) -> Path:
        """The manifest file, downloaded (or found in the HF cache) once per root object."""
        if self._manifest is None:
            from huggingface_hub import hf_hub_download

            try:
                link = Path(hf_hub_download(self.repo_id, MANIFEST_RELPATH, revision=self.revision))
            except Exception as exc:
                raise self._translate(exc, MANIFEST_RELPATH) from None
            # snapshots/<commit>/manifests/policies.parquet links to the repo's blobs/<hash>
            blobs = link.parents[len(MANIFEST_RELPATH.split("/")) + 1] / "blobs"
            target = link.resolve()
            if link.is_symlink() and not target.is_relative_to(blobs.resolve()):
                raise ZooNotFound(self.url, f"{MANIFEST_RELPATH} of the snapshot links outside "
                                            "the repo's blobs folder")
            self._manifest = target
        return self._manifest

    def fetch(self, artifact_path: str) -> Path:
        """The artifact folder inside the repo snapshot (downloaded or from the cache)."""
        from huggingface_hub import snapshot_download

        try:
            snap = snapshot_download(self.repo_id, revision=self.revision,
                                     allow_patterns=[f"{artifact_path}/*"])
        except Exception as exc:
            raise self._translate(exc, artifact_path) from None
        folder = Path(snap) / artifact_path
        if not folder.is_dir():
            raise ZooNotFound(self.url, f"{artifact_path} is listed in the manifest but not in "
                                        f"the snapshot of revision '{self.revision or 'main'}'")
        return folder

    def read_file(self, artifact_path: str, name: str, size: int) -> bytes:
        """A file of the snapshot: its symlink must resolve into the repo's ``blobs/`` folder."""
        folder = self.fetch(artifact_path)
        snap = folder.parents[len(artifact_path.split("/")) - 1]
        return read_listed_file(snap, artifact_path, name, size, blobs=snap.parent.parent / "blobs")

    def hash_file(self, artifact_path: str, name: str, size: int) -> str:
        """sha256 of a file of the snapshot, checked as :meth:`read_file`, streamed."""
        folder = self.fetch(artifact_path)
        snap = folder.parents[len(artifact_path.split("/")) - 1]
        return hash_listed_file(snap, artifact_path, name, size, blobs=snap.parent.parent / "blobs")


def open_root(zoo: str | Path | ZooRoot | None = None, revision: str | None = None) -> ZooRoot:
    """A zoo root from a spec: None (the default local zoo), a path, or ``hf://org/name``."""
    if isinstance(zoo, ZooRoot):
        return zoo
    if zoo is None:
        return LocalRoot(default_zoo(), revision)
    text = str(zoo)
    if text.startswith(HF_PREFIX):
        return HfRoot(text[len(HF_PREFIX):], revision)
    return LocalRoot(text, revision)

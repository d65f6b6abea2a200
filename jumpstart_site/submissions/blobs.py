"""Content-addressed blobs: ``<data>/blobs/sha256/<aa>/<bb>/<64 hex>``, written once, verified on read.

A blob's path is computed from its sha256 (64 lower-case hex characters, checked), never from a
name a client sent. :meth:`BlobStore.put` moves a verified temporary file into place atomically
(``os.replace`` within one file system), so a reader sees the whole blob or none; putting a blob
that exists already keeps the existing one. :meth:`BlobStore.read` hashes what it read and
refuses bytes that do not match their address.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import tempfile
from pathlib import Path

from jumpstart_zoo.errors import IntegrityError

from ..errors import NotFound

__all__ = ["BlobStore"]

_SHA_RE = re.compile(r"^[0-9a-f]{64}$")
_CHUNK = 1 << 20


class BlobStore:
    """Blobs under ``root/blobs/sha256``.

    Args:
        root: the site's data folder.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root) / "blobs" / "sha256"
        self.tmp = Path(root) / "tmp"

    def path(self, sha256: str) -> Path:
        """Where the blob with this digest lives (the digest is validated first)."""
        if not isinstance(sha256, str) or not _SHA_RE.match(sha256):
            raise NotFound("blob", str(sha256)[:80], reason="a blob is named by 64 lower-case hex characters")
        return self.root / sha256[:2] / sha256[2:4] / sha256

    def has(self, sha256: str) -> bool:
        """Whether the blob is stored."""
        return self.path(sha256).is_file()

    def check_file(self, src: Path, sha256: str) -> None:
        """Hash the file at ``src`` again and compare it with the digest computed while receiving it.

        Raises:
            IntegrityError: ``src`` does not hash to ``sha256`` (``src`` is removed).
        """
        self.path(sha256)  # the digest is validated first
        actual = _sha256_file(src)
        if actual != sha256:
            src.unlink(missing_ok=True)
            raise IntegrityError(str(src.name), sha256, actual, detail="the upload changed while stored")

    def put_file(self, src: Path, sha256: str, *, checked: bool = False) -> Path:
        """Store the file at ``src`` whose sha256 the caller computed while receiving it.

        The file is hashed again here (unless ``checked``: the caller ran :meth:`check_file`
        already, e.g. outside a lock it now holds); on a mismatch nothing is stored. ``src`` is
        consumed (moved or removed).

        Raises:
            IntegrityError: ``src`` does not hash to ``sha256``.
        """
        dest = self.path(sha256)
        if not checked:
            self.check_file(src, sha256)
        if dest.is_file():
            src.unlink(missing_ok=True)
            return dest
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.replace(src, dest)
        except OSError:  # another file system: copy beside the target, then rename
            fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=".incoming-")
            os.close(fd)
            try:
                shutil.copyfile(src, tmp)
                os.replace(tmp, dest)
            finally:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
                src.unlink(missing_ok=True)
        return dest

    def put_bytes(self, data: bytes) -> str:
        """Store bytes; return their sha256."""
        sha = hashlib.sha256(data).hexdigest()
        if not self.has(sha):
            self.tmp.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.tmp, prefix="blob-")
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            self.put_file(Path(tmp), sha)
        return sha

    def read(self, sha256: str, max_bytes: int) -> bytes:
        """The blob's bytes, checked against its address.

        Raises:
            NotFound: no such blob.
            IntegrityError: it is larger than ``max_bytes`` or its bytes changed on disk.
        """
        path = self.path(sha256)
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            raise NotFound("blob", sha256) from None
        if size > max_bytes:
            raise IntegrityError(path.name, sha256, f"{size} bytes", detail=f"over the {max_bytes} allowed")
        data = path.read_bytes()
        actual = hashlib.sha256(data).hexdigest()
        if actual != sha256:
            raise IntegrityError(path.name, sha256, actual, detail="a stored blob changed on disk")
        return data


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()

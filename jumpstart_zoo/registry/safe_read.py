"""Reading an artifact file the manifest lists, without following a crafted path or size.

Before a byte is read: the path is the row's canonical folder (checked by the caller); each
folder on the way down from the zoo root is a real directory (``lstat``), never a symlink; the
file itself is opened with ``O_NOFOLLOW`` and must be a regular file (``fstat`` on the open
handle) whose size equals the manifest's; at most that many bytes are read. A Hugging Face
snapshot is the one place symlinks belong (each file links to its blob): there the link must
resolve into the repo's own ``blobs/`` folder.
"""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path

from ..errors import ArtifactError, IntegrityError

__all__ = ["MAX_FILE_BYTES", "read_listed_file", "hash_listed_file"]

_CHUNK = 1 << 20

#: Largest artifact file read, by name (bytes): the study's largest model (Diffusion Policy,
#: about 16M parameters) is under 100 MB; JSON files and the card are small.
MAX_FILE_BYTES: dict[str, int] = {"model.safetensors": 2 << 30, "config.json": 16 << 20,
                                  "provenance.json": 16 << 20, "README.md": 16 << 20}


def _open_checked(path: Path, size: int) -> int:
    """An fd of ``path``: the size within its cap, no symlink, a regular file of ``size`` bytes."""
    cap = MAX_FILE_BYTES.get(path.name, 16 << 20)
    if not 0 <= size <= cap:
        raise ArtifactError(str(path), f"the manifest lists {size} bytes; a {path.name} may have "
                                       f"at most {cap}")
    try:  # O_NONBLOCK: a FIFO planted as the file must not hang the open
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except FileNotFoundError:
        raise ArtifactError(str(path), "file listed in the manifest is missing") from None
    except OSError as exc:
        raise ArtifactError(str(path), f"cannot be opened as a regular file ({exc.strerror}); "
                                       "artifact files are never symlinks") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ArtifactError(str(path), "is not a regular file")
        if st.st_size != size:
            raise IntegrityError(str(path), str(size), str(st.st_size),
                                 detail=f"size is {st.st_size} bytes, the manifest records {size}")
    except BaseException:
        os.close(fd)
        raise
    return fd


def _short_read(path: Path, size: int, got: int) -> IntegrityError:
    return IntegrityError(str(path), str(size), str(got),
                          detail=f"{got} bytes could be read, the manifest records {size}")


def _open_bounded(path: Path, size: int) -> bytes:
    fd = _open_checked(path, size)
    try:
        buf = bytearray(size)
        view, got = memoryview(buf), 0
        with os.fdopen(os.dup(fd), "rb", buffering=0) as f:
            while got < size:
                n = f.readinto(view[got:])
                if not n:
                    break
                got += n
        view.release()
    finally:
        os.close(fd)
    if got != size:
        raise _short_read(path, size, got)
    return bytes(buf)


def _hash_bounded(path: Path, size: int) -> str:
    """sha256 (hex) of the file's first ``size`` bytes, read 1 MiB at a time (checked as above)."""
    fd = _open_checked(path, size)
    h = hashlib.sha256()
    try:
        buf = bytearray(min(size, _CHUNK) or 1)
        view, got = memoryview(buf), 0
        with os.fdopen(os.dup(fd), "rb", buffering=0) as f:
            while got < size:
                n = f.readinto(view[:min(_CHUNK, size - got)])
                if not n:
                    break
                h.update(view[:n])
                got += n
        view.release()
    finally:
        os.close(fd)
    if got != size:
        raise _short_read(path, size, got)
    return h.hexdigest()


def _check_dirs(base: Path, parts: list[str]) -> Path:
    """``base/parts...`` after checking each component is a real directory (no symlink)."""
    cur = base
    for part in parts:
        if part in ("", ".", "..") or "/" in part or "\x00" in part:
            raise ArtifactError(str(cur / part), "path component is not a plain name")
        cur = cur / part
        try:
            st = os.lstat(cur)
        except FileNotFoundError:
            raise ArtifactError(str(cur), "folder listed in the manifest is missing") from None
        if not stat.S_ISDIR(st.st_mode):
            raise ArtifactError(str(cur), "is not a directory (a symlink or a file): artifact "
                                          "paths never cross a symlink")
    return cur


def _listed_path(base: Path, artifact_path: str, name: str, blobs: Path | None) -> Path:
    """The file to open: ``base/artifact_path/name``, or the blob its snapshot link points to."""
    folder = _check_dirs(base, artifact_path.split("/"))
    path = folder / name
    if blobs is not None and path.is_symlink():
        target = path.resolve()
        if not target.is_relative_to(blobs.resolve()):
            raise ArtifactError(str(path), "links outside the snapshot's blobs folder")
        return target
    return path


def read_listed_file(base: Path, artifact_path: str, name: str, size: int, *,
                     blobs: Path | None = None) -> bytes:
    """The bytes of ``base/artifact_path/name``, read only if path and size are what they should be.

    Args:
        base: the zoo root (local) or the snapshot folder (``hf://``).
        artifact_path: the row's checked canonical folder, relative to ``base``.
        name: the file name (one of the four artifact files).
        size: the manifest's byte count for it.
        blobs: for a Hugging Face snapshot, the repo's ``blobs/`` folder the file's symlink
            must resolve into (None: no symlink allowed).

    Raises:
        ArtifactError: a missing file or folder, a symlink where none belongs, not a regular file.
        IntegrityError: the size differs from the manifest's.
    """
    return _open_bounded(_listed_path(base, artifact_path, name, blobs), size)


def hash_listed_file(base: Path, artifact_path: str, name: str, size: int, *,
                     blobs: Path | None = None) -> str:
    """The sha256 (hex) of ``base/artifact_path/name``, checked as :func:`read_listed_file`.

    The file is streamed through the hash 1 MiB at a time (never held whole), at most
    ``size`` bytes. Same arguments and errors as :func:`read_listed_file`.
    """
    return _hash_bounded(_listed_path(base, artifact_path, name, blobs), size)

"""A multipart/form-data body read as a stream, every part capped while it arrives.

Starlette's ``request.form()`` spools a whole file part before a handler sees it; here the body
is fed chunk by chunk to python-multipart's push parser and each part's bytes are counted as
they arrive, so an oversized part is refused after at most its cap plus one chunk, never
buffered whole. Parts are named by the server's table (:class:`PartSpec`): an unknown or repeated
name, a client filename with a path in it, or a missing required part is refused. File parts go
to a temporary file under the caller's folder (removed on any error); text parts stay in memory.

A caller that authenticates from the body itself (the HTML form's ``token`` field) passes
``before_files``: it is called with the text parts received so far when the first file part's
headers arrive, before a byte of that part is kept (and at the end of a body without file
parts). A refusal it raises ends the read there: nothing was written to disk, and the server
has read at most the chunk that held those headers.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import tempfile
from collections.abc import AsyncIterator, Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from python_multipart.multipart import MultipartParser, parse_options_header

from ..errors import InvalidSubmission, UploadTooLarge

__all__ = ["PartSpec", "Received", "Upload", "read_multipart"]

_BAD_FILENAME = re.compile(r"[/\\\x00-\x1f\x7f]|^\.\.?$|\.\.")


@dataclass(frozen=True)
class PartSpec:
    """One allowed part: its cap in bytes, whether it is a file, whether it must be present."""

    max_bytes: int
    is_file: bool = True
    required: bool = True


@dataclass
class Received:
    """A received part: ``path`` (file parts) or ``data`` (text parts), its size and sha256."""

    name: str
    size: int = 0
    sha256: str = ""
    path: Path | None = None
    data: bytes = b""
    filename: str | None = None

    def read(self) -> bytes:
        """The part's bytes (a file part is read back from its temporary file)."""
        return self.path.read_bytes() if self.path is not None else self.data


@dataclass
class Upload:
    """All parts of one body; :meth:`cleanup` removes the temporary files."""

    parts: dict[str, Received] = field(default_factory=dict)

    def text(self, name: str, default: str = "") -> str:
        """A text part decoded as UTF-8 (``default`` when absent)."""
        if name not in self.parts:
            return default
        try:
            return self.parts[name].read().decode("utf-8")
        except UnicodeDecodeError:
            raise InvalidSubmission(name, "is not UTF-8 text") from None

    def cleanup(self) -> None:
        """Remove every temporary file (idempotent)."""
        for part in self.parts.values():
            if part.path is not None:
                with contextlib.suppress(FileNotFoundError):
                    part.path.unlink()


class _Reader:
    """python-multipart callbacks that fill an :class:`Upload`, enforcing the specs."""

    def __init__(self, specs: Mapping[str, PartSpec], tmp_dir: Path,
                 before_files: Callable[[Upload], None] | None = None):
        self.specs, self.tmp_dir = specs, tmp_dir
        self.before_files = before_files
        self.upload = Upload()
        self._headers: dict[str, str] = {}
        self._field = b""
        self._value = b""
        self._part: Received | None = None
        self._spec: PartSpec | None = None
        self._hash: Any = None
        self._file: Any = None
        self._buffer = bytearray()

    # header callbacks
    def on_part_begin(self) -> None:
        self._headers, self._part = {}, None

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._value += data[start:end]

    def on_header_end(self) -> None:
        self._headers[self._field.decode("latin-1").lower()] = self._value.decode("latin-1")
        self._field = self._value = b""

    def on_headers_finished(self) -> None:
        kind, options = parse_options_header(self._headers.get("content-disposition", ""))
        if kind != b"form-data" or b"name" not in options:
            raise InvalidSubmission("request", "every part needs 'Content-Disposition: form-data; name=...'")
        name = options[b"name"].decode("utf-8", "replace")
        if name not in self.specs:
            raise InvalidSubmission(name, "is not a part of a submission", sorted(self.specs))
        if name in self.upload.parts:
            raise InvalidSubmission(name, "was sent twice")
        filename = options.get(b"filename")
        fname = None if filename is None else filename.decode("utf-8", "replace")
        if fname is not None and (len(fname) > 255 or _BAD_FILENAME.search(fname)):
            raise InvalidSubmission(name, f"client filename {fname[:80]!r} holds a path or control "
                                          "characters; send a plain file name")
        spec = self.specs[name]
        if spec.is_file:
            self.gate()
        self._spec, self._hash = spec, hashlib.sha256()
        self._part = Received(name=name, filename=fname)
        self.upload.parts[name] = self._part
        if spec.is_file:
            fd, tmp = tempfile.mkstemp(prefix="upload-", suffix=".part", dir=self.tmp_dir)
            self._part.path = Path(tmp)
            self._file = os.fdopen(fd, "wb")
        else:
            self._buffer = bytearray()

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        assert self._part is not None and self._spec is not None
        chunk = data[start:end]
        self._part.size += len(chunk)
        if self._part.size > self._spec.max_bytes:
            raise UploadTooLarge(self._part.name, self._spec.max_bytes)
        self._hash.update(chunk)
        if self._file is not None:
            self._file.write(chunk)
        else:
            self._buffer += chunk

    def on_part_end(self) -> None:
        assert self._part is not None
        self._part.sha256 = self._hash.hexdigest()
        if self._file is not None:
            self._file.close()
            self._file = None
        else:
            self._part.data = bytes(self._buffer)

    def gate(self) -> None:
        """Run ``before_files`` once, before the first file part is kept (it may raise)."""
        check, self.before_files = self.before_files, None
        if check is not None:
            check(self.upload)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


async def read_multipart(content_type: str, content_length: str | None, stream: AsyncIterator[bytes],
                         specs: Mapping[str, PartSpec], tmp_dir: Path, max_total: int,
                         before_files: Callable[[Upload], None] | None = None) -> Upload:
    """Read a multipart body part by part, each part within its cap.

    Args:
        content_type: the request's ``Content-Type`` (must be multipart/form-data with a boundary).
        content_length: its ``Content-Length`` header, if any (checked against ``max_total`` first).
        stream: the body's chunks (``request.stream()``).
        specs: ``{part name: PartSpec}``: the only names accepted.
        tmp_dir: where file parts are written (created if missing).
        max_total: cap of the whole body in bytes.
        before_files: called with the text parts read so far when the first file part begins
            (or once the body ends, if it has none); whatever it raises ends the read, nothing kept.

    Returns:
        The parts; the caller must call :meth:`Upload.cleanup` when done with the files.

    Raises:
        UploadTooLarge: the body or a part is over its cap (nothing is kept).
        InvalidSubmission: not multipart, an unknown/repeated/missing part, a path in a filename.
        Exception: what ``before_files`` raised (nothing is kept).
    """
    kind, options = parse_options_header(content_type or "")
    if kind != b"multipart/form-data" or not options.get(b"boundary"):
        raise InvalidSubmission("request", f"Content-Type must be multipart/form-data with a boundary, "
                                           f"got {str(content_type)[:80]!r}")
    if content_length is not None:
        if not content_length.isdigit():
            raise InvalidSubmission("request", "Content-Length is not a number")
        if int(content_length) > max_total:
            raise UploadTooLarge("request", max_total)
    tmp_dir.mkdir(parents=True, exist_ok=True)
    reader = _Reader(specs, tmp_dir, before_files)
    callbacks = {k: getattr(reader, k) for k in (
        "on_part_begin", "on_header_field", "on_header_value", "on_header_end",
        "on_headers_finished", "on_part_data", "on_part_end")}
    parser = MultipartParser(options[b"boundary"], callbacks)  # type: ignore[arg-type]
    total = 0
    try:
        async for chunk in stream:
            total += len(chunk)
            if total > max_total:
                raise UploadTooLarge("request", max_total)
            parser.write(chunk)
        parser.finalize()
        reader.gate()
        missing = sorted(n for n, s in specs.items() if s.required and n not in reader.upload.parts)
        if missing:
            required = sorted(n for n, s in specs.items() if s.required)
            raise InvalidSubmission(missing[0], "is missing", required)
        unfinished = [p.name for p in reader.upload.parts.values() if not p.sha256]
        if unfinished:
            raise InvalidSubmission(unfinished[0], "ended before its closing boundary")
    except BaseException as exc:
        reader.close()
        reader.upload.cleanup()
        if isinstance(exc, (InvalidSubmission, UploadTooLarge)):
            raise
        if isinstance(exc, Exception) and type(exc).__module__.startswith("python_multipart"):
            raise InvalidSubmission("request", f"malformed multipart body ({str(exc)[:120]})") from None
        raise
    return reader.upload

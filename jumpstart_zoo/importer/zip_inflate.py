"""Reading one zip entry's bytes ourselves, inflating with a hard bound on the output.

CPython's ``ZipFile.read()`` hands the whole compressed entry to ``zlib`` with an output limit
of 2 GiB and only then cuts the result to the declared size: an entry whose central directory
states its true compressed size, uncompressed size and CRC, but whose deflate stream goes on
past the declared output (1 MB of deflate can carry 1 GiB of zeros), is inflated in full before
the cut and passes the CRC check. :func:`copy_entry` therefore reads the entry's raw bytes from
its local header and inflates them :data:`CHUNK` bytes at a time, stopping with an
:class:`~jumpstart_zoo.errors.ArtifactError` as soon as the output passes the declared size:
at most the declared size plus one chunk is ever produced. The stream must also end exactly
there (no truncated stream, no bytes after it) and match the declared CRC-32.
"""

from __future__ import annotations

import struct
import zipfile
import zlib
from collections.abc import Callable

from ..errors import ArtifactError

__all__ = ["CHUNK", "copy_entry"]

#: Most bytes one inflate step produces (and one step consumes): the overshoot bound.
CHUNK = 64 << 10
_LOCAL_HEADER = struct.Struct("<4sHHHHHIIIHH")  # signature ... name length, extra length
_LOCAL_SIGNATURE = b"PK\x03\x04"


def _data_span(payload: memoryview, info: zipfile.ZipInfo, what: str, path: str) -> tuple[int, int]:
    """``(start, end)`` of the entry's compressed bytes, from its local header."""
    at = info.header_offset
    if at < 0 or at + _LOCAL_HEADER.size > len(payload):
        raise ArtifactError(path, f"{what}: entry {info.filename!r} points outside the archive")
    sig, _, flags, method, *_, name_len, extra_len = _LOCAL_HEADER.unpack_from(payload, at)
    if sig != _LOCAL_SIGNATURE:
        raise ArtifactError(path, f"{what}: entry {info.filename!r} has no local header")
    if flags & 0x1:
        raise ArtifactError(path, f"{what}: entry {info.filename!r} is encrypted")
    if method != info.compress_type:
        raise ArtifactError(path, f"{what}: entry {info.filename!r} names compression method "
                                  f"{method} locally and {info.compress_type} in the directory")
    name_at = at + _LOCAL_HEADER.size
    raw_name = bytes(payload[name_at:name_at + name_len])
    local_name = raw_name.decode("utf-8" if flags & 0x800 else "cp437", "replace")
    if local_name != info.orig_filename:
        raise ArtifactError(path, f"{what}: entry {info.filename!r} is named {local_name[:80]!r} "
                                  "in its local header")
    start = name_at + name_len + extra_len
    end = start + info.compress_size
    if end > len(payload):
        raise ArtifactError(path, f"{what}: entry {info.filename!r} runs past the archive's end")
    return start, end


def copy_entry(payload: bytes, info: zipfile.ZipInfo, write: Callable[[bytes], object], *,
               what: str, path: str) -> None:
    """Inflate one stored or deflated entry of ``payload`` into ``write``, bounded.

    Args:
        payload: the whole zip archive.
        info: the entry, from ``zipfile``'s parse of the central directory (only its declared
            offset, method, sizes and CRC are used; ``zipfile`` inflates nothing here).
        write: called with each piece of output, in order (at most :data:`CHUNK` bytes each).
        what: which archive this is, e.g. ``"torch payload"`` (for messages).
        path: the file it comes from (for messages).

    Raises:
        ArtifactError: a method other than stored/deflated, a header that disagrees with the
            directory, a deflate stream that inflates past ``info.file_size`` (refused after at
            most ``file_size + CHUNK`` bytes of output), ends early, has bytes after its end or
            fails its CRC-32.
    """
    view = memoryview(payload)
    start, end = _data_span(view, info, what, path)
    name, declared = info.filename, info.file_size
    crc = 0
    if info.compress_type == zipfile.ZIP_STORED:
        if info.compress_size != declared:
            raise ArtifactError(path, f"{what}: entry {name!r} is stored but declares two "
                                      "different sizes")
        for at in range(start, end, CHUNK):
            piece = view[at:min(at + CHUNK, end)]
            crc = zlib.crc32(piece, crc)
            write(piece)
    elif info.compress_type == zipfile.ZIP_DEFLATED:
        crc = _inflate(view, start, end, info, write, what, path)
    else:
        raise ArtifactError(path, f"{what}: entry {name!r} uses compression method "
                                  f"{info.compress_type} (stored or deflated only)")
    if crc != info.CRC:
        raise ArtifactError(path, f"{what}: entry {name!r} fails its CRC-32 check")


def _inflate(view: memoryview, start: int, end: int, info: zipfile.ZipInfo,
             write: Callable[[bytes], object], what: str, path: str) -> int:
    """Inflate ``view[start:end]`` chunk by chunk; returns the output's CRC-32."""
    name, declared = info.filename, info.file_size
    inflater = zlib.decompressobj(-zlib.MAX_WBITS)
    produced = crc = 0
    at = start
    pending: bytes | memoryview = b""
    while not inflater.eof:
        if not pending and at < end:
            pending = view[at:min(at + CHUNK, end)]
            at += len(pending)
        out = inflater.decompress(pending, CHUNK)
        pending = inflater.unconsumed_tail
        produced += len(out)
        if produced > declared:
            raise ArtifactError(path, f"{what}: entry {name!r} inflates past its declared "
                                      f"{declared} bytes (a deflate bomb); refused after "
                                      f"{produced} bytes")
        if out:
            crc = zlib.crc32(out, crc)
            write(out)
        elif not pending and at >= end:
            break  # no input left and none buffered: the stream is cut short
    if not inflater.eof:
        raise ArtifactError(path, f"{what}: entry {name!r}'s deflate stream ends early")
    if produced != declared:
        raise ArtifactError(path, f"{what}: entry {name!r} inflates to {produced} bytes, not "
                                  f"its declared {declared}")
    if inflater.unused_data or pending or at < end:
        raise ArtifactError(path, f"{what}: entry {name!r} has bytes after its deflate stream")
    return crc

"""Checking the ``torch.save`` payload of a ``.d3`` file before ``torch.load`` sees it.

The payload is a zip archive (``<root>/data.pkl`` + one ``<root>/data/<key>`` record per
storage). Before torch reads it, :func:`load_checkpoint`:

1. bounds the zip's central directory (what :mod:`zipfile` parses up front) from its end
   record, so a payload of millions of empty entries is refused unparsed;
2. checks every entry: stored or deflated only, the sum of declared sizes at most
   :data:`MAX_TORCH_BYTES`, and no entry inflating more than :data:`MAX_COMPRESSION_RATIO`
   times (``torch.save`` writes stored entries: ratio 1), so a deflate bomb is refused
   before a byte of it is inflated; every entry is then inflated by
   :func:`~.zip_inflate.copy_entry` (never ``ZipFile.read``, which inflates up to 2 GiB before
   cutting to the declared size), which stops one chunk past the declared size, so a bomb
   behind an honest-looking directory (true sizes and CRC, a stream that goes on) is refused
   having produced at most its declared size plus 64 KiB;
3. scans ``data.pkl``'s opcodes (:func:`~.pickle_scan.scan_pickle`) admitting only the few
   globals a state dict needs (:data:`TORCH_GLOBALS`: not torch's wider ``weights_only``
   list, which calls ``bytearray(n)`` for any ``n``);
4. dry-runs ``data.pkl`` with an unpickler whose globals are inert recorders, to read every
   storage's element type and count and every tensor's extent: a tensor must fit in its
   storage and a storage in its zip record;
5. rewrites the validated entries into a fresh stored zip, so torch's own zip reader sees the
   very entries checked here (not its own reading of a crafted directory), and loads that with
   ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import collections
import io
import pickle
import struct
import zipfile
from dataclasses import dataclass
from typing import Any

from ..errors import ArtifactError, JumpStartZooError, UnsafePickleError
from .pickle_scan import scan_pickle
from .zip_inflate import copy_entry

__all__ = ["MAX_TORCH_BYTES", "MAX_COMPRESSION_RATIO", "MAX_ZIP_DIRECTORY_BYTES",
           "TORCH_GLOBALS", "STORAGE_ITEMSIZE", "load_checkpoint"]

#: Most bytes the payload's entries may hold once inflated (their declared sizes, summed).
MAX_TORCH_BYTES = 1 << 30
#: Most an entry may inflate (uncompressed / compressed size); torch writes stored entries.
MAX_COMPRESSION_RATIO = 10.0
#: Largest central directory (a d3rlpy checkpoint's is a few KiB).
MAX_ZIP_DIRECTORY_BYTES = 4 << 20
#: Element size of each typed-storage class ``torch.save`` names in ``data.pkl``.
STORAGE_ITEMSIZE: dict[str, int] = {
    "DoubleStorage": 8, "FloatStorage": 4, "HalfStorage": 2, "BFloat16Storage": 2,
    "LongStorage": 8, "IntStorage": 4, "ShortStorage": 2, "CharStorage": 1, "ByteStorage": 1,
    "BoolStorage": 1, "ComplexDoubleStorage": 16, "ComplexFloatStorage": 8,
}
#: The globals a state-dict pickle may name: containers, tensors, storage types.
TORCH_GLOBALS: frozenset[str] = frozenset(
    {"collections.OrderedDict", "torch._utils._rebuild_tensor_v2",
     "torch._utils._rebuild_parameter"} | {f"torch.{n}" for n in STORAGE_ITEMSIZE})
_TORCH_OPCODES = ("GLOBAL", "STACK_GLOBAL", "REDUCE", "BUILD", "BINPERSID")


def _directory_size(payload: bytes, path: str) -> None:
    """Refuse a central directory over :data:`MAX_ZIP_DIRECTORY_BYTES` (end record, zip64 too)."""
    end = payload.rfind(b"PK\x05\x06", max(0, len(payload) - (1 << 16) - 22))
    if end < 0 or end + 22 > len(payload):
        raise ArtifactError(path, "torch payload is not a zip archive (torch.save writes one)")
    sizes = [struct.unpack_from("<I", payload, end + 12)[0]]
    loc = end - 20
    if loc >= 56 and payload[loc:loc + 4] == b"PK\x06\x07":
        sizes.append(struct.unpack_from("<Q", payload, loc - 56 + 40)[0])
        (pointed,) = struct.unpack_from("<Q", payload, loc + 8)
        if pointed + 48 <= len(payload):
            sizes.append(struct.unpack_from("<Q", payload, pointed + 40)[0])
    if max(sizes) > MAX_ZIP_DIRECTORY_BYTES:
        raise ArtifactError(path, f"torch payload's zip directory declares {max(sizes)} bytes "
                                  f"(more than {MAX_ZIP_DIRECTORY_BYTES})")


def _entries(zf: zipfile.ZipFile, path: str) -> tuple[str, list[zipfile.ZipInfo]]:
    """The archive's root folder and its entries, every size and ratio checked."""
    infos = zf.infolist()
    names = [i.filename for i in infos]
    if len(set(names)) != len(names):
        raise ArtifactError(path, "torch payload's zip has duplicate entry names")
    roots = [n[:-len("/data.pkl")] for n in names if n.endswith("/data.pkl") and n.count("/") == 1]
    if len(roots) != 1:
        raise ArtifactError(path, "torch payload's zip needs exactly one <root>/data.pkl")
    total = 0
    for info in infos:
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise ArtifactError(path, f"torch payload entry {info.filename!r} uses compression "
                                      f"method {info.compress_type} (stored or deflated only)")
        if info.compress_type == zipfile.ZIP_STORED and info.file_size != info.compress_size:
            raise ArtifactError(path, f"torch payload entry {info.filename!r} is stored but "
                                      "declares two different sizes")
        ratio = info.file_size / max(info.compress_size, 1)
        if info.file_size and ratio > MAX_COMPRESSION_RATIO:
            raise ArtifactError(path, f"torch payload entry {info.filename!r} would inflate "
                                      f"{info.compress_size} bytes to {info.file_size} (ratio "
                                      f"{ratio:.0f} > {MAX_COMPRESSION_RATIO:g}); refused unread")
        total += info.file_size
        if total > MAX_TORCH_BYTES:
            raise ArtifactError(path, f"torch payload would inflate to more than "
                                      f"{MAX_TORCH_BYTES} bytes; refused unread")
    return roots[0], infos


class _StorageType:
    """What a storage global (``torch.FloatStorage``) becomes in the dry run."""

    def __init__(self, name: str):
        self.name = name
        self.itemsize = STORAGE_ITEMSIZE[name]


@dataclass(frozen=True)
class _Storage:
    key: str
    kind: str
    nbytes: int
    numel: int


class _Tensor:
    """An inert stand-in for a rebuilt tensor (``BUILD`` may set attributes on it)."""


class _DryRun(pickle.Unpickler):
    """Unpickles ``data.pkl`` with recorders for globals: collects storages, checks tensors."""

    def __init__(self, data: bytes, path: str):
        super().__init__(io.BytesIO(data))
        self.path = path
        self.storages: dict[str, _Storage] = {}

    def find_class(self, module: str, name: str) -> Any:
        full = f"{module}.{name}"
        if full == "collections.OrderedDict":
            return collections.OrderedDict
        if full == "torch._utils._rebuild_tensor_v2":
            return self._rebuild_tensor
        if full == "torch._utils._rebuild_parameter":
            return lambda data, *_: data
        if module == "torch" and name in STORAGE_ITEMSIZE:
            return _StorageType(name)
        raise UnsafePickleError(self.path, f"torch payload: {full}", sorted(TORCH_GLOBALS))

    def persistent_load(self, pid: Any) -> Any:
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType) and isinstance(pid[2], str)
                and isinstance(pid[4], int) and pid[4] >= 0):
            raise ArtifactError(self.path, "torch payload has a malformed storage reference")
        st = _Storage(pid[2], pid[1].name, pid[4] * pid[1].itemsize, pid[4])
        if self.storages.setdefault(st.key, st) != st:
            raise ArtifactError(self.path, f"torch payload storage {st.key!r} is declared twice "
                                           "with different types or sizes")
        return st

    def _rebuild_tensor(self, storage: Any, offset: Any, size: Any, stride: Any,
                        *_: Any) -> _Tensor:
        ints = (isinstance(offset, int) and isinstance(size, tuple) and isinstance(stride, tuple)
                and len(size) == len(stride)
                and all(isinstance(v, int) and v >= 0 for v in (offset, *size, *stride)))
        if not isinstance(storage, _Storage) or not ints:
            raise ArtifactError(self.path, "torch payload has a malformed tensor")
        extent = 0 if 0 in size else offset + 1 + sum((n - 1) * s for n, s in zip(size, stride, strict=True))
        if extent > storage.numel:
            raise ArtifactError(self.path, f"torch payload tensor of size {list(size)} needs "
                                           f"{extent} elements of storage {storage.key!r}, "
                                           f"which has {storage.numel}")
        return _Tensor()


def _validated_copy(payload: bytes, path: str) -> bytes:
    """Steps 1-4 of the module docstring; returns the checked entries as a fresh stored zip.

    Memory: the payload, ``data.pkl`` once and the clean copy (declared sizes, at most
    :data:`MAX_TORCH_BYTES`); no entry's inflate is ever buffered beyond its declared size.
    """
    _directory_size(payload, path)
    with zipfile.ZipFile(io.BytesIO(payload)) as zf:  # parses the directory; inflates nothing
        root, infos = _entries(zf, path)
    by_name = {i.filename: i for i in infos}
    pieces: list[bytes] = []
    copy_entry(payload, by_name[f"{root}/data.pkl"], pieces.append, what="torch payload",
               path=path)
    pkl = b"".join(pieces)
    del pieces
    scan_pickle(pkl, path, what="torch payload", allowed_opcodes=_TORCH_OPCODES,
                allowed_globals=TORCH_GLOBALS)
    dry = _DryRun(pkl, path)
    dry.load()
    sizes = {i.filename: i.file_size for i in infos}
    for st in dry.storages.values():
        record = sizes.get(f"{root}/data/{st.key}")
        if record is None or record < st.nbytes:
            raise ArtifactError(path, f"torch payload storage {st.key!r} ({st.numel} x "
                                      f"{st.kind}) needs {st.nbytes} bytes; its record "
                                      f"has {'none' if record is None else record}")
    clean = io.BytesIO()
    with zipfile.ZipFile(clean, "w", zipfile.ZIP_STORED) as out:
        for info in infos:  # every entry inflated by us, bounded by its declared size
            with out.open(zipfile.ZipInfo(info.filename), "w") as dst:
                copy_entry(payload, info, dst.write, what="torch payload", path=path)
    return clean.getvalue()


def load_checkpoint(payload: bytes, path: str) -> dict[str, Any]:
    """The state dicts of a ``.d3`` file's torch payload, checked as the module docstring says.

    Raises:
        UnsafePickleError: ``data.pkl`` names a global outside :data:`TORCH_GLOBALS`, or torch's
            restricted unpickler refuses it.
        ArtifactError: not a zip, sizes or ratios over the caps, storages that do not match
            their records, tensors outside their storage, or anything else torch cannot read.
    """
    import torch

    try:
        clean = _validated_copy(payload, path)
    except JumpStartZooError:
        raise
    except Exception as exc:  # BadZipFile, CRC errors, AttributeError from BUILD, ...
        raise ArtifactError(path, f"unreadable torch payload: {type(exc).__name__}: "
                                  f"{str(exc)[:300]}") from None
    try:
        checkpoint = torch.load(io.BytesIO(clean), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        raise UnsafePickleError(path, f"torch payload ({str(exc).splitlines()[0][:200]})",
                                sorted(TORCH_GLOBALS)) from None
    except Exception as exc:  # torch's own checks (record sizes, ...)
        raise ArtifactError(path, f"unreadable torch payload: {type(exc).__name__}: "
                                  f"{str(exc)[:300]}") from None
    if not isinstance(checkpoint, dict):
        raise ArtifactError(path, "torch payload is not a dict of state dicts")
    return checkpoint

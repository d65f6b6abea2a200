"""Our own parse of a safetensors header, run before any library reads the file.

A safetensors file is ``u64 little-endian header length N``, ``N`` bytes of JSON, then the data
buffer. The header maps tensor names to ``{"dtype", "shape", "data_offsets": [begin, end]}``
(offsets relative to the buffer) and may hold ``"__metadata__": {str: str}``.

:func:`check_header` refuses, naming the first bad tensor:

- a header length that is zero, past the file's end or over :data:`MAX_HEADER_BYTES`;
- a header that is not a JSON object (a pickle renamed ``model.safetensors`` fails here);
- more than :data:`MAX_TENSORS` tensors, or a name longer than :data:`MAX_NAME` characters;
- a dtype not in :data:`DTYPES`, a shape that is not a list of at most 8 non-negative ints;
- a shape whose dimensions, a zero counted as one, multiply to more than :data:`MAX_ELEMENTS`
  (so no stride torch computes from it can overflow, even for a tensor with no elements:
  ``[0, 2**39 - 1, 2**39 - 1]`` is refused here);
- ``end - begin`` that is not ``prod(shape) * itemsize``, or an ``end`` past the data buffer;
- offsets that overlap, leave gaps, do not start at 0 or do not end at the buffer's end.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import InvalidSubmission

__all__ = ["DTYPES", "MAX_HEADER_BYTES", "MAX_TENSORS", "MAX_ELEMENTS", "TensorInfo", "check_header"]

#: dtype → bytes per element; the floating and integer types our backends write.
DTYPES: dict[str, int] = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2,
                          "I8": 1, "U8": 1, "BOOL": 1}
MAX_HEADER_BYTES = 4 * 2**20   # a 10,000-tensor header is well under 1 MiB
MAX_TENSORS = 10_000           # the study's largest policies have a few hundred
MAX_NAME = 300
MAX_DIMS = 8
#: Bound of a tensor's dimensions multiplied together, a zero dimension counted as one: 2**36
#: (far above the 2**28 elements a 256 MiB file can hold, far below the 2**63 of torch's strides).
MAX_ELEMENTS = 2**36
_PART = "model.safetensors"


@dataclass(frozen=True)
class TensorInfo:
    """One tensor as the header describes it: dtype, shape and ``[begin, end)`` byte offsets."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    begin: int
    end: int


def _fail(reason: str) -> InvalidSubmission:
    return InvalidSubmission(_PART, reason)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _tensor(name: str, doc: Any, buffer: int) -> TensorInfo:
    if len(name) > MAX_NAME:
        raise _fail(f"tensor name of {len(name)} characters (at most {MAX_NAME})")
    if not isinstance(doc, dict) or set(doc) != {"dtype", "shape", "data_offsets"}:
        raise _fail(f"tensor {name[:80]!r} must be {{dtype, shape, data_offsets}}")
    dtype, shape, offsets = doc["dtype"], doc["shape"], doc["data_offsets"]
    if dtype not in DTYPES:
        raise InvalidSubmission(_PART, f"tensor {name[:80]!r} has dtype {str(dtype)[:20]!r}", list(DTYPES))
    if (not isinstance(shape, list) or len(shape) > MAX_DIMS
            or not all(_is_int(d) and 0 <= d <= MAX_ELEMENTS for d in shape)):
        raise _fail(f"tensor {name[:80]!r} shape must be at most {MAX_DIMS} ints in 0..{MAX_ELEMENTS}")
    if math.prod(max(d, 1) for d in shape) > MAX_ELEMENTS:
        raise _fail(f"tensor {name[:80]!r} shape {str(shape)[:80]} is too large: its dimensions "
                    f"(a zero counted as one) multiply to more than {MAX_ELEMENTS}")
    if not (isinstance(offsets, list) and len(offsets) == 2 and all(_is_int(o) for o in offsets)
            and 0 <= offsets[0] <= offsets[1] <= buffer):
        raise _fail(f"tensor {name[:80]!r} data_offsets {str(offsets)[:80]} must be [begin, end] with "
                    f"0 <= begin <= end <= {buffer}: the data buffer has {buffer} bytes")
    want = math.prod(shape) * DTYPES[dtype]
    if offsets[1] - offsets[0] != want:
        raise _fail(f"tensor {name[:80]!r} spans {offsets[1] - offsets[0]} bytes but {dtype} "
                    f"{shape} needs {want}")
    return TensorInfo(name, dtype, tuple(shape), offsets[0], offsets[1])


def check_header(path: str | Path, size: int | None = None) -> tuple[list[TensorInfo], dict[str, str]]:
    """Validate the safetensors file at ``path`` from its header alone (the data is not read).

    Args:
        path: the uploaded file.
        size: its size in bytes (default: stat it).

    Returns:
        The tensors in offset order, and the ``__metadata__`` strings.

    Raises:
        InvalidSubmission: the first problem found (see the module docstring).
    """
    path = Path(path)
    size = path.stat().st_size if size is None else size
    if size < 8:
        raise _fail(f"not a safetensors file ({size} bytes)")
    with path.open("rb") as f:
        n = int.from_bytes(f.read(8), "little")
        if n <= 1 or n > MAX_HEADER_BYTES or 8 + n > size:
            raise _fail(f"not a safetensors file (header length {n} for a file of {size} bytes; "
                        f"at most {MAX_HEADER_BYTES})")
        raw = f.read(n)
    if raw[:1] != b"{":
        raise _fail("not a safetensors file (the header is not a JSON object)")
    try:
        header = json.loads(raw)
    except (ValueError, RecursionError):  # not JSON, not UTF-8, nested too deeply
        raise _fail("not a safetensors file (the header is not valid JSON)") from None
    if not isinstance(header, dict):
        raise _fail("not a safetensors file (the header is not a JSON object)")
    meta = header.pop("__metadata__", None) or {}
    if not isinstance(meta, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                             and len(v) <= 4096 for k, v in meta.items()):
        raise _fail("__metadata__ must map names to strings (at most 4096 characters)")
    if len(header) > MAX_TENSORS:
        raise _fail(f"{len(header)} tensors (at most {MAX_TENSORS})")
    if not header:
        raise _fail("no tensors")
    buffer = size - 8 - n
    tensors = sorted((_tensor(name, doc, buffer) for name, doc in header.items()),
                     key=lambda t: (t.begin, t.end))
    at = 0
    for t in tensors:
        if t.begin != at:
            why = "overlaps the previous one" if t.begin < at else "leaves a gap before it"
            raise _fail(f"tensor {t.name[:80]!r} at bytes [{t.begin}, {t.end}) {why} (expected "
                        f"begin {at}): offsets must be contiguous")
        at = t.end
    if at != buffer:
        raise _fail(f"the tensors span {at} bytes but the data buffer has {buffer}")
    return tensors, {str(k): v for k, v in meta.items()}

"""The MCAP audit log's record layouts: channels, schemas, metadata keys, the array codec.

An evaluation log (written by :class:`~eval_harness.mcap_writer.McapLogger`, read by
:func:`~eval_harness.mcap_read.read_log`; both re-exported by :mod:`eval_harness.mcap_log`)
holds, as JSON-encoded messages with a JSON Schema each:

- ``/steps``: consecutive steps in chunks of up to :data:`CHUNK` steps:
  ``{"steps": [{env, episode, t, reward, terminated, truncated}, ...], "observations": A,
  "actions": A, "obs_sha256": H}`` where ``A`` is ``{"dtype", "shape", "data"}`` (``data``:
  base64 of the C-order bytes of the stacked arrays, row ``i`` belonging to ``steps[i]``;
  :func:`encode_array`) and ``H`` is :func:`array_sha256` of the observations as logged.
- ``/episode``: one message per episode boundary ``{env, episode, seed, return, length,
  terminated}``.

and metadata records :data:`REQUIRED_EVALUATION` (``evaluation``), ``artifacts`` and
``result`` (:data:`REQUIRED_RESULT`, :data:`OPTIONAL_RESULT`). The per-step Foxglove channels
beside them are :mod:`eval_harness.foxglove_channels`'s.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from .errors import McapFormatError

__all__ = ["CHUNK", "MAX_ARRAY_BYTES", "REQUIRED_EVALUATION", "REQUIRED_RESULT",
           "OPTIONAL_RESULT", "JSON_OBJECTS", "REFERENCE_KINDS", "KIND_CHECKS", "STEP_SCHEMA",
           "EPISODE_SCHEMA", "encode_array", "decode_array", "array_sha256", "is_int",
           "is_number", "loads_json"]


def is_int(v: Any) -> bool:
    """A JSON integer (not a bool)."""
    return isinstance(v, int) and not isinstance(v, bool)


def is_number(v: Any) -> bool:
    """A finite JSON number that converts to a float (no NaN, inf or 400-digit integer)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def loads_json(text: Any) -> Any:
    """``json.loads`` whose failures (invalid, not UTF-8, nested too deep) are ValueError."""
    try:
        return json.loads(text)
    except RecursionError:
        raise ValueError("nested too deeply") from None


#: Steps per ``/steps`` message (the logger flushes earlier at each episode's end).
CHUNK = 256
#: The largest array one step chunk may declare (bytes, decoded).
MAX_ARRAY_BYTES = 256 * 1024**2
#: Keys the ``evaluation`` record must have; the JSON-valued ones must decode to objects.
REQUIRED_EVALUATION = ("policy_id", "dataset", "protocol", "env_spec", "recipe")
#: Fields of the ``evaluation`` record that hold JSON objects.
JSON_OBJECTS = ("protocol", "env_spec", "recipe", "references")
#: Keys the ``result`` record must have.
REQUIRED_RESULT = ("returns", "lengths", "seeds", "return_mean", "normalized_score")
#: Keys the ``result`` record may have besides (any other key is refused).
OPTIONAL_RESULT = ("return_std", "r_random", "r_expert", "protocol_id", "protocol", "env_id",
                   "stochastic", "expert_reference", "minari_normalized_score", "minari_score_env",
                   "episode_ids", "discarded_episodes", "base_seed", "normalized_score_missing")
#: The fields of the ``references`` document and what each must be.
_NUM, _NUMS, _STR, _OPT = ("a finite number", "a list of finite numbers", "a string",
                          "a finite number or null")
REFERENCE_KINDS = {"r_random": _NUM, "r_expert": _NUM, "random_returns": _NUMS,
                   "random_seeds": "a list of integers", "dataset_sha256": _STR,
                   "minari_ref_min": _OPT, "minari_ref_max": _OPT, "method": _STR,
                   "expert_reference": _STR, "r_expert_dataset_mean": _OPT,
                   "expert_dataset": "a string or null", "expert_dataset_sha256": "a string or null",
                   "expert_not_comparable": "a string or null"}
#: What each kind named in :data:`REFERENCE_KINDS` accepts.
KIND_CHECKS: dict[str, Callable[[Any], bool]] = {
    _NUM: is_number, _STR: lambda v: isinstance(v, str),
    _OPT: lambda v: v is None or is_number(v),
    "a string or null": lambda v: v is None or isinstance(v, str),
    _NUMS: lambda v: isinstance(v, list) and all(is_number(x) for x in v),
    "a list of integers": lambda v: isinstance(v, list) and all(is_int(x) for x in v)}
_ARRAY = {"type": "object", "properties": {"dtype": {"type": "string"},
                                           "shape": {"type": "array", "items": {"type": "integer"}},
                                           "data": {"type": "string", "contentEncoding": "base64"}}}
#: JSON Schema of a ``/steps`` message (``jumpstart.StepChunk``).
STEP_SCHEMA = {
    "type": "object",
    "properties": {
        "steps": {"type": "array", "items": {"type": "object", "properties": {
            "env": {"type": "integer"}, "episode": {"type": "integer"}, "t": {"type": "integer"},
            "reward": {"type": "number"}, "terminated": {"type": "boolean"},
            "truncated": {"type": "boolean"}}}},
        "observations": _ARRAY,
        "actions": _ARRAY,
        "obs_sha256": {"type": "string"},
    },
}
#: JSON Schema of an ``/episode`` message (``jumpstart.Episode``).
EPISODE_SCHEMA = {
    "type": "object",
    "properties": {
        "env": {"type": "integer"}, "episode": {"type": "integer"}, "seed": {"type": "integer"},
        "return": {"type": "number"}, "length": {"type": "integer"},
        "terminated": {"type": "boolean"},
    },
}



def encode_array(a: np.ndarray) -> dict[str, Any]:
    """``{"dtype", "shape", "data": base64}`` of an array."""
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": base64.b64encode(a.tobytes()).decode()}


def array_sha256(a: np.ndarray) -> str:
    """sha256 (hex) of ``"<dtype.str><shape tuple>"`` followed by the C-order bytes of ``a``.

    The same layout as the dataset content hash, so dtype and shape are part of what is hashed.
    """
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{tuple(a.shape)}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def decode_array(doc: Any, what: str = "array") -> np.ndarray:
    """Inverse of :func:`encode_array`, bounded: the declared dtype and shape fix the size.

    Only numeric and boolean dtypes are accepted, at most :data:`MAX_ARRAY_BYTES` bytes; the
    base64 text must decode to exactly ``prod(shape) * itemsize`` bytes.

    Raises:
        McapFormatError: malformed document, unsupported dtype, or size mismatch.
    """
    if not isinstance(doc, dict) or set(doc) != {"dtype", "shape", "data"}:
        raise McapFormatError(f"{what} is not a {{dtype, shape, data}} array document")
    dtype_text, shape, data = doc["dtype"], doc["shape"], doc["data"]
    if not isinstance(dtype_text, str) or len(dtype_text) > 8:
        raise McapFormatError(f"{what}: dtype {dtype_text!r} is not a numpy dtype string")
    try:
        dtype = np.dtype(dtype_text)
    except TypeError:
        raise McapFormatError(f"{what}: dtype {dtype_text!r} is not a numpy dtype string") from None
    if dtype.kind not in "biuf" or dtype.fields is not None or dtype.subdtype is not None:
        raise McapFormatError(f"{what}: dtype {dtype_text!r} is not a numeric dtype")
    if (not isinstance(shape, list) or len(shape) > 8
            or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in shape)):
        raise McapFormatError(f"{what}: shape {shape!r} is not a list of non-negative integers")
    size = math.prod(shape) * dtype.itemsize
    if size > MAX_ARRAY_BYTES:
        raise McapFormatError(f"{what}: shape {shape} of {dtype_text} is {size} bytes, over the "
                              f"{MAX_ARRAY_BYTES}-byte limit")
    if not isinstance(data, str) or len(data) != 4 * ((size + 2) // 3):
        raise McapFormatError(f"{what}: data does not hold the {size} bytes its shape {shape} "
                              f"and dtype {dtype_text} declare")
    try:
        raw = base64.b64decode(data, validate=True)
    except (ValueError, binascii.Error):
        raise McapFormatError(f"{what}: data is not valid base64") from None
    if len(raw) != size:
        raise McapFormatError(f"{what}: data decodes to {len(raw)} bytes, its shape {shape} and "
                              f"dtype {dtype_text} declare {size}")
    return np.frombuffer(raw, dtype=dtype).reshape(shape)


"""MCAP audit logs: every step of an evaluation, readable by standard MCAP tools.

Channels (JSON-encoded messages with a JSON Schema each):

- ``/steps``: consecutive steps in chunks of up to :data:`CHUNK` steps:
  ``{"steps": [{env, episode, t, reward, terminated, truncated}, ...], "observations": A,
  "actions": A, "obs_sha256": H}`` where ``A`` is ``{"dtype", "shape", "data"}`` (``data``:
  base64 of the C-order bytes of the stacked arrays, row ``i`` belonging to ``steps[i]``) and
  ``H`` is :func:`array_sha256` of the observations as logged (dtype, shape and bytes).
  ``observations`` are the policy inputs that chose the actions; ``reward`` is the float the
  env returned (JSON round-trips it exactly). Chunking keeps logging cheap (one JSON message per
  256 steps);
- ``/episode``: one message per episode boundary ``{env, episode, seed, return, length,
  terminated}``;
- unless the log is *lite*, per-step channels Foxglove plots (``/episode/reward``: reward,
  return, action, observation; ``/episode/log``; with video ``/camera`` frames) on a synthetic
  per-step timeline: :mod:`eval_harness.foxglove_channels`.

Metadata records (string → string maps; JSON documents as strings):

- ``evaluation``: ``policy_id``, ``dataset`` (catalog name), ``dataset_sha256`` (content hash of
  the local dataset), ``protocol``, ``env_spec`` (the rebuilt Gymnasium spec), ``recipe``,
  ``references`` (:meth:`~eval_harness.references.References.to_doc`: r_random, its 100
  returns and seeds, r_expert, how computed), ``libraries``, ``host``, ``created_at``;
- ``artifacts``: ``{file name: sha256}`` of the four artifact files as loaded and verified;
- ``result``, written last: the claimed per-episode returns, lengths, seeds and the score
  (:meth:`~eval_harness.evaluate.EvalResult.evaluation_doc`; under ``first-to-finish`` also
  ``episode_ids``, ``discarded_episodes`` and ``base_seed``: the steps of discarded episodes
  are logged too, and end without a terminal step).

:func:`read_log` validates all of it (types, sizes, chunk hashes) and raises
:class:`~eval_harness.errors.McapFormatError` with one line naming what is wrong.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import json
import math
import time
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from .errors import McapFormatError
from .foxglove_channels import float_texts

__all__ = ["McapLogger", "read_log", "LoggedRun", "encode_array", "decode_array", "array_sha256",
           "MAX_LOG_BYTES", "MAX_ARRAY_BYTES", "MAX_CHUNK_BYTES", "MAX_MESSAGE_BYTES",
           "MAX_DECODED_BYTES", "REQUIRED_EVALUATION", "REQUIRED_RESULT", "OPTIONAL_RESULT"]

CHUNK = 256
#: A log file larger than this is refused before it is read (bytes).
MAX_LOG_BYTES = 2 * 1024**3
#: The largest array one step chunk may declare (bytes, decoded).
MAX_ARRAY_BYTES = 256 * 1024**2
#: The largest one MCAP chunk may decompress to (bytes), checked against the chunk record's
#: ``uncompressed_size`` before anything is decompressed and enforced while decompressing. The
#: logger's chunks are about 1 MiB (the writer's default); a step message larger than that gets
#: a chunk of its own, so this also bounds one step message (256 steps of 4x84x84 Atari frames
#: are about 10 MiB of base64).
MAX_CHUNK_BYTES = 128 * 1024**2
#: The largest one message may be (bytes of JSON).
MAX_MESSAGE_BYTES = MAX_CHUNK_BYTES
#: The most all chunks of one log may decompress to together (bytes): a log of at most
#: :data:`MAX_LOG_BYTES` that inflates past this is refused (a decompression bomb), before the
#: chunk that would cross it is decompressed.
MAX_DECODED_BYTES = 4 * 1024**3
#: Keys the ``evaluation`` record must have; the JSON-valued ones must decode to objects.
REQUIRED_EVALUATION = ("policy_id", "dataset", "protocol", "env_spec", "recipe")
_JSON_OBJECTS = ("protocol", "env_spec", "recipe", "references")
#: Keys the ``result`` record must have.
REQUIRED_RESULT = ("returns", "lengths", "seeds", "return_mean", "normalized_score")
#: Keys the ``result`` record may have besides (any other key is refused).
OPTIONAL_RESULT = ("return_std", "r_random", "r_expert", "protocol_id", "protocol", "env_id",
                   "stochastic", "expert_reference", "minari_normalized_score", "minari_score_env",
                   "episode_ids", "discarded_episodes", "base_seed")
#: The fields of the ``references`` document and what each must be.
_NUM, _NUMS, _STR, _OPT = ("a finite number", "a list of finite numbers", "a string",
                          "a finite number or null")
_REFERENCE_KINDS = {"r_random": _NUM, "r_expert": _NUM, "random_returns": _NUMS,
                    "random_seeds": "a list of integers", "dataset_sha256": _STR,
                    "minari_ref_min": _OPT, "minari_ref_max": _OPT, "method": _STR,
                    "expert_reference": _STR, "r_expert_dataset_mean": _OPT}
_ARRAY = {"type": "object", "properties": {"dtype": {"type": "string"},
                                           "shape": {"type": "array", "items": {"type": "integer"}},
                                           "data": {"type": "string", "contentEncoding": "base64"}}}
_STEP_SCHEMA = {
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
_EPISODE_SCHEMA = {
    "type": "object",
    "properties": {
        "env": {"type": "integer"}, "episode": {"type": "integer"}, "seed": {"type": "integer"},
        "return": {"type": "number"}, "length": {"type": "integer"},
        "terminated": {"type": "boolean"},
    },
}


_BOOL = {False: b"false", True: b"true"}  # numpy bools hash and compare equal
_STEP = b'{"env":%d,"episode":%d,"t":%d,"reward":%s,"terminated":%s,"truncated":%s}'


def _steps_text(envs: list[int], eps: list[int], ts: list[int], rewards: list[float],
                terms: list[bool], truncs: list[bool]) -> bytes | None:
    """The ``steps`` array's items as JSON (comma-joined), or None if a reward is not finite.

    Rewards are written as float64's shortest text (what Python's JSON encoder writes).
    """
    if not np.isfinite(np.asarray(rewards, np.float64)).all():
        return None
    reward_text = float_texts(rewards)
    return b",".join([_STEP % (e, k, t, x, _BOOL[te], _BOOL[tr]) for e, k, t, x, te, tr
                      in zip(envs, eps, ts, reward_text, terms, truncs, strict=True)])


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


class McapLogger:
    """Writes one evaluation to an MCAP file.

    ``path`` is written as ``<path>.incomplete`` and renamed by :meth:`finish`; ``lite`` writes
    only ``/steps`` and ``/episode``; ``dt_s`` (env seconds per step) and ``time_limit`` (steps)
    set the Foxglove channels' synthetic time; ``camera`` opens ``/camera`` for :meth:`frame`.
    """

    def __init__(self, path: str | Path, metadata: dict[str, str], artifacts: dict[str, str], *,
                 lite: bool = False, dt_s: float = 0.02, time_limit: int | None = None,
                 camera: bool = False):
        from mcap.writer import CompressionType, Writer

        from .foxglove_channels import FoxgloveChannels, episode_span_ns

        self.path = Path(path)
        self._tmp = self.path.with_name(self.path.name + ".incomplete")
        try:
            if self.path.is_dir():
                raise IsADirectoryError(f"{self.path} is a directory")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f: BinaryIO = open(self._tmp, "wb")
        except OSError as exc:
            why = exc.strerror or str(exc)
            if isinstance(exc, FileExistsError | NotADirectoryError):
                why = f"a file is in the way of its folder {self.path.parent}"
            raise McapFormatError(f"cannot write the log at {self.path}: {why}") from None
        self._w = Writer(self._f, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="jumpstart-zoo eval_harness")
        step_schema = self._w.register_schema("jumpstart.StepChunk", "jsonschema",
                                              json.dumps(_STEP_SCHEMA).encode())
        ep_schema = self._w.register_schema("jumpstart.Episode", "jsonschema",
                                            json.dumps(_EPISODE_SCHEMA).encode())
        self._step = self._w.register_channel("/steps", "json", step_schema)
        self._episode = self._w.register_channel("/episode", "json", ep_schema)
        self._fox = None if lite else FoxgloveChannels(
            self._w, t0_ns=time.time_ns(), dt_s=dt_s, span_ns=episode_span_ns(dt_s, time_limit),
            camera=camera)
        self._w.add_metadata("evaluation", metadata)
        self._w.add_metadata("artifacts", artifacts)
        self._seq = 0
        #: buffered steps, a column each: env, episode, t, reward, terminated, truncated
        self._cols: tuple[list[Any], ...] = ([], [], [], [], [], [])
        self._obs: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []

    def _write(self, channel: int, data: bytes) -> None:
        now = time.time_ns()
        self._w.add_message(channel, log_time=now, publish_time=now, sequence=self._seq,
                            data=data)
        self._seq += 1

    def _flush(self) -> None:
        envs, eps, ts, rewards, terms, truncs = self._cols
        if not envs:
            return
        obs, acts = np.concatenate(self._obs), np.concatenate(self._actions)
        self._cols, self._obs, self._actions = ([], [], [], [], [], []), [], []
        tail = {"observations": encode_array(obs), "actions": encode_array(acts),
                "obs_sha256": array_sha256(obs)}
        text = _steps_text(envs, eps, ts, rewards, terms, truncs)
        if text is None:  # a non-finite reward: the JSON encoder's NaN/Infinity, as before
            data = json.dumps({"steps": [
                {"env": e, "episode": k, "t": t, "reward": r, "terminated": te, "truncated": tr}
                for e, k, t, r, te, tr in zip(envs, eps, ts, rewards, terms, truncs, strict=True)],
                **tail}).encode()
        else:
            data = b'{"steps":[' + text + b"]," + json.dumps(tail).encode()[1:]
        self._write(self._step, data)
        if self._fox is not None:
            self._fox.steps(env_indices=envs, episodes=eps, ts=ts, rewards=rewards,
                            actions=acts, observations=obs)

    def steps(self, *, env_indices: list[int], episodes: list[int], ts: list[int],
              observations: np.ndarray, actions: np.ndarray, rewards: list[float],
              terminated: list[bool], truncated: list[bool]) -> None:
        """Log one batched env step (buffered; written in chunks of about :data:`CHUNK` steps).

        Row ``j`` of ``observations`` (the policy inputs) and ``actions`` is env
        ``env_indices[j]``'s step ``ts[j]`` of episode ``episodes[j]``.
        """
        for column, values in zip(self._cols, (env_indices, episodes, ts, rewards, terminated,
                                               truncated), strict=True):
            column.extend(values)
        self._obs.append(observations)
        self._actions.append(actions)
        if len(self._cols[0]) >= CHUNK:
            self._flush()

    def episode_end(self, *, env_index: int, episode: int, seed: int, episode_return: float,
                    length: int, terminated: bool) -> None:
        """Log an episode boundary."""
        self._flush()  # the episode's steps precede its boundary in the file
        self._write(self._episode, json.dumps({
            "env": env_index, "episode": episode, "seed": seed, "return": episode_return,
            "length": length, "terminated": terminated}).encode())
        if self._fox is not None:
            self._fox.episode_end(episode=episode, episode_return=episode_return, length=length,
                                  terminated=terminated)

    def frame(self, episode: int, index: int, rgb: np.ndarray) -> None:
        """Frame ``index`` of ``episode`` (``(H, W, 3)`` uint8 RGB) on ``/camera``, if open."""
        if self._fox is not None and self._fox.camera:
            self._fox.frame(episode, index, rgb)

    def finish(self, result: dict[str, str]) -> Path:
        """Write the claimed result, close the file and move it into place."""
        self._flush()
        self._w.add_metadata("result", result)
        self._w.finish()
        self._f.close()
        self._tmp.replace(self.path)
        return self.path

    def abort(self) -> None:
        """Drop the partial log (nothing is left at ``path``)."""
        try:
            self._f.close()
        finally:
            self._tmp.unlink(missing_ok=True)


class LoggedRun:
    """An evaluation log read back: metadata, steps by episode, episode records.

    ``steps[episode]`` is a list of ``{env, episode, t, reward, terminated, truncated,
    observation, action}`` with ``observation``/``action`` as numpy arrays, ordered by ``t``.
    """

    def __init__(self, metadata: dict[str, dict[str, str]], steps: dict[int, list[dict[str, Any]]],
                 episodes: dict[int, dict[str, Any]], result: dict[str, Any] | None = None,
                 frames: int = 0):
        self.metadata = metadata
        self.frames = frames  #: ``/camera`` images in the log (each parsed and checked)
        self.steps = steps
        self.episodes = episodes
        self._result = result

    @property
    def evaluation(self) -> dict[str, str]:
        """The ``evaluation`` metadata record."""
        return self.metadata["evaluation"]

    @property
    def artifacts(self) -> dict[str, str]:
        """``{file name: sha256}`` of the evaluated policy."""
        return self.metadata["artifacts"]

    @property
    def result(self) -> dict[str, Any]:
        """The claimed result, JSON-decoded."""
        if self._result is None:
            self._result = {k: json.loads(v) for k, v in self.metadata["result"].items()}
        return self._result

    def evaluation_json(self, key: str) -> Any:
        """A JSON-valued field of the ``evaluation`` record, decoded (None when absent)."""
        text = self.evaluation.get(key)
        return None if text is None else json.loads(text)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    """A finite JSON number that converts to a float (no NaN, inf or 400-digit integer)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _loads(text: Any) -> Any:
    """``json.loads`` whose failures (invalid, not UTF-8, nested too deep) are ValueError."""
    try:
        return json.loads(text)
    except RecursionError:
        raise ValueError("nested too deeply") from None


def _check_references(p: Path, refs: dict[str, Any]) -> None:
    """Every field of the logged references document has its type (a number is finite)."""
    kinds = {_NUM: _is_number, _STR: lambda v: isinstance(v, str),
             _OPT: lambda v: v is None or _is_number(v),
             _NUMS: lambda v: isinstance(v, list) and all(_is_number(x) for x in v),
             "a list of integers": lambda v: isinstance(v, list) and all(_is_int(x) for x in v)}
    for key, kind in _REFERENCE_KINDS.items():
        if key in refs and not kinds[kind](refs[key]):
            raise McapFormatError(f"{p}: references '{key}' = {str(refs[key])[:80]} is not {kind}")


def _check_metadata(p: Path, metadata: dict[str, dict[str, str]]) -> dict[str, Any]:
    """Validate the three records; return the decoded result."""
    for record in ("evaluation", "artifacts", "result"):
        if record not in metadata:
            raise McapFormatError(f"{p} lacks the '{record}' metadata record (truncated, or not "
                                  "an evaluation log)")
    evaluation = metadata["evaluation"]
    missing = [k for k in REQUIRED_EVALUATION if k not in evaluation]
    if missing:
        raise McapFormatError(f"{p}: the evaluation record lacks {', '.join(missing)}")
    for key in _JSON_OBJECTS:
        if key in evaluation:
            try:
                doc = _loads(evaluation[key])
            except ValueError as exc:
                raise McapFormatError(f"{p}: evaluation field '{key}' is not JSON ({exc})") from None
            if not isinstance(doc, dict):
                raise McapFormatError(f"{p}: evaluation field '{key}' is not a JSON object")
            if key == "references":
                _check_references(p, doc)
    unknown = sorted(set(metadata["result"]) - set(REQUIRED_RESULT) - set(OPTIONAL_RESULT))
    if unknown:
        raise McapFormatError(f"{p}: the result record holds unknown keys "
                              f"{str(unknown)[:120]}")
    try:
        result = {k: _loads(v) for k, v in metadata["result"].items()}
    except ValueError as exc:
        raise McapFormatError(f"{p}: the result record holds invalid JSON ({exc})") from None
    missing = [k for k in REQUIRED_RESULT if k not in result]
    if missing:
        raise McapFormatError(f"{p}: the result record lacks {', '.join(missing)}")
    for key, ok, what in (("protocol_id", lambda v: isinstance(v, str), "a string"),
                          ("env_id", lambda v: isinstance(v, str), "a string"),
                          ("stochastic", lambda v: v is None or isinstance(v, str), "a string"),
                          ("protocol", lambda v: isinstance(v, dict), "a JSON object"),
                          ("expert_reference", lambda v: v in ("override", "dataset_mean"),
                           "'override' or 'dataset_mean'"),
                          ("minari_score_env", lambda v: v is None or isinstance(v, dict),
                           "a JSON object or null"),
                          ("episode_ids", lambda v: isinstance(v, list) and all(map(_is_int, v)),
                           "a list of integers"),
                          ("discarded_episodes",
                           lambda v: isinstance(v, list) and all(map(_is_int, v)), "a list of integers"),
                          ("base_seed", _is_int, "an integer")):
        if key in result and not ok(result[key]):
            raise McapFormatError(f"{p}: result '{key}' = {str(result[key])[:80]} is not {what}")
    kinds = {"returns": (_is_number, "numbers"), "lengths": (_is_int, "integers"),
             "seeds": (_is_int, "integers")}
    for key, (ok, what) in kinds.items():
        value = result[key]
        if not isinstance(value, list) or not all(ok(v) for v in value):
            raise McapFormatError(f"{p}: result '{key}' is not a list of {what}: {str(value)[:80]}")
    if not len(result["returns"]) == len(result["lengths"]) == len(result["seeds"]):
        raise McapFormatError(f"{p}: result returns, lengths and seeds have different lengths "
                              f"({len(result['returns'])}, {len(result['lengths'])}, "
                              f"{len(result['seeds'])})")
    if "episode_ids" in result and len(result["episode_ids"]) != len(result["returns"]):
        raise McapFormatError(f"{p}: result episode_ids and returns have different lengths "
                              f"({len(result['episode_ids'])}, {len(result['returns'])})")
    for key in ("return_mean", "return_std", "normalized_score", "r_random", "r_expert",
                "minari_normalized_score"):
        value = result.get(key)
        if value is not None and not _is_number(value):
            raise McapFormatError(f"{p}: result '{key}' = {str(value)[:80]} is not a number")
    if result["return_mean"] is None:
        raise McapFormatError(f"{p}: result 'return_mean' is null")
    return result


_STEP_FIELDS = {"env": _is_int, "episode": _is_int, "t": _is_int, "reward": _is_number,
                "terminated": lambda v: isinstance(v, bool), "truncated": lambda v: isinstance(v, bool)}
_EPISODE_FIELDS = {"env": _is_int, "episode": _is_int, "seed": _is_int, "return": _is_number,
                   "length": _is_int, "terminated": lambda v: isinstance(v, bool)}


def _check_fields(doc: Any, spec: dict[str, Any], what: str) -> None:
    if not isinstance(doc, dict):
        raise McapFormatError(f"{what} is not a JSON object")
    for key, ok in spec.items():
        if key not in doc:
            raise McapFormatError(f"{what} lacks '{key}'")
        if not ok(doc[key]):
            raise McapFormatError(f"{what}: '{key}' = {str(doc[key])[:40]} has the wrong type")


def _read_chunk(doc: Any, where: str, steps: dict[int, list[dict[str, Any]]]) -> None:
    if not isinstance(doc, dict) or not isinstance(doc.get("steps"), list):
        raise McapFormatError(f"{where} has no 'steps' list")
    obs = decode_array(doc.get("observations"), f"{where} observations")
    actions = decode_array(doc.get("actions"), f"{where} actions")
    if array_sha256(obs) != doc.get("obs_sha256"):
        raise McapFormatError(f"{where}: the observations do not match the chunk's obs_sha256 "
                              f"{str(doc.get('obs_sha256'))[:64]}")
    n = len(doc["steps"])
    if obs.ndim == 0 or actions.ndim == 0 or len(obs) != n or len(actions) != n:
        raise McapFormatError(f"{where}: {n} steps but arrays of shapes {list(obs.shape)} and "
                              f"{list(actions.shape)}")
    for i, s in enumerate(doc["steps"]):
        _check_fields(s, _STEP_FIELDS, f"{where} step {i}")
        steps.setdefault(s["episode"], []).append({**s, "observation": obs[i], "action": actions[i]})


class _Inflater:
    """Decompresses a log's chunks, bounded.

    At most :data:`MAX_CHUNK_BYTES` each and :data:`MAX_DECODED_BYTES` in all, checked against
    the chunk record's ``uncompressed_size`` before it is decompressed and enforced while it is.
    """

    def __init__(self, p: Path):
        self.p = p
        self.total = 0

    def records(self, chunk: Any) -> list[Any]:
        import dataclasses

        from mcap.stream_reader import breakup_chunk

        size, p = chunk.uncompressed_size, self.p
        if size > MAX_CHUNK_BYTES:
            raise McapFormatError(f"{p}: a chunk declares {size} uncompressed bytes, over the "
                                  f"{MAX_CHUNK_BYTES}-byte limit per chunk")
        self.total += size
        if self.total > MAX_DECODED_BYTES:
            raise McapFormatError(f"{p}: its chunks decompress to more than {MAX_DECODED_BYTES} "
                                  "bytes in all (a decompression bomb?)")
        if chunk.compression == "zstd":
            import zstandard

            with zstandard.ZstdDecompressor().stream_reader(chunk.data) as r:
                parts, got = [], 0
                while got <= size and (part := r.read(size + 1 - got)):
                    parts.append(part)
                    got += len(part)
            data = b"".join(parts)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise McapFormatError(f"{p}: chunk compression {chunk.compression[:20]!r} is not "
                                  "'zstd' (what the logger writes) or none")
        if len(data) != size:
            got = f"more than {size}" if len(data) > size else str(len(data))
            raise McapFormatError(f"{p}: a chunk decompresses to {got} bytes, its record "
                                  f"declares {size}")
        return breakup_chunk(dataclasses.replace(chunk, compression="", data=data))


def _message_doc(message: Any, where: str) -> Any:
    data = message.data
    if len(data) > MAX_MESSAGE_BYTES:
        raise McapFormatError(f"{where} is {len(data)} bytes, over the {MAX_MESSAGE_BYTES}-byte "
                              "limit per message")
    if data[:1].isspace() or data[-1:].isspace():
        raise McapFormatError(f"{where} is padded with whitespace (the logger writes none)")
    return _loads(data)


def _records(f: BinaryIO, p: Path) -> Any:
    """Every record of the file in order, chunks decompressed (bounded, see :class:`_Inflater`)."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    inflater = _Inflater(p)
    for record in StreamReader(f, emit_chunks=True, record_size_limit=MAX_LOG_BYTES).records:
        if isinstance(record, Chunk):
            yield from inflater.records(record)
        else:
            yield record


def read_log(path: str | Path) -> LoggedRun:
    """Read and validate an evaluation log.

    The file is read once, record by record; each chunk's declared size is checked before it is
    decompressed (:data:`MAX_CHUNK_BYTES`, :data:`MAX_DECODED_BYTES` in all) and each message
    is at most :data:`MAX_MESSAGE_BYTES`, with no whitespace padding.

    Raises:
        McapFormatError: not an MCAP file, larger than :data:`MAX_LOG_BYTES`, truncated, a
            chunk or message over its limit, a record missing, of the wrong type or nested too
            deeply, an array over its declared size, or a chunk whose observations do not
            match its ``obs_sha256``.
    """
    import struct

    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Metadata, Schema

    from .foxglove_channels import TOPICS, check_channel, check_message

    p = Path(path)
    if not p.is_file():
        raise McapFormatError(f"{p} does not exist")
    size = p.stat().st_size
    if size > MAX_LOG_BYTES:
        raise McapFormatError(f"{p} is {size} bytes, over the {MAX_LOG_BYTES}-byte limit for "
                              "evaluation logs")
    with open(p, "rb") as f:
        head = f.read(8)
        if head[:5] != b"\x89MCAP":
            raise McapFormatError(f"{p} is not an MCAP file (bad magic bytes)")
        f.seek(0)
        metadata: dict[str, dict[str, str]] = {}
        steps: dict[int, list[dict[str, Any]]] = {}
        episodes: dict[int, dict[str, Any]] = {}
        topics: dict[int, str] = {}
        schemas: dict[int, Schema] = {}
        frames = 0
        try:
            for record in _records(f, p):
                if isinstance(record, Metadata):
                    if record.name in metadata:
                        raise McapFormatError(f"{p} holds two '{record.name}' metadata records")
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    if record.topic in TOPICS:
                        check_channel(str(p), record.topic, record.message_encoding,
                                      schemas.get(record.schema_id))
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = topics.get(record.channel_id)
                    if topic is None:
                        raise McapFormatError(f"{p}: message {record.sequence} is on channel "
                                              f"{record.channel_id}, which no record declares")
                    where = f"{p}: {topic} message {record.sequence}"
                    if topic in TOPICS:  # a view of /steps: bounded, not decoded (but frames)
                        frames = check_message(topic, record.data, where, frames, MAX_MESSAGE_BYTES)
                        continue
                    doc = _message_doc(record, where)
                    if topic == "/steps":
                        _read_chunk(doc, where, steps)
                    elif topic == "/episode":
                        _check_fields(doc, _EPISODE_FIELDS, where)
                        if doc["episode"] in episodes:
                            raise McapFormatError(f"{where}: a second boundary record of episode "
                                                  f"{doc['episode']}")
                        episodes[doc["episode"]] = doc
        except McapFormatError:
            raise
        except (McapError, KeyError, ValueError, EOFError, TypeError, AttributeError, IndexError,
                struct.error, RecursionError) as exc:
            detail = " ".join(str(exc).split())[:200]
            raise McapFormatError(f"{p} is truncated or corrupt: {detail}") from None
    result = _check_metadata(p, metadata)
    for ep in steps.values():
        ep.sort(key=lambda d: d["t"])
    return LoggedRun(metadata, steps, episodes, result, frames)

"""Reading an MCAP audit log back, validated and bounded (the layout: :mod:`.mcap_format`).

:func:`read_log` reads the file once, record by record: each chunk's declared size is checked
before it is decompressed (:data:`MAX_CHUNK_BYTES` each, :data:`MAX_DECODED_BYTES` in all),
each message is at most :data:`MAX_MESSAGE_BYTES` with no whitespace padding, every ``/steps``
chunk's arrays are decoded within their declared sizes and checked against ``obs_sha256``, and
the metadata records are type-checked. Anything wrong raises
:class:`~eval_harness.errors.McapFormatError` with one line naming it. The Foxglove channels
are bounded and their declarations checked here; their content is audited against ``/steps``
by :mod:`eval_harness.foxglove_audit`, a second pass over the same bytes (:func:`scan_log`,
:attr:`LoggedRun.sha256`).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

from .errors import McapFormatError
from .mcap_format import (
    JSON_OBJECTS,
    KIND_CHECKS,
    OPTIONAL_RESULT,
    REFERENCE_KINDS,
    REQUIRED_EVALUATION,
    REQUIRED_RESULT,
    array_sha256,
    decode_array,
    is_int,
    is_number,
    loads_json,
)

__all__ = ["read_log", "scan_log", "LoggedRun", "MAX_LOG_BYTES", "MAX_CHUNK_BYTES",
           "MAX_MESSAGE_BYTES", "MAX_DECODED_BYTES", "STEP_FIELDS", "EPISODE_FIELDS",
           "check_fields"]

#: A log file larger than this is refused before it is read (bytes).
MAX_LOG_BYTES = 2 * 1024**3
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
        #: sha256 (hex) of the file's bytes as read (:func:`scan_log`); None if not read from one
        self.sha256: str | None = None
        #: the topics of the log's channels, sorted
        self.topics: list[str] = []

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



def _check_references(p: Path, refs: dict[str, Any]) -> None:
    """Every field of the logged references document has its type (a number is finite)."""
    for key, kind in REFERENCE_KINDS.items():
        if key in refs and not KIND_CHECKS[kind](refs[key]):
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
    for key in JSON_OBJECTS:
        if key in evaluation:
            try:
                doc = loads_json(evaluation[key])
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
        result = {k: loads_json(v) for k, v in metadata["result"].items()}
    except ValueError as exc:
        raise McapFormatError(f"{p}: the result record holds invalid JSON ({exc})") from None
    missing = [k for k in REQUIRED_RESULT if k not in result]
    if missing:
        raise McapFormatError(f"{p}: the result record lacks {', '.join(missing)}")
    for key, ok, what in (("protocol_id", lambda v: isinstance(v, str), "a string"),
                          ("env_id", lambda v: isinstance(v, str), "a string"),
                          ("stochastic", lambda v: v is None or isinstance(v, str), "a string"),
                          ("protocol", lambda v: isinstance(v, dict), "a JSON object"),
                          ("expert_reference",
                           lambda v: v in ("override", "expert_sibling", "dataset_mean"),
                           "'override', 'expert_sibling' or 'dataset_mean'"),
                          ("minari_score_env", lambda v: v is None or isinstance(v, dict),
                           "a JSON object or null"),
                          ("episode_ids", lambda v: isinstance(v, list) and all(map(is_int, v)),
                           "a list of integers"),
                          ("discarded_episodes",
                           lambda v: isinstance(v, list) and all(map(is_int, v)), "a list of integers"),
                          ("base_seed", is_int, "an integer")):
        if key in result and not ok(result[key]):
            raise McapFormatError(f"{p}: result '{key}' = {str(result[key])[:80]} is not {what}")
    kinds = {"returns": (is_number, "numbers"), "lengths": (is_int, "integers"),
             "seeds": (is_int, "integers")}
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
        if value is not None and not is_number(value):
            raise McapFormatError(f"{p}: result '{key}' = {str(value)[:80]} is not a number")
    if result["return_mean"] is None:
        raise McapFormatError(f"{p}: result 'return_mean' is null")
    return result


#: Each field of a ``/steps`` item and the check its value must pass.
STEP_FIELDS = {"env": is_int, "episode": is_int, "t": is_int, "reward": is_number,
               "terminated": lambda v: isinstance(v, bool), "truncated": lambda v: isinstance(v, bool)}
#: Each field of an ``/episode`` record and the check its value must pass.
EPISODE_FIELDS = {"env": is_int, "episode": is_int, "seed": is_int, "return": is_number,
                  "length": is_int, "terminated": lambda v: isinstance(v, bool)}


def check_fields(doc: Any, spec: dict[str, Any], what: str) -> None:
    """``doc`` is a JSON object holding every field of ``spec``, each passing its check.

    Raises:
        McapFormatError: names ``what`` and the field missing or of the wrong type.
    """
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
        check_fields(s, STEP_FIELDS, f"{where} step {i}")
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
    return loads_json(data)


def _records(f: Any, p: Path) -> Iterator[Any]:
    """Every record of the file in order, chunks decompressed (bounded, see :class:`_Inflater`)."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    inflater = _Inflater(p)
    for record in StreamReader(f, emit_chunks=True, record_size_limit=MAX_LOG_BYTES).records:
        if isinstance(record, Chunk):
            yield from inflater.records(record)
        else:
            yield record


class _Hashing:
    """A read-only stream that hashes every byte read through it (all ``StreamReader`` calls)."""

    def __init__(self, f: BinaryIO):
        self._f = f
        self.sha256 = hashlib.sha256()

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self.sha256.update(data)
        return data


def scan_log(path: str | Path, visit: Callable[[Any], None]) -> str:
    """Feed every record of a log to ``visit``, in file order, bounded as :func:`read_log` says.

    ``visit`` gets each MCAP record (chunks already decompressed into their records); a
    ``ValueError``, ``KeyError``, ... raised by it or by the parser becomes one
    :class:`~eval_harness.errors.McapFormatError` ("truncated or corrupt").

    Returns:
        The sha256 (hex) of the bytes read: two scans of one file read the same bytes only if
        their digests agree.

    Raises:
        McapFormatError: no such file, over :data:`MAX_LOG_BYTES`, not MCAP, a chunk or the
            whole log inflating past its limits, truncated or corrupt, or what ``visit`` raises.
    """
    import struct

    from mcap.exceptions import McapError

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
        stream = _Hashing(f)
        try:
            for record in _records(stream, p):
                visit(record)
        except McapFormatError:
            raise
        except (McapError, KeyError, ValueError, EOFError, TypeError, AttributeError, IndexError,
                struct.error, RecursionError) as exc:
            detail = " ".join(str(exc).split())[:200]
            raise McapFormatError(f"{p} is truncated or corrupt: {detail}") from None
    return stream.sha256.hexdigest()


class _Collector:
    """What :func:`read_log` keeps of each record (:meth:`visit`)."""

    def __init__(self, p: Path):
        from mcap.records import Channel, Message, Metadata, Schema

        from .foxglove_channels import TOPICS, check_channel, check_message

        self._kinds = (Metadata, Schema, Channel, Message)
        self._check_channel, self._check_message = check_channel, check_message
        self.p, self.view_topics = p, TOPICS
        self.metadata: dict[str, dict[str, str]] = {}
        self.steps: dict[int, list[dict[str, Any]]] = {}
        self.episodes: dict[int, dict[str, Any]] = {}
        self.topics: dict[int, str] = {}
        self.schemas: dict[int, Any] = {}
        self.frames = 0

    def visit(self, record: Any) -> None:
        """Keep or check one record (a message: by its channel's topic)."""
        Metadata, Schema, Channel, Message = self._kinds  # noqa: N806 (classes)
        check_channel, check_message = self._check_channel, self._check_message
        p = self.p
        if isinstance(record, Metadata):
            if record.name in self.metadata:
                raise McapFormatError(f"{p} holds two '{record.name}' metadata records")
            self.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            if record.topic in self.view_topics:
                check_channel(str(p), record.topic, record.message_encoding,
                              self.schemas.get(record.schema_id))
            self.topics[record.id] = record.topic
        elif isinstance(record, Message):
            topic = self.topics.get(record.channel_id)
            if topic is None:
                raise McapFormatError(f"{p}: message {record.sequence} is on channel "
                                      f"{record.channel_id}, which no record declares")
            where = f"{p}: {topic} message {record.sequence}"
            if topic in self.view_topics:  # a view of /steps: bounded here, audited in a 2nd pass
                self.frames = check_message(topic, record.data, where, self.frames,
                                            MAX_MESSAGE_BYTES)
                return
            doc = _message_doc(record, where)
            if topic == "/steps":
                _read_chunk(doc, where, self.steps)
            elif topic == "/episode":
                check_fields(doc, EPISODE_FIELDS, where)
                if doc["episode"] in self.episodes:
                    raise McapFormatError(f"{where}: a second boundary record of episode "
                                          f"{doc['episode']}")
                self.episodes[doc["episode"]] = doc


def read_log(path: str | Path) -> LoggedRun:
    """Read and validate an evaluation log.

    The file is read once, record by record (:func:`scan_log`); each chunk's declared size is
    checked before it is decompressed (:data:`MAX_CHUNK_BYTES`, :data:`MAX_DECODED_BYTES` in
    all) and each message is at most :data:`MAX_MESSAGE_BYTES`, with no whitespace padding.
    The Foxglove channels' messages are bounded and their declarations checked, not compared
    with ``/steps`` (:func:`eval_harness.foxglove_audit.audit_view` does that).

    Raises:
        McapFormatError: not an MCAP file, larger than :data:`MAX_LOG_BYTES`, truncated, a
            chunk or message over its limit, a record missing, of the wrong type or nested too
            deeply, an array over its declared size, or a chunk whose observations do not
            match its ``obs_sha256``.
    """
    p = Path(path)
    seen = _Collector(p)
    digest = scan_log(p, seen.visit)
    result = _check_metadata(p, seen.metadata)
    for ep in seen.steps.values():
        ep.sort(key=lambda d: d["t"])
    run = LoggedRun(seen.metadata, seen.steps, seen.episodes, result, seen.frames)
    run.sha256 = digest
    run.topics = sorted(set(seen.topics.values()))
    return run

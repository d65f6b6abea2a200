"""Per-step MCAP channels that Foxglove plots and shows without plugins.

Written by :class:`~eval_harness.mcap_log.McapLogger` beside its compact ``/steps`` chunks
(which stay what the audit reads) unless the log is *lite* (``--mcap-lite``):

=====================  ==========================  =========  ======================================
topic                  schema (encoding)           messages   fields
=====================  ==========================  =========  ======================================
``/episode/reward``    ``jumpstart.Reward``        one a step ``value`` (the step's reward),
                       (jsonschema, json)                     ``return`` (return so far, this step
                                                              included), ``episode``, ``t``, ``env``,
                                                              ``action`` (flattened; a discrete
                                                              action: one number), ``observation``
                                                              (the policy input, flattened; only
                                                              when it has at most
                                                              :data:`MAX_OBSERVATION_VALUES` numbers:
                                                              image inputs, see ``/camera``)
``/episode/log``       ``foxglove.Log``            2 an       "episode k start" / "episode k end:
                       (jsonschema, json)          episode    return, length, terminated|truncated"
``/camera``            ``foxglove.CompressedImage`` one a     JPEG of the rendered frame (with
                       (protobuf, protobuf)        frame      ``--video`` only)
=====================  ==========================  =========  ======================================

Plot ``/episode/reward.value``, ``/episode/reward.return``, ``/episode/reward.action[0]`` or
``/episode/reward.observation[2]``. One message a step carries all four (logs written before
2026-12-18 had ``/episode/action`` and ``/episode/observation`` as ``jumpstart.Vector``
messages with ``values``; the reader still checks those channels' declarations).

Cost: the step messages are encoded a batch at a time (:func:`numbers_text`: each number as
text that converts back to the same value of its dtype) and appended to the MCAP writer's open chunk
as one write with their message-index entries and statistics (:class:`_ChunkAppender`), not
through ``Writer.add_message`` one by one (about 5 µs of Python a message in mcap 1.6, and
its message-index entry packed field by field when the chunk closes); a writer without that chunk
builder gets ``add_message`` per message. They are written every 256 steps, at each episode's
end and when the log is finished.

Time: messages carry **synthetic** ``log_time``s so Foxglove's timeline plays episodes one after
another at the env's speed: step ``t`` of episode ``k`` (its input, action and reward) and the
frame after ``t`` steps are at ``t0 + k * span + t * dt``, where ``t0`` is the log's creation
time (ns since the Unix epoch), ``dt`` the env's seconds per step and ``span`` one episode slot:
``(time limit + 1) * dt`` rounded up to a whole second (episodes never overlap, whatever
``num_envs`` ran them). ``/steps`` and ``/episode`` keep their wall-clock times.

Reading (:func:`check_channel`, :func:`check_camera`): a log's channels on these topics (and
on the older ``/episode/action`` and ``/episode/observation``) must declare the schema name
and encodings of :data:`TOPICS`; ``/camera`` messages are parsed (bounded by the
reader's per-message and per-chunk limits) and must be non-empty ``jpeg`` or ``png`` images.
The JSON channels are a view of ``/steps``, which the audit checks: the reader does not decode
them (their bytes still count toward the log's size limits).
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any

import numpy as np

from .errors import McapFormatError

__all__ = ["FoxgloveChannels", "TOPICS", "WRITTEN", "MAX_OBSERVATION_VALUES", "MAX_FRAMES",
           "check_channel", "check_camera", "check_message", "episode_span_ns", "JPEG_QUALITY",
           "numbers_text", "step_messages"]

#: Observations with more numbers than this are not written to ``/episode/observation``.
MAX_OBSERVATION_VALUES = 1024
#: The most ``/camera`` frames one log may hold.
MAX_FRAMES = 1_000_000
#: JPEG quality of ``/camera`` frames (OpenCV's 0-100 scale).
JPEG_QUALITY = 85
_LEVEL_INFO = 2  # foxglove.Log level INFO
#: Step messages buffered before they are encoded and written together.
_BATCH = 256
_NUMBERS = {"type": "array", "items": {"type": "number"}}

_REWARD_SCHEMA = {
    "title": "jumpstart.Reward", "type": "object",
    "properties": {"value": {"type": "number", "description": "reward of this step"},
                   "return": {"type": "number", "description": "return so far (this step included)"},
                   "episode": {"type": "integer"}, "t": {"type": "integer"},
                   "env": {"type": "integer"},
                   "action": {**_NUMBERS, "description": "the action, flattened"},
                   "observation": {**_NUMBERS, "description": "the policy input, flattened"}},
    "required": ["value", "return", "episode", "t", "env", "action"],
}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer", "minimum": 0},
                                          "nsec": {"type": "integer", "minimum": 0}}}
#: foxglove.Log as JSON Schema (Foxglove's Log panel reads it by this schema name).
_LOG_SCHEMA = {
    "title": "foxglove.Log", "type": "object",
    "properties": {"timestamp": _TIME,
                   "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, "
                                                                "4 error, 5 fatal"},
                   "message": {"type": "string"}, "name": {"type": "string"},
                   "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}},
}
#: topic → (schema name, schema encoding, message encoding): what the reader checks.
TOPICS: dict[str, tuple[str, str, str]] = {
    "/episode/reward": ("jumpstart.Reward", "jsonschema", "json"),
    "/episode/action": ("jumpstart.Vector", "jsonschema", "json"),
    "/episode/observation": ("jumpstart.Vector", "jsonschema", "json"),
    "/episode/log": ("foxglove.Log", "jsonschema", "json"),
    "/camera": ("foxglove.CompressedImage", "protobuf", "protobuf"),
}
#: The topics the logger writes (``/episode/action`` and ``/episode/observation``: older logs).
WRITTEN = ("/episode/reward", "/episode/log", "/camera")
_ENCODE = json.JSONEncoder(separators=(",", ":")).encode
_HEAD = struct.Struct("<BQHIQQ")  # a Message record: opcode 5, length, channel, sequence, times


def episode_span_ns(dt_s: float, time_limit: int | None) -> int:
    """One episode's slot on the synthetic timeline (ns).

    ``(time_limit + 1) * dt`` rounded up to a whole second; 10,000 steps when there is no limit.
    """
    steps = (time_limit if time_limit and time_limit > 0 else 10_000) + 1
    return int(math.ceil(steps * dt_s)) * 1_000_000_000


def numbers_text(rows: np.ndarray) -> list[str]:
    """Each row of a 2-D array as comma-separated JSON numbers, all rows in one conversion.

    Each number converts back to the same value of the array's dtype: float64 and integers as
    Python's ``repr`` (through the C JSON encoder), float32 with 9 significant digits (enough
    for any float32: ``%.9g``, 2.5x faster than numpy's shortest text), float16 as numpy's
    shortest text; non-finite values become ``null``; booleans are 0/1.
    """
    rows = np.asarray(rows)
    if rows.dtype.kind == "b":
        rows = rows.astype(np.uint8)
    elif rows.dtype.kind not in "iuf":
        rows = rows.astype(np.float64)
    finite = rows.dtype.kind != "f" or bool(np.isfinite(rows).all())
    if not len(rows) or not rows.shape[1]:
        return [""] * len(rows)
    if finite and (rows.dtype.kind != "f" or rows.dtype.itemsize == 8):
        if rows.shape[1] == 1:
            return _ENCODE(rows[:, 0].tolist())[1:-1].split(",")
        return _ENCODE(rows.tolist())[2:-2].split("],[")
    if finite and rows.dtype == np.float32:
        fmt = ",".join(["%.9g"] * rows.shape[1])
        return [fmt % r for r in map(tuple, rows.astype(np.float64).tolist())]
    text = rows.astype(str)
    if not finite:
        text = np.where(np.isfinite(rows), text, "null")
    return [",".join(r) for r in text.tolist()]


_FORMAT = {"f4": "%.9g", "f8": "%r", "i": "%d"}


def step_messages(rewards: list[float], returns: list[float], episodes: list[int], ts: list[int],
                  envs: list[int], actions: np.ndarray, observations: np.ndarray | None, *,
                  general: bool = False) -> list[bytes]:
    """The ``/episode/reward`` messages of steps ``j`` (``actions``/``observations``: 2-D).

    Finite float32/float64/integer arrays take one ``%``-format per step over a stacked float64
    table (integers below 2**53 exactly); anything else, or ``general``, joins
    :func:`numbers_text` of each field (the same numbers, the same JSON).
    """
    fields = [np.asarray(rewards, np.float64).reshape(-1, 1),
              np.asarray(returns, np.float64).reshape(-1, 1), actions]
    fields += [] if observations is None else [observations]
    kinds = [{"f": f"f{a.dtype.itemsize}", "i": "i", "u": "i"}.get(a.dtype.kind, "?")
             for a in fields[2:]]
    fast = (not general and all(k in _FORMAT for k in kinds) and len(envs) > 0
            and all(not a.size or (np.isfinite(a).all() and np.abs(a).max() < 2**53) for a in fields))
    if not fast:
        value, ret, act = (numbers_text(a) for a in fields[:3])
        tail = [""] * len(envs) if observations is None else [
            f',"observation":[{o}]' for o in numbers_text(observations)]
        return [f'{{"value":{v},"return":{r},"episode":{k},"t":{t},"env":{e},"action":[{a}]{o}}}'
                .encode() for v, r, k, t, e, a, o in zip(value, ret, episodes, ts, envs, act, tail,
                                                         strict=True)]
    fmt = ('{"value":%r,"return":%r,"episode":%d,"t":%d,"env":%d,"action":['
           + ",".join([_FORMAT[kinds[0]]] * actions.shape[1]) + "]")
    if observations is not None:
        fmt += ',"observation":[' + ",".join([_FORMAT[kinds[1]]] * observations.shape[1]) + "]"
    table = np.column_stack([fields[0], fields[1], np.asarray(episodes, np.float64),
                             np.asarray(ts, np.float64), np.asarray(envs, np.float64),
                             *(a.astype(np.float64) for a in fields[2:])])
    fmt += "}"
    return [(fmt % row).encode() for row in map(tuple, table.tolist())]


class _ChunkAppender:
    """Appends encoded Message records to an ``mcap.writer.Writer``'s open chunk in one write.

    What ``Writer.add_message`` does per message (mcap 1.6.0: the record into the chunk builder,
    a message-index entry ``(log_time, offset in the chunk)``, the chunk's and the file's time
    range and message counts), done for a whole batch; the writer then closes the chunk when it
    is over its size as usual. Used only when the writer has that chunk builder
    (``available``); else each message goes through ``add_message``.
    """

    def __init__(self, writer: Any):
        from mcap._chunk_builder import ChunkBuilder
        from mcap.records import MessageIndex, Statistics

        class _Index(MessageIndex):
            def write(self, stream: Any) -> None:  # one pack, not two calls per entry
                entries = np.asarray(self.records, "<u8").reshape(-1, 2).tobytes()
                stream.write(struct.pack("<BQHI", 0x07, 6 + len(entries), self.channel_id,
                                         len(entries)) + entries)

        self._w, self._index = writer, _Index
        self._chunks = getattr(writer, "_Writer__chunk_builder", None)
        self._stats = getattr(writer, "_Writer__statistics", None)
        self._close = getattr(writer, "_Writer__maybe_finalize_chunk", None)
        self.available = (isinstance(self._chunks, ChunkBuilder)
                          and isinstance(self._stats, Statistics) and callable(self._close))

    def add(self, channel: int, seq: int, times: list[int], data: list[bytes]) -> None:
        """Messages ``seq, seq + 1, ...`` on ``channel`` at ``times`` (log and publish time)."""
        if not times:
            return
        if not self.available:
            for i, (when, d) in enumerate(zip(times, data, strict=True)):
                self._w.add_message(channel, log_time=when, publish_time=when, sequence=seq + i,
                                    data=d)
            return
        cb, stats = self._chunks, self._stats
        out = cb.record_writer
        offset = out.count
        index = cb.message_indices.get(channel)
        if index is None:
            index = cb.message_indices[channel] = self._index(channel_id=channel, records=[])
        entries, parts, pack = index.records, [], _HEAD.pack
        for i, (when, d) in enumerate(zip(times, data, strict=True)):
            entries.append((when, offset))
            parts.append(pack(5, 22 + len(d), channel, seq + i, when, when))
            parts.append(d)
            offset += 31 + len(d)
        out.write(b"".join(parts))
        lo, hi, n = min(times), max(times), len(times)
        cb.message_start_time = lo if cb.num_messages == 0 else min(lo, cb.message_start_time)
        cb.message_end_time = max(hi, cb.message_end_time)
        cb.num_messages += n
        stats.message_start_time = (lo if stats.message_count == 0
                                    else min(lo, stats.message_start_time))
        stats.message_end_time = max(hi, stats.message_end_time)
        stats.channel_message_counts[channel] += n
        stats.message_count += n
        self._close()


class FoxgloveChannels:
    """Registers the channels above on an ``mcap.writer.Writer`` and writes their messages.

    Step messages are buffered (up to :data:`_BATCH` steps) and written by :meth:`flush`,
    which :meth:`episode_end` and the logger's ``finish`` call.

    Args:
        writer: the open MCAP writer (the logger's).
        t0_ns: start of the synthetic timeline (ns since the Unix epoch).
        dt_s: env seconds per step.
        span_ns: one episode's slot (:func:`episode_span_ns`).
        camera: register ``/camera`` (frames will be written).
    """

    def __init__(self, writer: Any, *, t0_ns: int, dt_s: float, span_ns: int, camera: bool):
        from mcap_protobuf.schema import register_schema

        self._w, self._out = writer, _ChunkAppender(writer)
        self.t0, self.dt_ns, self.span = t0_ns, int(round(dt_s * 1e9)), span_ns
        ids = {name: writer.register_schema(name, "jsonschema", json.dumps(doc).encode())
               for name, doc in (("jumpstart.Reward", _REWARD_SCHEMA), ("foxglove.Log", _LOG_SCHEMA))}
        self._chan = {topic: writer.register_channel(topic, TOPICS[topic][2], ids[TOPICS[topic][0]])
                      for topic in WRITTEN if topic != "/camera"}
        self.camera = camera
        if camera:
            from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

            self._chan["/camera"] = writer.register_channel(
                "/camera", "protobuf", register_schema(writer, CompressedImage))
        self._seq = dict.fromkeys(self._chan, 0)
        self._returns: dict[int, float] = {}
        #: buffered steps: envs, episodes, ts, rewards, returns, action and observation arrays
        self._buf: tuple[list[Any], ...] = ([], [], [], [], [], [], [])
        self._rows, self._key = 0, None
        self.frames = 0

    def time_ns(self, episode: int, t: int) -> int:
        """Synthetic time of step ``t`` (or the frame after ``t`` steps) of ``episode``."""
        return self.t0 + episode * self.span + t * self.dt_ns

    def _add(self, topic: str, when: int, data: bytes) -> None:
        seq = self._seq[topic]
        self._w.add_message(self._chan[topic], log_time=when, publish_time=when,
                            sequence=seq, data=data)
        self._seq[topic] = seq + 1

    def _log(self, when: int, message: str) -> None:
        doc = {"timestamp": {"sec": when // 1_000_000_000, "nsec": when % 1_000_000_000},
               "level": _LEVEL_INFO, "message": message, "name": "jumpstart-eval",
               "file": "", "line": 0}
        self._add("/episode/log", when, json.dumps(doc, separators=(",", ":")).encode())

    def steps(self, *, env_indices: list[int], episodes: list[int], ts: list[int],
              observations: np.ndarray, actions: np.ndarray, rewards: list[float]) -> None:
        """One batched env step: row ``j`` is step ``ts[j]`` of episode ``episodes[j]``."""
        n = len(ts)
        if n == 0:
            return
        acts = np.asarray(actions).reshape(n, -1)
        obs = (np.asarray(observations).reshape(n, -1)
               if observations[0].size <= MAX_OBSERVATION_VALUES else None)
        key = (acts.shape[1], acts.dtype, None if obs is None else (obs.shape[1], obs.dtype))
        if self._rows and key != self._key:
            self.flush()  # what is buffered stacks into one array per field
        self._key, (envs, eps, steps, rews, rets, act_rows, obs_rows) = key, self._buf
        returns = self._returns
        for e, k, t, r in zip(env_indices, episodes, ts, rewards, strict=True):
            if t == 0:
                returns[k] = 0.0
                self._log(self.time_ns(k, 0), f"episode {k} start (env {e})")
            ret = returns[k] = returns.get(k, 0.0) + r
            rets.append(ret)
        envs += env_indices
        eps += episodes
        steps += ts
        rews += rewards
        act_rows.append(acts)
        if obs is not None:
            obs_rows.append(obs)
        self._rows += n
        if self._rows >= _BATCH:
            self.flush()

    def flush(self) -> None:
        """Encode and write the buffered step messages on ``/episode/reward``."""
        if not self._rows:
            return
        envs, eps, steps, rews, rets, act_rows, obs_rows = self._buf
        self._buf, self._rows = ([], [], [], [], [], [], []), 0
        times = (self.t0 + np.asarray(eps, np.int64) * self.span
                 + np.asarray(steps, np.int64) * self.dt_ns).tolist()
        data = step_messages(rews, rets, eps, steps, envs, np.concatenate(act_rows),
                             np.concatenate(obs_rows) if obs_rows else None)
        seq = self._seq["/episode/reward"]
        self._out.add(self._chan["/episode/reward"], seq, times, data)
        self._seq["/episode/reward"] = seq + len(data)

    def episode_end(self, *, episode: int, episode_return: float, length: int,
                    terminated: bool) -> None:
        """The end of an episode, on ``/episode/log`` at the time of its last frame."""
        self.flush()
        self._returns.pop(episode, None)
        how = "terminated" if terminated else "truncated"
        self._log(self.time_ns(episode, length),
                  f"episode {episode} end: return {episode_return:.6g}, {length} steps, {how}")

    def frame(self, episode: int, index: int, rgb: np.ndarray) -> None:
        """Frame ``index`` (after ``index`` steps) of ``episode`` as a JPEG on ``/camera``.

        Args:
            episode: the episode's index in the protocol.
            index: frames so far in the episode (0: after reset; ``t``: after ``t`` steps).
            rgb: ``(H, W, 3)`` uint8 RGB.
        """
        import cv2
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]),
                                [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise McapFormatError(f"cannot JPEG-encode a frame of shape {list(rgb.shape)}")
        when = self.time_ns(episode, index)
        msg = CompressedImage(frame_id="camera", data=jpeg.tobytes(), format="jpeg")
        msg.timestamp.FromNanoseconds(when)
        self._add("/camera", when, msg.SerializeToString())
        self.frames += 1


def check_channel(where: str, topic: str, message_encoding: str, schema: Any) -> None:
    """A channel on one of :data:`TOPICS` must declare its schema name and encodings.

    Raises:
        McapFormatError: names the topic, what it declares and what is expected.
    """
    name, schema_encoding, encoding = TOPICS[topic]
    got = (getattr(schema, "name", None), getattr(schema, "encoding", None), message_encoding)
    if got != (name, schema_encoding, encoding):
        raise McapFormatError(f"{where}: channel {topic} declares schema {str(got[0])[:60]!r} "
                              f"({str(got[1])[:20]}, messages {str(got[2])[:20]}); expected "
                              f"{name} ({schema_encoding}, messages {encoding})")


def check_camera(data: bytes, where: str) -> int:
    """Parse one ``/camera`` message (already bounded in size by the reader).

    Returns:
        The image's byte count.

    Raises:
        McapFormatError: not a ``foxglove.CompressedImage``, format not ``jpeg``/``png``, no
            image bytes, or bytes that do not start like that format.
    """
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from google.protobuf.message import DecodeError

    msg = CompressedImage()
    try:
        msg.ParseFromString(data)
    except (DecodeError, RecursionError, ValueError):
        raise McapFormatError(f"{where} is not a foxglove.CompressedImage") from None
    magic = {"jpeg": b"\xff\xd8\xff", "png": b"\x89PNG\r\n\x1a\n"}
    if msg.format not in magic:
        raise McapFormatError(f"{where}: image format {msg.format[:20]!r} is not 'jpeg' or 'png'")
    if not msg.data.startswith(magic[msg.format]):
        raise McapFormatError(f"{where}: the image bytes are not a {msg.format} image")
    if len(msg.frame_id) > 256:
        raise McapFormatError(f"{where}: frame_id is {len(msg.frame_id)} characters (at most 256)")
    return len(msg.data)


def check_message(topic: str, data: bytes, where: str, frames: int, max_bytes: int) -> int:
    """A message on one of :data:`TOPICS`, at most ``max_bytes`` (the reader's message limit).

    JSON views are not decoded; a ``/camera`` frame is parsed (:func:`check_camera`) and
    counted.

    Returns:
        The frames counted so far, this message included.

    Raises:
        McapFormatError: over ``max_bytes``, more than :data:`MAX_FRAMES` frames, or a frame
            :func:`check_camera` refuses.
    """
    if len(data) > max_bytes:
        raise McapFormatError(f"{where} is {len(data)} bytes, over the {max_bytes}-byte limit "
                              "per message")
    if topic != "/camera":
        return frames
    if frames + 1 > MAX_FRAMES:
        raise McapFormatError(f"{where}: the log holds more than {MAX_FRAMES} frames")
    check_camera(data, where)
    return frames + 1

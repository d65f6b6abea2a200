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

Cost: the step messages are encoded a batch at a time (:func:`numbers_text`: each field of
all the steps in one orjson call, each number as the shortest text that converts back to the
same value of its dtype) and appended to the MCAP writer's open chunk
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
The reader does not decode the JSON channels (their bytes count toward the log's size limits);
they are a view of ``/steps`` and ``/episode``, and ``audit`` checks every message of every
channel here against them (:mod:`eval_harness.foxglove_audit`).
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any

import numpy as np
import orjson

from .errors import McapFormatError

__all__ = ["FoxgloveChannels", "TOPICS", "WRITTEN", "MAX_OBSERVATION_VALUES", "MAX_FRAMES",
           "check_channel", "check_camera", "check_message", "episode_span_ns", "JPEG_QUALITY",
           "numbers_text", "float_texts", "step_messages"]

#: Observations with more numbers than this are not written to ``/episode/observation``.
MAX_OBSERVATION_VALUES = 1024
#: The most ``/camera`` frames one log may hold.
MAX_FRAMES = 1_000_000
#: JPEG quality of ``/camera`` frames (OpenCV's 0-100 scale).
JPEG_QUALITY = 85
_LEVEL_INFO = 2  # foxglove.Log level INFO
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
_NUMPY = orjson.OPT_SERIALIZE_NUMPY
_HEAD = np.dtype([("op", "u1"), ("len", "<u8"), ("channel", "<u2"), ("seq", "<u4"), ("log", "<u8"),
                  ("pub", "<u8")])  # a Message record's 31 bytes before its data


def episode_span_ns(dt_s: float, time_limit: int | None) -> int:
    """One episode's slot on the synthetic timeline (ns).

    ``(time_limit + 1) * dt`` rounded up to a whole second; 10,000 steps when there is no limit.
    """
    steps = (time_limit if time_limit and time_limit > 0 else 10_000) + 1
    return int(math.ceil(steps * dt_s)) * 1_000_000_000


def numbers_text(rows: np.ndarray) -> list[bytes]:
    """Each row of a 2-D array as comma-separated JSON numbers, all rows in one C call.

    Encoded by orjson (numpy arrays natively): each number is the shortest text that converts
    back to the same value of the array's dtype (float64, float32 and float16 alike; integers
    exactly); non-finite values become ``null``; booleans are 0/1; other dtypes go through
    float64.
    """
    rows = np.asarray(rows)
    if rows.dtype.kind == "b":
        rows = rows.astype(np.uint8)
    elif rows.dtype.kind not in "iuf" or rows.dtype.itemsize > 8:
        rows = rows.astype(np.float64)
    if not len(rows):
        return []
    if not rows.shape[1]:
        return [b""] * len(rows)
    return orjson.dumps(np.ascontiguousarray(rows), option=_NUMPY)[2:-2].split(b"],[")


def float_texts(values: list[float]) -> list[bytes]:
    """Each value as float64's shortest JSON text (orjson, one C call; non-finite: ``null``)."""
    text = orjson.dumps(np.asarray(values, np.float64).reshape(-1), option=_NUMPY)
    return text[1:-1].split(b",") if len(text) > 2 else []


def step_messages(rewards: list[float], returns: list[float], episodes: list[int], ts: list[int],
                  envs: list[int], actions: np.ndarray, observations: np.ndarray | None
                  ) -> list[bytes]:
    """The ``/episode/reward`` messages of steps ``j`` (``actions``/``observations``: 2-D).

    Each float field of all the steps is encoded at once by orjson (:func:`numbers_text`;
    rewards and returns as float64), then each message is one bytes ``%``-format of the field
    texts and the integer ``episode``, ``t`` and ``env``.
    """
    fields = [float_texts(rewards), float_texts(returns), episodes, ts, envs, numbers_text(actions)]
    fmt = b'{"value":%s,"return":%s,"episode":%d,"t":%d,"env":%d,"action":[%s]'
    if observations is not None:
        fields.append(numbers_text(observations))
        fmt += b',"observation":[%s]'
    fmt += b"}"
    return [fmt % row for row in zip(*fields, strict=True)]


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
            """A message index whose entries are ``(n, 2)`` arrays (``blocks``), packed at once."""

            def __init__(self, **kwargs: Any):
                super().__init__(**kwargs)
                self.blocks: list[np.ndarray] = []

            def write(self, stream: Any) -> None:
                rows = [np.asarray(self.records, "<u8").reshape(-1, 2), *self.blocks]
                entries = np.concatenate(rows).tobytes()
                stream.write(struct.pack("<BQHI", 0x07, 6 + len(entries), self.channel_id,
                                         len(entries)) + entries)

        self._w, self._index = writer, _Index
        self._chunks = getattr(writer, "_Writer__chunk_builder", None)
        self._stats = getattr(writer, "_Writer__statistics", None)
        self._close = getattr(writer, "_Writer__maybe_finalize_chunk", None)
        self.available = (isinstance(self._chunks, ChunkBuilder)
                          and isinstance(self._stats, Statistics) and callable(self._close))

    def add(self, channel: int, seq: int, times: np.ndarray, data: list[bytes]) -> None:
        """Messages ``seq, seq + 1, ...`` on ``channel`` at ``times`` (int64 ns: log = publish).

        All their Message records are packed by numpy and written as one bytes object.
        """
        n = len(data)
        if not n:
            return
        if not self.available:
            for i, (when, d) in enumerate(zip(times.tolist(), data, strict=True)):
                self._w.add_message(channel, log_time=when, publish_time=when, sequence=seq + i,
                                    data=d)
            return
        cb, stats = self._chunks, self._stats
        out = cb.record_writer
        lens = np.fromiter(map(len, data), np.int64, n)
        offsets = out.count + np.concatenate(([0], np.cumsum(31 + lens[:-1])))
        head = np.empty(n, _HEAD)
        head["op"], head["len"], head["channel"] = 5, 22 + lens, channel
        head["seq"], head["log"], head["pub"] = np.arange(seq, seq + n), times, times
        raw = head.tobytes()
        parts: list[bytes] = [b""] * (2 * n)
        parts[0::2] = [raw[i:i + 31] for i in range(0, 31 * n, 31)]
        parts[1::2] = data
        out.write(b"".join(parts))
        index = cb.message_indices.get(channel)
        if not isinstance(index, self._index):  # none yet, or add_message's: keep its entries
            index = cb.message_indices[channel] = self._index(
                channel_id=channel, records=list(index.records) if index is not None else [])
        index.blocks.append(np.column_stack([times, offsets]).astype("<u8"))
        lo, hi = int(times.min()), int(times.max())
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

    Step messages are written a run of steps at a time: the logger calls :meth:`steps` with
    each ``/steps`` chunk it writes (up to 256 steps; every episode's end flushes one).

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
        self._returns: dict[int, float] = {}  # return so far of each open episode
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
              rewards: list[float], actions: np.ndarray, observations: np.ndarray) -> None:
        """Write the ``/episode/reward`` messages of a run of steps (the logger's ``/steps`` chunk).

        Row ``j`` is step ``ts[j]`` of episode ``episodes[j]``, in the order they were taken;
        ``actions`` and ``observations`` are ``(rows, ...)`` arrays (flattened per row here).
        A step ``t == 0`` also writes its episode's start on ``/episode/log``.
        """
        n = len(ts)
        if n == 0:
            return
        acts = np.asarray(actions).reshape(n, -1)
        obs = np.asarray(observations).reshape(n, -1)
        returns, rets = self._returns, []
        for k, t, r in zip(episodes, ts, rewards, strict=True):
            ret = returns[k] = (0.0 if t == 0 else returns.get(k, 0.0)) + r
            rets.append(ret)
        steps = np.asarray(ts, np.int64)
        for j in np.flatnonzero(steps == 0).tolist():
            self._log(self.time_ns(episodes[j], 0), f"episode {episodes[j]} start (env {env_indices[j]})")
        times = self.t0 + np.asarray(episodes, np.int64) * self.span + steps * self.dt_ns
        data = step_messages(rewards, rets, episodes, ts, env_indices, acts,
                             obs if obs.shape[1] <= MAX_OBSERVATION_VALUES else None)
        seq = self._seq["/episode/reward"]
        self._out.add(self._chan["/episode/reward"], seq, times, data)
        self._seq["/episode/reward"] = seq + n

    def episode_end(self, *, episode: int, episode_return: float, length: int,
                    terminated: bool) -> None:
        """The end of an episode, on ``/episode/log`` at the time of its last frame."""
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

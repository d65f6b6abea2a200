"""Per-step MCAP channels that Foxglove plots and shows without plugins.

Written by :class:`~eval_harness.mcap_log.McapLogger` beside its compact ``/steps`` chunks
(which stay what the audit reads) unless the log is *lite* (``--mcap-lite``):

=====================  ==========================  =========  ======================================
topic                  schema (encoding)           messages   fields
=====================  ==========================  =========  ======================================
``/episode/reward``    ``jumpstart.Reward``        one a step ``value`` (the step's reward),
                       (jsonschema, json)                     ``return`` (return so far, this step
                                                              included), ``episode``, ``t``, ``env``
``/episode/action``    ``jumpstart.Vector``        one a step ``values``: the action, flattened
                       (jsonschema, json)                     (a discrete action: one number)
``/episode/observation`` ``jumpstart.Vector``      one a step ``values``: the policy input, flattened;
                       (jsonschema, json)                     only when it has at most
                                                              :data:`MAX_OBSERVATION_VALUES` numbers
                                                              (image inputs: see ``/camera``)
``/episode/log``       ``foxglove.Log``            2 an       "episode k start" / "episode k end:
                       (jsonschema, json)          episode    return, length, terminated|truncated"
``/camera``            ``foxglove.CompressedImage`` one a     JPEG of the rendered frame (with
                       (protobuf, protobuf)        frame      ``--video`` only)
=====================  ==========================  =========  ======================================

Plot ``/episode/reward.value``, ``/episode/reward.return`` or ``/episode/action.values[0]``.

Time: messages carry **synthetic** ``log_time``s so Foxglove's timeline plays episodes one after
another at the env's speed: step ``t`` of episode ``k`` (its input, action and reward) and the
frame after ``t`` steps are at ``t0 + k * span + t * dt``, where ``t0`` is the log's creation
time (ns since the Unix epoch), ``dt`` the env's seconds per step and ``span`` one episode slot:
``(time limit + 1) * dt`` rounded up to a whole second (episodes never overlap, whatever
``num_envs`` ran them). ``/steps`` and ``/episode`` keep their wall-clock times.

Reading (:func:`check_channel`, :func:`check_camera`): a log's channels on these topics must
declare the schema name and encodings above; ``/camera`` messages are parsed (bounded by the
reader's per-message and per-chunk limits) and must be non-empty ``jpeg`` or ``png`` images.
The JSON channels are a view of ``/steps``, which the audit checks: the reader does not decode
them (their bytes still count toward the log's size limits).
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

from .errors import McapFormatError

__all__ = ["FoxgloveChannels", "TOPICS", "MAX_OBSERVATION_VALUES", "MAX_FRAMES", "check_channel",
           "check_camera", "check_message", "episode_span_ns", "JPEG_QUALITY"]

#: Observations with more numbers than this are not written to ``/episode/observation``.
MAX_OBSERVATION_VALUES = 1024
#: The most ``/camera`` frames one log may hold.
MAX_FRAMES = 1_000_000
#: JPEG quality of ``/camera`` frames (OpenCV's 0-100 scale).
JPEG_QUALITY = 85
_LEVEL_INFO = 2  # foxglove.Log level INFO

_REWARD_SCHEMA = {
    "title": "jumpstart.Reward", "type": "object",
    "properties": {"value": {"type": "number", "description": "reward of this step"},
                   "return": {"type": "number", "description": "return so far (this step included)"},
                   "episode": {"type": "integer"}, "t": {"type": "integer"},
                   "env": {"type": "integer"}},
}
_VECTOR_SCHEMA = {
    "title": "jumpstart.Vector", "type": "object",
    "properties": {"values": {"type": "array", "items": {"type": "number"}},
                   "episode": {"type": "integer"}, "t": {"type": "integer"}},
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
#: topic → (schema name, schema encoding, message encoding).
TOPICS: dict[str, tuple[str, str, str]] = {
    "/episode/reward": ("jumpstart.Reward", "jsonschema", "json"),
    "/episode/action": ("jumpstart.Vector", "jsonschema", "json"),
    "/episode/observation": ("jumpstart.Vector", "jsonschema", "json"),
    "/episode/log": ("foxglove.Log", "jsonschema", "json"),
    "/camera": ("foxglove.CompressedImage", "protobuf", "protobuf"),
}


def episode_span_ns(dt_s: float, time_limit: int | None) -> int:
    """One episode's slot on the synthetic timeline (ns).

    ``(time_limit + 1) * dt`` rounded up to a whole second; 10,000 steps when there is no limit.
    """
    steps = (time_limit if time_limit and time_limit > 0 else 10_000) + 1
    return int(math.ceil(steps * dt_s)) * 1_000_000_000


def _number(v: float) -> bytes:
    """One JSON number (``repr`` round-trips a float); a non-finite value becomes null."""
    return repr(float(v)).encode() if math.isfinite(v) else b"null"


def _numbers(a: np.ndarray) -> str:
    """A flat array as JSON numbers (float repr round-trips; non-finite values become null)."""
    flat = np.asarray(a).ravel()
    if flat.dtype.kind in "iub":
        return ",".join(str(int(v)) for v in flat.tolist())
    return ",".join(repr(v) if math.isfinite(v) else "null" for v in flat.astype(float).tolist())


class FoxgloveChannels:
    """Registers the channels above on an ``mcap.writer.Writer`` and writes their messages.

    Args:
        writer: the open MCAP writer (the logger's).
        t0_ns: start of the synthetic timeline (ns since the Unix epoch).
        dt_s: env seconds per step.
        span_ns: one episode's slot (:func:`episode_span_ns`).
        camera: register ``/camera`` (frames will be written).
    """

    def __init__(self, writer: Any, *, t0_ns: int, dt_s: float, span_ns: int, camera: bool):
        from mcap_protobuf.schema import register_schema

        self._w = writer
        self.t0, self.dt_ns, self.span = t0_ns, int(round(dt_s * 1e9)), span_ns
        ids: dict[str, int] = {}
        for name, doc in (("jumpstart.Reward", _REWARD_SCHEMA), ("jumpstart.Vector", _VECTOR_SCHEMA),
                          ("foxglove.Log", _LOG_SCHEMA)):
            ids[name] = writer.register_schema(name, "jsonschema", json.dumps(doc).encode())
        self._chan = {topic: writer.register_channel(topic, enc, ids[schema])
                      for topic, (schema, _, enc) in TOPICS.items() if enc == "json"}
        self.camera = camera
        if camera:
            from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

            self._chan["/camera"] = writer.register_channel(
                "/camera", "protobuf", register_schema(writer, CompressedImage))
        self._seq = dict.fromkeys(self._chan, 0)
        self._returns: dict[int, float] = {}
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
        with_obs = observations[0].size <= MAX_OBSERVATION_VALUES if len(observations) else False
        for j, (e, k, t, r) in enumerate(zip(env_indices, episodes, ts, rewards, strict=True)):
            when = self.time_ns(k, t)
            if t == 0:
                self._returns[k] = 0.0
                self._log(when, f"episode {k} start (env {e})")
            ret = self._returns.get(k, 0.0) + r
            self._returns[k] = ret
            self._add("/episode/reward", when,
                      b'{"value":%s,"return":%s,"episode":%d,"t":%d,"env":%d}'
                      % (_number(r), _number(ret), k, t, e))
            self._add("/episode/action", when, b'{"values":[%s],"episode":%d,"t":%d}'
                      % (_numbers(actions[j]).encode(), k, t))
            if with_obs:
                self._add("/episode/observation", when, b'{"values":[%s],"episode":%d,"t":%d}'
                          % (_numbers(observations[j]).encode(), k, t))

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

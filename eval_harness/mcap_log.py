"""MCAP audit logs: every step of an evaluation, readable by standard MCAP tools.

Channels (JSON-encoded messages with a JSON Schema each):

- ``/steps``: consecutive steps in chunks of up to :data:`CHUNK` steps:
  ``{"steps": [{env, episode, t, reward, terminated, truncated}, ...], "observations": A,
  "actions": A}`` where ``A`` is ``{"dtype", "shape", "data"}`` (``data``: base64 of the C-order
  bytes of the stacked arrays, row ``i`` belonging to ``steps[i]``). ``observations`` are the
  policy inputs that chose the actions; ``reward`` is the float the env returned (JSON
  round-trips it exactly). Chunking keeps logging cheap (one JSON message per 256 steps);
- ``/episode``: one message per episode boundary ``{env, episode, seed, return, length,
  terminated}``.

Metadata records: ``evaluation`` (policy id, protocol JSON, env spec JSON, recipe JSON, library
versions, host, created_at), ``artifacts`` (sha256 of every artifact file) and, written last,
``result`` (the claimed per-episode returns, lengths, seeds and the normalized score).
"""

from __future__ import annotations

import base64
import json
import time
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from .errors import McapFormatError

__all__ = ["McapLogger", "read_log", "LoggedRun", "encode_array", "decode_array"]

CHUNK = 256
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


def encode_array(a: np.ndarray) -> dict[str, Any]:
    """``{"dtype", "shape", "data": base64}`` of an array."""
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": base64.b64encode(a.tobytes()).decode()}


def decode_array(doc: dict[str, Any]) -> np.ndarray:
    """Inverse of :func:`encode_array`."""
    return np.frombuffer(base64.b64decode(doc["data"]), dtype=np.dtype(doc["dtype"])).reshape(doc["shape"])


class McapLogger:
    """Writes one evaluation to an MCAP file (use as a context manager)."""

    def __init__(self, path: str | Path, metadata: dict[str, str], artifacts: dict[str, str]):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(self.path.name + ".incomplete")
        self._f: BinaryIO = open(self._tmp, "wb")
        self._w = Writer(self._f, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="jumpstart-zoo eval_harness")
        step_schema = self._w.register_schema("jumpstart.StepChunk", "jsonschema",
                                              json.dumps(_STEP_SCHEMA).encode())
        ep_schema = self._w.register_schema("jumpstart.Episode", "jsonschema",
                                            json.dumps(_EPISODE_SCHEMA).encode())
        self._step = self._w.register_channel("/steps", "json", step_schema)
        self._episode = self._w.register_channel("/episode", "json", ep_schema)
        self._w.add_metadata("evaluation", metadata)
        self._w.add_metadata("artifacts", artifacts)
        self._seq = 0
        self._steps: list[dict[str, Any]] = []
        self._obs: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []

    def _now(self) -> int:
        return time.time_ns()

    def _write(self, channel: int, doc: dict[str, Any]) -> None:
        now = self._now()
        self._w.add_message(channel, log_time=now, publish_time=now, sequence=self._seq,
                            data=json.dumps(doc).encode())
        self._seq += 1

    def _flush(self) -> None:
        if not self._steps:
            return
        self._write(self._step, {"steps": self._steps,
                                 "observations": encode_array(np.concatenate(self._obs)),
                                 "actions": encode_array(np.concatenate(self._actions))})
        self._steps, self._obs, self._actions = [], [], []

    def steps(self, *, env_indices: list[int], episodes: list[int], ts: list[int],
              observations: np.ndarray, actions: np.ndarray, rewards: list[float],
              terminated: list[bool], truncated: list[bool]) -> None:
        """Log one batched env step (buffered; written in chunks of about :data:`CHUNK` steps)."""
        self._steps.extend({"env": e, "episode": k, "t": t, "reward": r, "terminated": te,
                            "truncated": tr}
                           for e, k, t, r, te, tr in zip(env_indices, episodes, ts, rewards,
                                                         terminated, truncated, strict=True))
        self._obs.append(observations)
        self._actions.append(actions)
        if len(self._steps) >= CHUNK:
            self._flush()

    def episode_end(self, *, env_index: int, episode: int, seed: int, episode_return: float,
                    length: int, terminated: bool) -> None:
        """Log an episode boundary."""
        self._flush()  # the episode's steps precede its boundary in the file
        self._write(self._episode, {"env": env_index, "episode": episode, "seed": seed,
                                    "return": episode_return, "length": length,
                                    "terminated": terminated})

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
                 episodes: dict[int, dict[str, Any]]):
        self.metadata = metadata
        self.steps = steps
        self.episodes = episodes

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
        return {k: json.loads(v) for k, v in self.metadata["result"].items()}


def read_log(path: str | Path) -> LoggedRun:
    """Read an evaluation log.

    Raises:
        McapFormatError: not an MCAP file, truncated, or missing the evaluation records.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    p = Path(path)
    if not p.is_file():
        raise McapFormatError(f"{p} does not exist")
    with open(p, "rb") as f:
        head = f.read(8)
        if head[:5] != b"\x89MCAP":
            raise McapFormatError(f"{p} is not an MCAP file (bad magic bytes)")
        f.seek(0)
        try:
            reader = make_reader(f)
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            steps: dict[int, list[dict[str, Any]]] = {}
            episodes: dict[int, dict[str, Any]] = {}
            for _, channel, message in reader.iter_messages(log_time_order=False):
                doc = json.loads(message.data)
                if channel.topic == "/steps":
                    obs = decode_array(doc["observations"])
                    actions = decode_array(doc["actions"])
                    if len(obs) != len(doc["steps"]) or len(actions) != len(doc["steps"]):
                        raise ValueError("a step chunk's arrays do not match its steps")
                    for i, s in enumerate(doc["steps"]):
                        steps.setdefault(s["episode"], []).append(
                            {**s, "observation": obs[i], "action": actions[i]})
                elif channel.topic == "/episode":
                    episodes[doc["episode"]] = doc
        except (McapError, json.JSONDecodeError, KeyError, ValueError, EOFError, TypeError) as exc:
            raise McapFormatError(f"{p} is truncated or corrupt: {exc}") from None
    for record in ("evaluation", "artifacts", "result"):
        if record not in metadata:
            raise McapFormatError(f"{p} lacks the '{record}' metadata record (truncated, or not "
                                  "an evaluation log)")
    for ep in steps.values():
        ep.sort(key=lambda d: d["t"])
    return LoggedRun(metadata, steps, episodes)

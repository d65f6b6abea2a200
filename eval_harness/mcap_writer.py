"""Writing an evaluation's MCAP audit log (the layout: :mod:`eval_harness.mcap_format`).

:class:`McapLogger` writes ``/steps`` chunks and ``/episode`` boundaries (and, unless the log
is *lite*, the per-step Foxglove channels of :mod:`eval_harness.foxglove_channels`), the
``evaluation`` and ``artifacts`` metadata first and the claimed ``result`` last, to
``<path>.incomplete``, renamed into place only by :meth:`McapLogger.finish`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from .errors import McapFormatError
from .foxglove_channels import float_texts
from .mcap_format import CHUNK, EPISODE_SCHEMA, STEP_SCHEMA, array_sha256, encode_array

__all__ = ["McapLogger"]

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
                                              json.dumps(STEP_SCHEMA).encode())
        ep_schema = self._w.register_schema("jumpstart.Episode", "jsonschema",
                                            json.dumps(EPISODE_SCHEMA).encode())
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

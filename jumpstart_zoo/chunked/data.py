"""Training data for chunked policies: (observation, action chunk, mask) samples.

The normalization statistics are fitted here and travel in the artifact.

A sample starting at step ``t`` of an episode of length ``T`` is the observation ``o_t`` and the
``chunk_size`` actions ``a_t … a_{t+H-1}``; positions past the episode's end (``t + k >= T``)
are padded with the episode's last action and **masked** (``mask = 0``) so that the losses
never train on them — chunks never cross into the next episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

__all__ = ["Normalizer", "ChunkData", "episode_starts", "load_chunk_data"]


@dataclass
class Normalizer:
    """Observation and action scaling, fitted on the training data.

    Each model states its modes (``obs_mode``, ``action_mode`` in the model table), as LeRobot's
    normalization mappings do: ``"zscore"`` (mean/std; ACT, VQ-BeT) or ``"minmax"`` (to [-1, 1];
    Diffusion Policy, whose FiLM layers apply Mish to the observation: z-scores reach Mish's
    saturated, non-monotonic region below -1.2 and lose the sign of the state there).

    Attributes:
        obs_mean, obs_std: ``(obs_dim,)``; std floored at 1e-6.
        act_mean, act_std: ``(act_dim,)``.
        act_min, act_max: ``(act_dim,)``.
        obs_min, obs_max: ``(obs_dim,)``; ``None`` in artifacts written before they were stored
            (those were all ``zscore``).
    """

    obs_mean: np.ndarray
    obs_std: np.ndarray
    act_mean: np.ndarray
    act_std: np.ndarray
    act_min: np.ndarray
    act_max: np.ndarray
    obs_min: np.ndarray | None = None
    obs_max: np.ndarray | None = None

    _KEYS = ("obs_mean", "obs_std", "act_mean", "act_std", "act_min", "act_max", "obs_min", "obs_max")

    @classmethod
    def fit(cls, obs: np.ndarray, actions: np.ndarray) -> Normalizer:
        """Statistics of ``obs (N, obs_dim)`` and ``actions (N, act_dim)``."""
        return cls(obs.mean(0), np.maximum(obs.std(0), 1e-6), actions.mean(0),
                   np.maximum(actions.std(0), 1e-6), actions.min(0), actions.max(0),
                   obs.min(0), obs.max(0))

    def to_dict(self) -> dict[str, list[float]]:
        """JSON-able (stored in config.json's backend config)."""
        return {k: np.asarray(getattr(self, k), dtype=np.float64).tolist()
                for k in self._KEYS if getattr(self, k) is not None}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalizer:
        """Inverse of :meth:`to_dict`."""
        return cls(**{k: np.asarray(v, dtype=np.float32) for k, v in d.items()})

    def obs(self, x: np.ndarray, mode: str = "zscore") -> np.ndarray:
        """Observations in model space: ``"zscore"`` or ``"minmax"`` ([-1, 1] on the data's range)."""
        if mode == "zscore":
            return ((x - self.obs_mean) / self.obs_std).astype(np.float32)
        if self.obs_min is None or self.obs_max is None:
            raise ValueError("this normalizer has no observation range (obs_min/obs_max)")
        return _to_unit(x, self.obs_min, self.obs_max)

    def actions(self, a: np.ndarray, mode: str) -> np.ndarray:
        """Actions in model space: ``"zscore"`` or ``"minmax"`` ([-1, 1])."""
        if mode == "zscore":
            return ((a - self.act_mean) / self.act_std).astype(np.float32)
        return _to_unit(a, self.act_min, self.act_max)

    def unactions(self, a: np.ndarray, mode: str) -> np.ndarray:
        """Inverse of :meth:`actions`."""
        if mode == "zscore":
            return (a * self.act_std + self.act_mean).astype(np.float32)
        return _from_unit(a, self.act_min, self.act_max)


def episode_starts(episode_end: np.ndarray) -> np.ndarray:
    """``(N,)`` index of the first step of each step's episode, from ``episode_end`` (sorted)."""
    ends = np.unique(episode_end)
    firsts = np.r_[0, ends[:-1]]
    return firsts[np.searchsorted(ends, episode_end)]


def _to_unit(x: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """``x`` mapped from [low, high] to [-1, 1] (a constant dimension maps to -1)."""
    span = np.maximum(high - low, 1e-6)
    return (2.0 * (x - low) / span - 1.0).astype(np.float32)


def _from_unit(x: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_to_unit`."""
    span = np.maximum(high - low, 1e-6)
    return ((x + 1.0) / 2.0 * span + low).astype(np.float32)


@dataclass
class ChunkData:
    """Flattened episodes of a dataset, ready for chunk sampling.

    Attributes:
        obs: ``(N, obs_dim)`` float32, raw (after the preprocessing recipe).
        actions: ``(N, act_dim)`` float32, raw.
        episode_end: ``(N,)`` int64, index one past the last step of each step's episode.
        normalizer: fitted on ``obs`` and ``actions``.
        recipe: the preprocessing recipe (shared with the harness).
        action_space: ``{"type": "box", "shape", "low", "high"}``.
    """

    obs: np.ndarray
    actions: np.ndarray
    episode_end: np.ndarray
    normalizer: Normalizer
    recipe: Any
    action_space: dict[str, Any]

    def __len__(self) -> int:
        return int(self.obs.shape[0])

    @cached_property
    def episode_start(self) -> np.ndarray:
        """``(N,)`` int64, index of the first step of each step's episode."""
        return episode_starts(self.episode_end)

    def sample(self, rng: np.random.Generator, batch: int, chunk: int, mode: str,
               obs_mode: str = "zscore", obs_steps: int = 1,
               all_positions: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A random batch: normalized ``obs``, ``chunks (B, chunk, act_dim)`` and ``mask (B, chunk)``.

        ``mode``/``obs_mode`` are the action/observation normalizations. ``obs`` is
        ``(B, obs_dim)`` for ``obs_steps`` 1, else the history ``(B, obs_steps, obs_dim)``
        ending at the chunk's first step. ``mask`` is 1 inside the episode and 0 past its end.
        ``all_positions`` (with a history): see :meth:`at`.
        """
        start = rng.integers(0, len(self), size=batch)
        return self.at(start, chunk, mode, obs_mode, obs_steps, all_positions)

    def at(self, start: np.ndarray, chunk: int, mode: str, obs_mode: str = "zscore",
           obs_steps: int = 1, all_positions: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`sample`, for given start indices ``(B,)``.

        A history reaching back before its episode's first step repeats that first observation
        (as the policy does at the start of an episode), never the previous episode's.

        ``all_positions`` (``obs_steps`` > 1): a chunk for every history position, the one that
        starts at that position's step: ``chunks (B, obs_steps, chunk, act_dim)`` and ``mask
        (B, obs_steps, chunk)``, the last position being :meth:`sample`'s chunk; a position
        before the episode's first step (a repeated first observation) is masked out entirely.
        """
        offs = np.arange(chunk)
        end = self.episode_end[start]
        if obs_steps == 1 or not all_positions:
            idx = start[:, None] + offs[None, :]
            mask = (idx < end[:, None]).astype(np.float32)
            idx = np.minimum(idx, end[:, None] - 1)  # pad with the episode's last action (masked)
            acts = self.normalizer.actions(self.actions[idx], mode)
            if obs_steps == 1:
                return self.normalizer.obs(self.obs[start], obs_mode), acts, mask
        first = self.episode_start[start][:, None]
        pos = start[:, None] + np.arange(1 - obs_steps, 1)[None, :]  # (B, T)
        hist = np.maximum(pos, first)
        obs = self.normalizer.obs(self.obs[hist], obs_mode)
        if not all_positions:
            return obs, acts, mask
        idx = hist[:, :, None] + offs[None, None, :]  # (B, T, chunk)
        mask = ((idx < end[:, None, None]) & (pos >= first)[:, :, None]).astype(np.float32)
        idx = np.minimum(idx, end[:, None, None] - 1)
        return obs, self.normalizer.actions(self.actions[idx], mode), mask


def load_chunk_data(dataset: str) -> tuple[ChunkData, Any]:
    """Episodes of a catalog dataset through its preprocessing recipe, and the Minari dataset.

    Raises:
        UnknownAlgorithm: the dataset's actions are discrete or its observations are images
            (the chunked policies here are for continuous control from state).
    """
    from .. import catalog
    from ..datasets.convert import action_space_doc
    from ..datasets.minari_io import load_dataset
    from ..errors import UnknownAlgorithm
    from ..preprocessing import default_recipe

    entry = catalog.get(dataset)
    if entry.action_space != "continuous":
        raise UnknownAlgorithm(entry.dataset, [e.dataset for e in catalog.entries()
                                               if e.action_space == "continuous"][:5],
                               reason="chunked policies need continuous actions; not for dataset")
    ds = load_dataset(entry.dataset)
    recipe = default_recipe(entry.domain, ds.observation_space)
    obs_parts, act_parts, ends = [], [], []
    total = 0
    for ep in ds.iterate_episodes():
        o = np.asarray(recipe.episode(ep.observations), dtype=np.float32)[: len(ep.actions)]
        a = np.asarray(ep.actions, dtype=np.float32).reshape(len(ep.actions), -1)
        if o.ndim != 2:
            raise UnknownAlgorithm(entry.dataset, [], reason="chunked policies need state "
                                   "(vector) observations; not for dataset")
        total += len(a)
        obs_parts.append(o)
        act_parts.append(a)
        ends.append(np.full(len(a), total, dtype=np.int64))
    obs, actions = np.concatenate(obs_parts), np.concatenate(act_parts)
    return ChunkData(obs, actions, np.concatenate(ends), Normalizer.fit(obs, actions), recipe,
                     action_space_doc(ds.action_space)), ds

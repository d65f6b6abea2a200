"""The :class:`Policy` every backend returns: batch-first numpy in, numpy out."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from .errors import SpaceMismatchError

__all__ = ["Policy", "RowGenerators"]


class RowGenerators:
    """The random streams of a batch's rows: one ``torch.Generator`` per episode.

    With ``episode_seeds`` (see :meth:`Policy.act`), row ``j`` samples only from its own
    generator, seeded with ``episode_seeds[j]`` (the episode's reset seed) when the row starts
    that episode: a new seed on that row, or the first ``act`` after :meth:`forget`. A row whose
    seed is ``-1`` (a finished slot) has no generator, so nothing is drawn for it. An episode's
    samples thus depend on its seed alone, not on the batch size or on which row runs it.
    Without ``episode_seeds`` every row draws, in row order, from one shared generator seeded
    by :meth:`seed` (default 0).
    """

    def __init__(self) -> None:
        import torch

        self._shared = torch.Generator().manual_seed(0)
        self._rows: list[Any] = []
        self._seeds: list[int | None] = []
        self._current: list[Any] = []

    def seed(self, seed: int) -> None:
        """Seed the shared generator (used when ``act`` gets no ``episode_seeds``)."""
        self._shared.manual_seed(int(seed))

    def forget(self, mask: Any = None) -> None:
        """Re-seed all rows (``mask=None``) or the masked ones when they next get a seed."""
        if mask is None:
            self._seeds = [None] * len(self._seeds)
            return
        for i, flag in enumerate(np.asarray(mask, dtype=bool).reshape(-1)):
            if flag and i < len(self._seeds):
                self._seeds[i] = None

    def update(self, episode_seeds: np.ndarray | None, batch: int) -> None:
        """Set the generators of this ``act`` call's rows (``episode_seeds``: ``(batch,)`` or None)."""
        import torch

        if episode_seeds is None:
            self._current = [self._shared] * batch
            return
        while len(self._rows) < batch:
            self._rows.append(torch.Generator())
            self._seeds.append(None)
        current: list[Any] = []
        for j, s in enumerate(episode_seeds.tolist()):
            if s < 0:
                current.append(None)
                continue
            if self._seeds[j] != s:
                self._rows[j].manual_seed(s)
                self._seeds[j] = s
            current.append(self._rows[j])
        self._current = current

    def current(self) -> list[Any]:
        """Per row of the current ``act`` call: its ``torch.Generator``, or None (draw nothing)."""
        return list(self._current)


class Policy(ABC):
    """A loaded, ready-to-act policy.

    Args:
        config: the artifact's ``config.json`` document.
        policy_id: the id it was loaded by (None for an in-memory policy).
        files: ``{file name: sha256}`` of the verified artifact files.

    Attributes:
        config: as given.
        policy_id: as given.
        files: as given.
        observation_shape: shape of one observation, without the batch axis.
        stateful: True when ``act`` depends on earlier calls (DT's context, action chunks);
            call :meth:`reset` at episode starts.
        stochastic_mode: what ``deterministic=False`` samples, or None when the policy has no
            stochastic mode (its samples are its deterministic actions;
            :attr:`no_stochastic_reason` says why).
    """

    stateful: bool = False

    def __init__(self, config: dict[str, Any], policy_id: str | None = None,
                 files: dict[str, str] | None = None):
        self.config = config
        self.policy_id = policy_id
        self.files = dict(files or {})
        self.observation_shape: tuple[int, ...] = tuple(config["observation_shape"])
        self._rng = RowGenerators()

    @property
    def stochastic_mode(self) -> str | None:
        """What ``deterministic=False`` samples; None: no stochastic mode (the default)."""
        return None

    @property
    def no_stochastic_reason(self) -> str:
        """Why :attr:`stochastic_mode` is None (meaningless when it is not)."""
        return f"{self.algorithm} policies have no sampler"

    def seed(self, seed: int) -> None:
        """Seed the generator rows share when ``act`` gets no ``episode_seeds``."""
        self._rng.seed(seed)

    @property
    def algorithm(self) -> str:
        """The study algorithm name (``iql``, ``dt``, ...)."""
        return str(self.config["algorithm"])

    @property
    def action_space(self) -> Any:
        """The action space as a ``gymnasium.spaces`` object (Box or Discrete)."""
        import gymnasium as gym

        space = self.config["action_space"]
        if space["type"] == "discrete":
            return gym.spaces.Discrete(int(space["n"]))
        return gym.spaces.Box(low=np.asarray(space["low"], dtype=np.float32),
                              high=np.asarray(space["high"], dtype=np.float32),
                              shape=tuple(space["shape"]), dtype=np.float32)

    @property
    def is_discrete(self) -> bool:
        """Whether actions are integers (Discrete) rather than vectors (Box)."""
        return self.config["action_space"]["type"] == "discrete"

    def _check_batch(self, obs: Any) -> np.ndarray:
        arr = np.asarray(obs)
        if arr.ndim == len(self.observation_shape) and arr.shape == self.observation_shape:
            raise SpaceMismatchError((-1, *self.observation_shape), arr.shape,
                                     "act() is batch-first: add a batch axis (obs[None])")
        if arr.shape[1:] != self.observation_shape:
            raise SpaceMismatchError((-1, *self.observation_shape), arr.shape,
                                     f"observation batch does not match policy "
                                     f"{self.policy_id or self.algorithm}")
        if arr.shape[0] == 0:
            raise SpaceMismatchError((-1, *self.observation_shape), arr.shape, "empty batch")
        return arr

    def act(self, obs: Any, *, rewards: Any = None, deterministic: bool = True,
            episode_seeds: Any = None) -> np.ndarray:
        """Actions for a batch of observations.

        Args:
            obs: ``(B, *observation_shape)`` array.
            rewards: ``(B,)`` reward each row received on arriving at ``obs`` (0 right after a
                reset); used by return-conditioned policies (DT), ignored by the others.
            deterministic: greedy/mean action (True) or a sample from the policy (False; the
                deterministic action when :attr:`stochastic_mode` is None).
            episode_seeds: ``(B,)`` integers: the reset seed of the episode each row is in, or
                -1 for a row whose action will be discarded (a finished slot: nothing is drawn
                for it). Each episode then samples from its own generator (see
                :class:`RowGenerators`); None: all rows share the :meth:`seed` generator.

        Returns:
            ``(B, action_dim)`` float32 for Box actions, ``(B,)`` int64 for Discrete ones.

        Raises:
            SpaceMismatchError: ``obs`` is not a batch of the policy's observation shape, or
                ``rewards`` / ``episode_seeds`` do not have one entry (seeds: an integer >= -1)
                per row.
        """
        arr = self._check_batch(obs)
        if rewards is not None:
            rewards = np.asarray(rewards, dtype=np.float64).reshape(-1)
            if rewards.shape[0] != arr.shape[0]:
                raise SpaceMismatchError((arr.shape[0],), rewards.shape,
                                         "rewards must have one entry per observation row")
        seeds = None
        if episode_seeds is not None:
            seeds = np.asarray(episode_seeds)
            if seeds.shape != (arr.shape[0],):
                raise SpaceMismatchError((arr.shape[0],), seeds.shape,
                                         "episode_seeds must have one entry per observation row")
            if seeds.dtype.kind not in "iu" or (seeds < -1).any():
                raise SpaceMismatchError("integers >= -1", seeds.tolist(),
                                         "episode_seeds: each row's episode reset seed, or -1")
            seeds = seeds.astype(np.int64)
        self._rng.update(seeds, arr.shape[0])
        return self._act(arr, rewards, deterministic)

    @abstractmethod
    def _act(self, obs: np.ndarray, rewards: np.ndarray | None, deterministic: bool) -> np.ndarray:
        """Backend-specific action computation on a validated batch."""

    def reset(self, mask: Any = None) -> None:
        """Start new episodes: all rows (``mask=None``) or the rows where ``mask`` is True.

        Stateless policies only mark those rows' generators to be re-seeded.
        """
        self._rng.forget(mask)

    def to_d3rlpy(self) -> Any:
        """The live d3rlpy algorithm behind this policy (for fine-tuning).

        Raises:
            NotImplementedError: the backend is not d3rlpy.
        """
        raise NotImplementedError(f"{self.algorithm} policies have no d3rlpy algorithm")

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.policy_id or self.algorithm!s}, "
                f"obs={self.observation_shape}, action={self.config['action_space']['type']})")

"""The :class:`Policy` every backend returns: batch-first numpy in, numpy out."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import numpy as np

from .errors import SpaceMismatchError

__all__ = ["Policy"]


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
    """

    stateful: bool = False

    def __init__(self, config: dict[str, Any], policy_id: str | None = None,
                 files: dict[str, str] | None = None):
        self.config = config
        self.policy_id = policy_id
        self.files = dict(files or {})
        self.observation_shape: tuple[int, ...] = tuple(config["observation_shape"])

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

    def act(self, obs: Any, *, rewards: Any = None, deterministic: bool = True) -> np.ndarray:
        """Actions for a batch of observations.

        Args:
            obs: ``(B, *observation_shape)`` array.
            rewards: ``(B,)`` reward each row received on arriving at ``obs`` (0 right after a
                reset); used by return-conditioned policies (DT), ignored by the others.
            deterministic: greedy/mean action (True) or a sample from the policy (False).

        Returns:
            ``(B, action_dim)`` float32 for Box actions, ``(B,)`` int64 for Discrete ones.

        Raises:
            SpaceMismatchError: ``obs`` is not a batch of the policy's observation shape.
        """
        arr = self._check_batch(obs)
        if rewards is not None:
            rewards = np.asarray(rewards, dtype=np.float64).reshape(-1)
            if rewards.shape[0] != arr.shape[0]:
                raise SpaceMismatchError((arr.shape[0],), rewards.shape,
                                         "rewards must have one entry per observation row")
        return self._act(arr, rewards, deterministic)

    @abstractmethod
    def _act(self, obs: np.ndarray, rewards: np.ndarray | None, deterministic: bool) -> np.ndarray:
        """Backend-specific action computation on a validated batch."""

    def reset(self, mask: Any = None) -> None:  # noqa: B027 - stateless default is a no-op
        """Start new episodes: all rows (``mask=None``) or the rows where ``mask`` is True.

        Stateless policies ignore it.
        """

    def to_d3rlpy(self) -> Any:
        """The live d3rlpy algorithm behind this policy (for fine-tuning).

        Raises:
            NotImplementedError: the backend is not d3rlpy.
        """
        raise NotImplementedError(f"{self.algorithm} policies have no d3rlpy algorithm")

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.policy_id or self.algorithm!s}, "
                f"obs={self.observation_shape}, action={self.config['action_space']['type']})")

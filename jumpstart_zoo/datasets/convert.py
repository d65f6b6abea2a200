"""Minari episodes → d3rlpy ``MDPDataset``, and BCP's top-percentile trajectory filter."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..preprocessing import Identity, Recipe

__all__ = ["ConvertedDataset", "to_mdp_dataset", "top_percentile_episodes", "action_space_doc"]


@dataclass
class ConvertedDataset:
    """A d3rlpy dataset with what training records about it.

    Attributes:
        mdp: the ``d3rlpy.dataset.MDPDataset`` (an :class:`ArrayReplayBuffer`: same batches, vectorized).
        episode_indices: which Minari episodes it holds (after any filter).
        episode_returns: ``(n_kept,)`` undiscounted returns of those episodes.
        action_space: the action-space document (``{"type": "box", ...}`` / ``{"type": "discrete", "n"}``).
        recipe: the preprocessing recipe the observations went through.
    """

    mdp: Any
    episode_indices: list[int]
    episode_returns: np.ndarray
    action_space: dict[str, Any]
    recipe: Recipe


def action_space_doc(space: Any) -> dict[str, Any]:
    """JSON document of a Gymnasium Box or Discrete action space.

    Raises:
        ValueError: any other space type.
    """
    import gymnasium as gym

    if isinstance(space, gym.spaces.Discrete):
        return {"type": "discrete", "n": int(space.n)}
    if isinstance(space, gym.spaces.Box):
        return {"type": "box", "shape": [int(d) for d in space.shape],
                "low": np.asarray(space.low, dtype=np.float64).reshape(-1).tolist(),
                "high": np.asarray(space.high, dtype=np.float64).reshape(-1).tolist()}
    raise ValueError(f"unsupported action space {space!r}: only Box and Discrete")


def top_percentile_episodes(returns: np.ndarray, percentile: float) -> list[int]:
    """Indices of episodes whose return is at or above the ``percentile``-th percentile.

    BCP trains BC on these. ``percentile=0`` keeps every episode; at least one episode (the
    best) is always kept.

    Raises:
        ValueError: ``percentile`` outside [0, 100).
    """
    if not 0.0 <= percentile < 100.0:
        raise ValueError(f"train_percentile must be in [0, 100), got {percentile}")
    returns = np.asarray(returns, dtype=np.float64)
    threshold = np.percentile(returns, percentile)
    kept = np.flatnonzero(returns >= threshold)
    return kept.tolist() if kept.size else [int(np.argmax(returns))]


def to_mdp_dataset(dataset: Any, episode_indices: Sequence[int] | None = None,
                   recipe: Recipe | None = None) -> ConvertedDataset:
    """Convert a Minari dataset to a d3rlpy ``MDPDataset`` through a preprocessing recipe.

    Each Minari episode has ``T + 1`` observations and ``T`` actions; the recipe turns the
    ``T + 1`` raw observations into policy inputs (the same code the evaluation harness runs on
    live observations) and d3rlpy takes the first ``T``. An episode's last step is a terminal
    (``terminations``) or a timeout (``truncations``); an episode cut with neither is marked as
    a timeout.

    Args:
        dataset: a ``minari.MinariDataset``.
        episode_indices: keep only these episodes (default: all).
        recipe: the preprocessing recipe (default: identity for Box observations).
    """
    from d3rlpy.constants import ActionSpace

    from jumpstart_zoo.datasets.array_buffer import ArrayReplayBuffer

    recipe = recipe or Identity()
    space = action_space_doc(dataset.action_space)
    discrete = space["type"] == "discrete"
    indices = list(range(dataset.total_episodes)) if episode_indices is None else list(episode_indices)
    obs, act, rew, term, trunc, rets = [], [], [], [], [], []
    for ep in dataset.iterate_episodes(indices):
        n = len(ep.actions)
        obs.append(recipe.episode(ep.observations)[:n])
        act.append(np.asarray(ep.actions).reshape(n, -1) if not discrete
                   else np.asarray(ep.actions).reshape(n, 1))
        rew.append(np.asarray(ep.rewards, dtype=np.float32).reshape(n, 1))
        t = np.asarray(ep.terminations, dtype=bool).copy()
        tr = np.asarray(ep.truncations, dtype=bool).copy()
        if not (t[-1] or tr[-1]):
            tr[-1] = True
        term.append(t.astype(np.float32))
        trunc.append(tr.astype(np.float32))
        rets.append(float(np.sum(ep.rewards)))
    observations = np.concatenate(obs)
    if observations.dtype != np.uint8:
        observations = observations.astype(np.float32)
    mdp = ArrayReplayBuffer(
        observations=observations,
        actions=np.concatenate(act).astype(np.int64 if discrete else np.float32),
        rewards=np.concatenate(rew),
        terminals=np.concatenate(term),
        timeouts=np.concatenate(trunc),
        action_space=ActionSpace.DISCRETE if discrete else ActionSpace.CONTINUOUS,
        action_size=int(space["n"]) if discrete else int(np.prod(space["shape"])),
    )
    return ConvertedDataset(mdp=mdp, episode_indices=indices, episode_returns=np.array(rets),
                            action_space=space, recipe=recipe)

"""The vectorized episode runner: ``num_envs`` envs stepped together with one batched ``act``.

Episode ``i`` (numbered in the order episodes start) is reset with seed ``seed + i``. Two
selection rules decide which episodes make the result:

- ``seeded-fixed`` (default): exactly episodes ``0..episodes-1`` run, each to its end: a slot
  that finishes takes the next unassigned one, so short episodes are never over-counted;
- ``first-to-finish`` (the study's ``evaluate_qlearning_vectorized``): every slot restarts as
  soon as its episode ends, the result is the first ``episodes`` episodes to finish (episodes
  finishing in the same batched step in slot order), and the episodes still running then are
  discarded (:attr:`RunStats.discarded`). Short episodes are over-represented.

Stateful policies are reset per slot when its episode ends. The
policy always sees a full batch of ``num_envs`` rows (finished slots repeat their last input and
their actions are discarded), so a row keeps its identity for stateful policies. With
``row_seeds=True`` it is also told each row's episode seed (-1 for a finished slot), so a
stochastic policy can sample every episode from its own generator: an episode's actions then
depend on its seed, not on ``num_envs`` or on which slot ran it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any
from typing import Protocol as TypingProtocol

import numpy as np

from jumpstart_zoo.preprocessing import Recipe

__all__ = ["StepSink", "Episode", "RunStats", "run_episodes"]


class StepSink(TypingProtocol):
    """Receives every step (the MCAP logger implements it), one call per batched env step."""

    def steps(self, *, env_indices: list[int], episodes: list[int], ts: list[int],
              observations: np.ndarray, actions: np.ndarray, rewards: list[float],
              terminated: list[bool], truncated: list[bool]) -> None:
        """The steps of one batched iteration.

        Row ``j`` is env ``env_indices[j]``; ``observations[j]`` is the policy input that chose
        ``actions[j]``; the rest is what the env returned.
        """

    def episode_end(self, *, env_index: int, episode: int, seed: int, episode_return: float,
                    length: int, terminated: bool) -> None:
        """An episode boundary."""


@dataclass
class Episode:
    """One finished episode.

    Attributes:
        index: episode number in the protocol (0-based).
        seed: the reset seed.
        episode_return: undiscounted return (float64 sum in step order).
        length: steps.
        terminated: ended by termination (False: truncated by the time limit).
        env_index: the env slot that ran it.
    """

    index: int
    seed: int
    episode_return: float
    length: int
    terminated: bool
    env_index: int = 0


@dataclass
class RunStats:
    """Totals of a run: wall time (s), env steps, steps per second.

    Attributes:
        episodes: the result's episodes: by index (``seeded-fixed``) or in the order they
            finished (``first-to-finish``).
        discarded: ``first-to-finish`` only: indices of the episodes still running when the
            result was complete (their steps ran, but they are not part of the result).
    """

    wall_time_s: float = 0.0
    env_steps: int = 0
    episodes: list[Episode] = field(default_factory=list)
    discarded: list[int] = field(default_factory=list)

    @property
    def steps_per_s(self) -> float:
        """Env steps per wall-clock second."""
        return self.env_steps / self.wall_time_s if self.wall_time_s > 0 else 0.0


def run_episodes(
    act: Callable[..., np.ndarray],
    reset: Callable[[np.ndarray | None], None],
    make_env: Callable[[], Any],
    recipe: Recipe,
    *,
    episodes: int,
    seed: int,
    num_envs: int,
    sink: StepSink | None = None,
    on_episode: Callable[[Episode], None] | None = None,
    row_seeds: bool = False,
    selection: str = "seeded-fixed",
) -> RunStats:
    """Run ``episodes`` episodes, episode ``i`` reset with ``seed + i``.

    Args:
        act: ``act(obs_batch, rewards) -> actions`` on a ``(num_envs, *shape)`` batch, or
            ``act(obs_batch, rewards, seeds)`` with ``row_seeds``.
        reset: ``reset(mask)`` starts new episodes for the rows where mask is True (None: all).
        make_env: builds one env.
        recipe: the policy's preprocessing recipe (applied to every raw observation).
        episodes: how many episodes.
        seed: base seed.
        num_envs: envs stepped together (at most ``episodes`` under ``seeded-fixed``; all of
            them under ``first-to-finish``).
        sink: receives every step and episode boundary.
        on_episode: called when an episode finishes (progress bars).
        row_seeds: pass ``act`` a third argument, ``seeds``: ``(num_envs,)`` int64, the reset
            seed of each row's episode (``seed + i``), -1 for a finished slot.
        selection: ``"seeded-fixed"`` or ``"first-to-finish"`` (see the module docstring).

    Returns:
        Stats with the result's episodes (sorted by index under ``seeded-fixed``, in finishing
        order under ``first-to-finish``) and, for ``first-to-finish``, the discarded ones.
    """
    if selection not in ("seeded-fixed", "first-to-finish"):
        raise ValueError(f"selection {selection!r} is not 'seeded-fixed' or 'first-to-finish'")
    fixed = selection == "seeded-fixed"
    n = max(1, min(num_envs, episodes)) if fixed else max(1, num_envs)
    envs = [make_env() for _ in range(n)]
    online = recipe.online(n)
    stats = RunStats()
    t0 = time.perf_counter()
    try:
        reset(None)
        next_episode = 0
        slot_episode = [-1] * n
        inputs: list[np.ndarray | None] = [None] * n
        rewards = np.zeros(n)
        returns = [0.0] * n
        lengths = [0] * n
        seeds = np.full(n, -1, dtype=np.int64)
        for i in range(n):
            raw, _ = envs[i].reset(seed=seed + next_episode)
            slot_episode[i] = next_episode
            seeds[i] = seed + next_episode
            inputs[i] = online.reset(i, raw)
            next_episode += 1
        active = [True] * n
        complete = False
        while any(active) and not complete:
            batch = np.stack(inputs)  # type: ignore[arg-type]
            actions = act(batch, rewards, seeds.copy()) if row_seeds else act(batch, rewards)
            done_mask = np.zeros(n, dtype=bool)
            log_env: list[int] = []  # what the sink gets: env, episode, t, r, term, trunc
            log_ep: list[int] = []
            log_t: list[int] = []
            log_r: list[float] = []
            log_term: list[bool] = []
            log_trunc: list[bool] = []
            finished: list[Episode] = []
            for i in range(n):
                if not active[i] or complete:
                    continue
                a = actions[i]
                raw, r, terminated, truncated, _ = envs[i].step(a)
                r = float(r)
                if sink is not None:
                    log_env.append(i)
                    log_ep.append(slot_episode[i])
                    log_t.append(lengths[i])
                    log_r.append(r)
                    log_term.append(bool(terminated))
                    log_trunc.append(bool(truncated))
                returns[i] += r
                lengths[i] += 1
                rewards[i] = r
                stats.env_steps += 1
                if terminated or truncated:
                    ep = Episode(index=slot_episode[i], seed=seed + slot_episode[i],
                                 episode_return=returns[i], length=lengths[i],
                                 terminated=bool(terminated), env_index=i)
                    stats.episodes.append(ep)
                    finished.append(ep)
                    if on_episode is not None:
                        on_episode(ep)
                    done_mask[i] = True
                    returns[i], lengths[i], rewards[i] = 0.0, 0, 0.0
                    if not fixed and len(stats.episodes) == episodes:
                        complete = True  # the rest of this step's slots do not step
                        active[i] = False
                        seeds[i] = -1
                    elif not fixed or next_episode < episodes:
                        raw, _ = envs[i].reset(seed=seed + next_episode)
                        slot_episode[i] = next_episode
                        seeds[i] = seed + next_episode
                        inputs[i] = online.reset(i, raw)
                        next_episode += 1
                    else:
                        active[i] = False
                        seeds[i] = -1
                else:
                    inputs[i] = online.step(i, raw)
            if sink is not None:
                sink.steps(env_indices=log_env, episodes=log_ep, ts=log_t,
                           observations=batch[log_env], actions=np.asarray(actions)[log_env],
                           rewards=log_r, terminated=log_term, truncated=log_trunc)
                for ep in finished:
                    sink.episode_end(env_index=ep.env_index, episode=ep.index, seed=ep.seed,
                                     episode_return=ep.episode_return, length=ep.length,
                                     terminated=ep.terminated)
            if done_mask.any():
                reset(done_mask)
    finally:
        for env in envs:
            env.close()
    stats.wall_time_s = time.perf_counter() - t0
    if fixed:
        stats.episodes.sort(key=lambda e: e.index)
    else:
        stats.discarded = sorted(slot_episode[i] for i in range(n) if active[i])
    return stats

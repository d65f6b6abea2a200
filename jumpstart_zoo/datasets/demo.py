"""The offline demo suite: Minari datasets this project generates itself, seeded.

Every dataset is recorded with Minari's ``DataCollector`` on a real Gymnasium env and written
with ``create_dataset`` and full metadata (env spec, eval env spec, reference scores, algorithm
name, code permalink, requirements, author), in the ``jumpstart-demo`` namespace so it is never
mistaken for the study's data. The catalog lists them as collection ``Demo``.

- ``demo-invertedpendulum-expert``: InvertedPendulum-v5, a hand-tuned linear stabilizing
  controller with small Gaussian action noise;
- ``demo-invertedpendulum-medium``: the same controller with large noise and 25% random actions;
- ``demo-cartpole-scripted``: CartPole-v1, a linear bang-bang controller with 5% random actions
  (discrete actions, for the discrete algorithm variants);
- ``demo-atari-breakout``: raw ``ALE/Breakout-v5`` frames with ``repeat_action_probability=0``
  (as Minari's Atari datasets were recorded), a stochastic ball-tracking player;
- ``demo-atari-freeway``: raw ``ALE/Freeway-v5`` frames (``repeat_action_probability=0``,
  600-step episodes, the ``demo-atari`` protocol's limit), a player that walks the chicken up
  and waits when the cars it reads from the frame would hit it, 10% random actions (mean
  return 8.6 over the 5 seed-0 episodes; holding UP scores 7 in 600 steps, random play 0).
  The discrete demo's data.

Same arguments and seed → same content hash (:func:`~jumpstart_zoo.datasets.minari_io.content_sha256`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import catalog
from ..env_packages import drop_maze_model_file, register_env_packages
from ..errors import DatasetNotFound
from ..versions import code_commit, package_version
from .minari_io import content_sha256, minari_home

__all__ = ["DemoSpec", "DEMO_SPECS", "generate", "generate_all"]

Controller = Callable[[np.ndarray, np.random.Generator], Any]


def _pendulum(noise: float, random_prob: float) -> Controller:
    def act(obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        x, theta, xdot, thetadot = obs
        if rng.random() < random_prob:
            return rng.uniform(-3.0, 3.0, size=1).astype(np.float32)
        a = 1.0 * x + 10.0 * theta + 0.5 * xdot + 2.0 * thetadot + rng.normal(0.0, noise)
        return np.clip(np.array([a], dtype=np.float32), -3.0, 3.0)

    return act


def _cartpole(random_prob: float) -> Controller:
    def act(obs: np.ndarray, rng: np.random.Generator) -> int:
        if rng.random() < random_prob:
            return int(rng.integers(2))
        x, xdot, theta, thetadot = obs
        return int(theta + 0.5 * thetadot + 0.05 * x + 0.1 * xdot > 0)

    return act


def _breakout(random_prob: float) -> Controller:
    """Track the ball with the paddle from the raw RGB frame; FIRE when no ball is in play."""
    paddle_rgb = np.array([200, 72, 72], dtype=np.uint8)

    def act(obs: np.ndarray, rng: np.random.Generator) -> int:
        if rng.random() < random_prob:
            return int(rng.integers(4))
        paddle = np.flatnonzero((obs[189:193] == paddle_rgb).all(axis=-1).any(axis=0))
        ball = np.flatnonzero((obs[93:189] == paddle_rgb).all(axis=-1).any(axis=0))
        if ball.size == 0 or paddle.size == 0:
            return 1  # FIRE: serve
        offset = ball.mean() - paddle.mean()
        return 0 if abs(offset) < 4 else (2 if offset > 0 else 3)

    return act


#: Freeway's frame layout (raw 210×160 RGB, default mode): the top row of each of the 10 lanes'
#: 8-pixel-high cars, each lane's car speed in pixels per agent step (+ = rightward; measured
#: from the frames, fixed in this mode), the road's colour and the chickens' colour.
_FREEWAY_LANES = tuple(28 + 16 * i for i in range(10))
_FREEWAY_SPEED = (-0.8, -1.0, -4 / 3, -2.0, -4.0, 4.0, 2.0, 4 / 3, 1.0, 0.8)
_FREEWAY_ROAD = np.array([142, 142, 142], dtype=np.uint8)
_FREEWAY_CHICKEN = np.array([252, 252, 84], dtype=np.uint8)


def _freeway(random_prob: float, horizon: int = 6, margin: int = 2) -> Controller:
    """UP (1) when ``horizon`` steps of UP hit no car, else NOOP (0) if standing still is safe.

    The left chicken (columns 44–49, 8 rows; UP moves it 4 rows) is found by its colour, the
    dashed median (rows 102 and 104) that shares it ignored; cars are the pixels neither road-
    nor chicken-coloured in each lane, extrapolated at the lane's speed, a hit when a car comes
    within ``margin`` pixels of the chicken's columns while it overlaps the lane. Scores 10 in
    600 steps without random actions (holding UP: 7; random play: 0).
    """

    def cars(obs: np.ndarray) -> list[tuple[int, int] | None]:
        out: list[tuple[int, int] | None] = []
        for y0 in _FREEWAY_LANES:
            band = obs[y0 + 1:y0 + 7]
            cols = np.flatnonzero(((band != _FREEWAY_ROAD).any(-1)
                                   & (band != _FREEWAY_CHICKEN).any(-1)).any(0))
            cols = cols[cols >= 8]  # the black left border
            out.append((int(cols.min()), int(cols.max())) if cols.size else None)
        return out

    def hit(lanes: list[tuple[int, int] | None], top: int, k: int) -> bool:
        for (y0, v, car) in zip(_FREEWAY_LANES, _FREEWAY_SPEED, lanes, strict=True):
            if car is not None and y0 - 7 <= top <= y0 + 7:
                if car[1] + v * k >= 44 - margin and car[0] + v * k <= 49 + margin:
                    return True
        return False

    def act(obs: np.ndarray, rng: np.random.Generator) -> int:
        if rng.random() < random_prob:
            return int(rng.integers(3))
        rows = np.flatnonzero((obs[20:196, 44:50] == _FREEWAY_CHICKEN).all(-1).any(axis=1)) + 20
        rows = rows[(rows < 102) | (rows > 104)]
        if rows.size == 0:
            return 1
        top, lanes = int(rows.min()), cars(obs)
        if not any(hit(lanes, top - 4 * k, k) for k in range(1, horizon + 1)):
            return 1
        return 0 if not any(hit(lanes, top, k) for k in (1, 2)) else 1

    return act


def _pointmaze() -> Controller:
    from .maze_planner import WaypointController

    umaze = [[1, 1, 1, 1, 1], [1, 0, 0, 0, 1], [1, 1, 1, 0, 1], [1, 0, 0, 0, 1], [1, 1, 1, 1, 1]]
    return WaypointController(umaze, scaling=1.0, noise=0.1)


@dataclass(frozen=True)
class DemoSpec:
    """How one demo dataset is generated.

    Attributes:
        dataset: catalog short name.
        env_id: Gymnasium env id.
        controller: ``(obs, rng) -> action``.
        algorithm_name: recorded in Minari metadata.
        n_episodes: default episode count.
        description: recorded in Minari metadata.
        env_kwargs: extra ``gym.make`` arguments (recorded in the env spec).
    """

    dataset: str
    env_id: str
    controller: Controller
    algorithm_name: str
    n_episodes: int
    description: str
    env_kwargs: tuple[tuple[str, Any], ...] = ()


DEMO_SPECS: dict[str, DemoSpec] = {
    s.dataset: s
    for s in (
        DemoSpec("demo-invertedpendulum-expert", "InvertedPendulum-v5", _pendulum(0.05, 0.0),
                 "scripted-linear-controller", 20,
                 "InvertedPendulum-v5 balanced by a linear state-feedback controller "
                 "(gains 1, 10, 0.5, 2 on x, theta, xdot, thetadot), Gaussian noise 0.05."),
        DemoSpec("demo-invertedpendulum-medium", "InvertedPendulum-v5", _pendulum(1.0, 0.25),
                 "scripted-linear-controller-noisy", 20,
                 "The expert controller with noise 1.0 and 25% uniformly random actions."),
        DemoSpec("demo-cartpole-scripted", "CartPole-v1", _cartpole(0.05),
                 "scripted-bang-bang-controller", 20,
                 "CartPole-v1 driven by the sign of a linear function of the state, 5% random "
                 "actions."),
        DemoSpec("demo-pointmaze-umaze", "PointMaze_UMaze-v3", _pointmaze(),
                 "QIteration-waypoint-PD", 30,
                 "PointMaze U-maze (sparse reward), a continuing task: a Q-iteration waypoint "
                 "planner over the maze grid drives a PD controller to goals sampled at each "
                 "reset; 300-step episodes.",
                 env_kwargs=(("continuing_task", True), ("reset_target", False),
                             ("max_episode_steps", 300))),
        DemoSpec("demo-pointmaze-umaze-dense", "PointMaze_UMazeDense-v3", _pointmaze(),
                 "QIteration-waypoint-PD", 30,
                 "As demo-pointmaze-umaze with the dense reward exp(-distance to goal).",
                 env_kwargs=(("continuing_task", True), ("reset_target", False),
                             ("max_episode_steps", 300))),
        DemoSpec("demo-atari-breakout", "ALE/Breakout-v5", _breakout(0.2),
                 "scripted-ball-tracking-player", 3,
                 "Raw ALE/Breakout-v5 RGB frames (repeat_action_probability=0, as Minari's Atari "
                 "datasets were recorded); a stochastic player that tracks the ball from the "
                 "frame, 20% random actions.",
                 env_kwargs=(("repeat_action_probability", 0.0), ("max_episode_steps", 27000))),
        DemoSpec("demo-atari-freeway", "ALE/Freeway-v5", _freeway(0.1),
                 "scripted-car-avoiding-player", 5,
                 "Raw ALE/Freeway-v5 RGB frames (repeat_action_probability=0, as Minari's Atari "
                 "datasets were recorded), 600-step episodes; a player that moves the chicken up "
                 "unless the cars it reads from the frame (extrapolated at each lane's speed) "
                 "would hit it, then waits; 10% random actions.",
                 env_kwargs=(("repeat_action_probability", 0.0), ("max_episode_steps", 600))),
    )
}


def _requirements() -> list[str]:
    out = []
    for pkg in ("gymnasium", "mujoco", "minari"):
        v = package_version(pkg)
        if v:
            out.append(f"{pkg}=={v}")
    return out


def _spec_of(env: Any) -> Any:
    """A freshly made env's spec; the env's maze model file (if any) deleted, the env closed."""
    drop_maze_model_file(env)
    env.close()
    return env.spec


def generate(name: str, *, n_episodes: int | None = None, seed: int = 0,
             max_episode_steps: int | None = None, overwrite: bool = False) -> Any:
    """Generate one demo dataset (or open it if it already exists with the same content).

    Args:
        name: a ``Demo`` catalog short name (see :data:`DEMO_SPECS`).
        n_episodes: episodes to record (default: the spec's).
        seed: episode ``i`` resets with ``seed + i``; actions draw from ``default_rng(seed)``.
        max_episode_steps: override the env's time limit (tiny test datasets); recorded in the
            dataset's env spec.
        overwrite: replace an existing dataset of that id.

    Returns:
        The ``minari.MinariDataset``.

    Raises:
        DatasetNotFound: ``name`` is not a demo dataset.
    """
    import gymnasium as gym
    import minari
    from minari import DataCollector

    if name not in DEMO_SPECS:
        raise DatasetNotFound(name, list(DEMO_SPECS))
    spec = DEMO_SPECS[name]
    entry = catalog.get(name)
    episodes = spec.n_episodes if n_episodes is None else int(n_episodes)
    if episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {episodes}")
    with minari_home():
        if entry.minari_id in minari.list_local_datasets():
            if not overwrite:
                return minari.load_dataset(entry.minari_id)
            minari.delete_dataset(entry.minari_id)
        register_env_packages()
        kwargs = dict(spec.env_kwargs)
        if max_episode_steps is not None:
            kwargs["max_episode_steps"] = int(max_episode_steps)
        # Minari 0.5.4 JPEG-encodes image observations by default (lossy): stored frames would
        # then differ from the frames the live env produces. Record them losslessly.
        made = gym.make(spec.env_id, **kwargs)
        drop_maze_model_file(made)
        env = DataCollector(made, record_infos=False, jpeg_encoding=False)
        rng = np.random.default_rng(seed)
        try:
            for ep in range(episodes):
                obs, _ = env.reset(seed=seed + ep)
                done = False
                while not done:
                    obs, _, terminated, truncated, _ = env.step(spec.controller(obs, rng))
                    done = terminated or truncated
            # Pendulum and CartPole pay 1 per step, so the best possible return is the time
            # limit: an exact ref_max_score. The others have no such bound: Minari then stores
            # no reference scores (it needs a max to store a min).
            # ref_min_score is left to Minari's seeded random-policy estimate.
            per_step_one = spec.env_id in ("InvertedPendulum-v5", "CartPole-v1")
            limit = env.spec.max_episode_steps if env.spec and per_step_one else None
            dataset = env.create_dataset(
                dataset_id=entry.minari_id,
                eval_env=_spec_of(gym.make(spec.env_id, **kwargs)),
                algorithm_name=spec.algorithm_name,
                author="JumpStart Zoo",
                author_email="maintainers@jumpstart-zoo.invalid",
                code_permalink=f"jumpstart-zoo:jumpstart_zoo/datasets/demo.py@{code_commit() or 'unknown'}",
                ref_max_score=float(limit) if limit else None,
                ref_min_score=None,
                num_episodes_average_score=100,
                description=f"{spec.description} Seed {seed}, {episodes} episodes.",
                requirements=_requirements(),
            )
        finally:
            env.close()
    return dataset


def generate_all(*, seed: int = 0, n_episodes: int | None = None) -> dict[str, str]:
    """Generate every demo dataset; returns ``{name: content sha256}``."""
    return {name: content_sha256(generate(name, seed=seed, n_episodes=n_episodes))
            for name in DEMO_SPECS}

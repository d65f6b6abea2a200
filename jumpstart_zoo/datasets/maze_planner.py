"""The waypoint expert for PointMaze, as Minari generated ``D4RL/pointmaze/*``.

Q-value iteration over the maze grid (reward −1 per move, 0 at the goal cell) gives every free
cell its value; the ball is steered by a PD controller toward the centre of the best
neighbouring cell, or toward the goal itself once in the goal's cell.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

__all__ = ["WaypointController"]

_MOVES = ((1, 0), (-1, 0), (0, 1), (0, -1))


class WaypointController:
    """Q-iteration waypoints + PD control on a maze map (1 = wall, 0 = free).

    Args:
        maze_map: rows of 0/1 (Gymnasium-Robotics' ``maze_map``; goal/reset markers count as free).
        scaling: the env's ``maze_size_scaling`` (metres per cell).
        kp: proportional gain on the position error; kd: derivative gain on the velocity.
        noise: std of Gaussian action noise.
    """

    def __init__(self, maze_map: list[list[Any]], scaling: float = 1.0, kp: float = 10.0,
                 kd: float = 1.0, noise: float = 0.1):
        self.walls = np.array([[1 if v == 1 else 0 for v in row] for row in maze_map])
        self.scaling = scaling
        self.kp, self.kd, self.noise = kp, kd, noise
        rows, cols = self.walls.shape
        self._x_center = cols * scaling / 2
        self._y_center = rows * scaling / 2

    def cell(self, xy: np.ndarray) -> tuple[int, int]:
        """Grid cell ``(row, col)`` of a position."""
        return (int(np.floor((self._y_center - xy[1]) / self.scaling)),
                int(np.floor((xy[0] + self._x_center) / self.scaling)))

    def center(self, rc: tuple[int, int]) -> np.ndarray:
        """Position of a cell's centre."""
        return np.array([(rc[1] + 0.5) * self.scaling - self._x_center,
                         self._y_center - (rc[0] + 0.5) * self.scaling])

    def _free_neighbours(self, rc: tuple[int, int]) -> list[tuple[int, int]]:
        return [(rc[0] + dr, rc[1] + dc) for dr, dc in _MOVES if self.walls[rc[0] + dr, rc[1] + dc] == 0]

    @functools.lru_cache(maxsize=64)  # noqa: B019 - one controller per dataset, few goal cells
    def values(self, goal: tuple[int, int]) -> np.ndarray:
        """Q-iteration to convergence: value of every cell for reaching ``goal``."""
        v = np.where(self.walls == 1, -np.inf, -1e9)
        v[goal] = 0.0
        for _ in range(self.walls.size):
            new = v.copy()
            for r, c in zip(*np.nonzero(self.walls == 0), strict=True):
                if (r, c) != goal:
                    new[r, c] = max(v[n] for n in self._free_neighbours((r, c))) - 1.0
            if np.array_equal(new, v):
                break
            v = new
        return v

    def __call__(self, obs: dict[str, np.ndarray], rng: np.random.Generator) -> np.ndarray:
        """Force ``(2,)`` in [-1, 1] for a PointMaze dict observation."""
        pos, vel = obs["observation"][:2], obs["observation"][2:4]
        goal_xy = obs["desired_goal"]
        goal, here = self.cell(goal_xy), self.cell(pos)
        target = goal_xy
        if here != goal:
            v = self.values(goal)
            step = max(self._free_neighbours(here), key=lambda n: v[n])
            target = goal_xy if step == goal else self.center(step)
        action = self.kp * (target - pos) - self.kd * vel + rng.normal(0.0, self.noise, 2)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

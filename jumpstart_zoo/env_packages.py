"""Registering the env families the study's datasets use with Gymnasium, in one place."""

from __future__ import annotations

__all__ = ["register_env_packages"]


def register_env_packages() -> None:
    """Register ALE (Atari) and Gymnasium-Robotics (AntMaze, PointMaze, Adroit, Kitchen) envs.

    Idempotent; both packages are pinned dependencies.
    """
    import gymnasium as gym

    for module in ("ale_py", "gymnasium_robotics"):
        try:
            gym.register_envs(__import__(module))
        except ImportError:  # pragma: no cover - both are pinned dependencies
            pass

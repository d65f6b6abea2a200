"""Registering the env families the study's datasets use with Gymnasium, in one place.

Importing them prints third-party banners on stderr (gym's "unmaintained" notice when d3rlpy
imports ``gym``, Gymnasium-Robotics' release notice, ALE's version banner each time an Atari env
is made). :func:`quiet_banners` imports those modules once with the banners dropped, so a
command's stderr holds only what the command itself says. What the Adroit notice warns about —
rewards that changed between library versions — is recorded per evaluation instead, by
comparing the dataset's recorded requirements with the installed packages.
"""

from __future__ import annotations

import contextlib
import io

__all__ = ["register_env_packages", "quiet_banners", "drop_maze_model_file"]

_QUIETED = False


def quiet_banners() -> None:
    """Import ``gym``, ``gymnasium_robotics`` and ``ale_py`` with their banners dropped (idempotent)."""
    global _QUIETED
    if _QUIETED:
        return
    _QUIETED = True
    with contextlib.redirect_stderr(io.StringIO()):
        for module in ("gym", "gymnasium_robotics"):
            with contextlib.suppress(ImportError):
                __import__(module)
    with contextlib.suppress(ImportError, AttributeError):
        import ale_py

        ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)


def register_env_packages() -> None:
    """Register ALE (Atari) and Gymnasium-Robotics (AntMaze, PointMaze, Adroit, Kitchen) envs.

    Idempotent; both packages are pinned dependencies.
    """
    import gymnasium as gym

    quiet_banners()
    for module in ("ale_py", "gymnasium_robotics"):
        try:
            gym.register_envs(__import__(module))
        except ImportError:  # pragma: no cover - both are pinned dependencies
            pass


def drop_maze_model_file(env: object) -> None:
    """Delete the MJCF file a gymnasium-robotics maze env left in the temp folder.

    Its maze envs (1.3.1) write their model to ``<temp dir>/ant_maze<time>.xml`` and never
    delete it (every PointMaze or AntMaze env made leaves one); MuJoCo has loaded the model from
    it by the time ``gym.make`` returns, and nothing reads it again. Other envs: nothing happens.
    """
    import os
    import tempfile

    path = getattr(getattr(env, "unwrapped", None), "tmp_xml_file_path", None)
    if (isinstance(path, str) and os.path.dirname(path) == tempfile.gettempdir()
            and os.path.basename(path).startswith("ant_maze") and path.endswith(".xml")):
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass

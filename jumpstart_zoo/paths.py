"""Home folders, read from the environment on every call (tests point them at tmp dirs)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["zoo_home", "default_zoo"]


def zoo_home() -> Path:
    """``JUMPSTART_ZOO_HOME``, default ``~/.cache/jumpstart_zoo``."""
    env = os.environ.get("JUMPSTART_ZOO_HOME")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "jumpstart_zoo"


def default_zoo() -> Path:
    """The default local zoo root: ``$JUMPSTART_ZOO_HOME/zoo``."""
    return zoo_home() / "zoo"

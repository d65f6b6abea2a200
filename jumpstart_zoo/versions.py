"""Library versions and code commit recorded in every artifact's provenance."""

from __future__ import annotations

import functools
import importlib.metadata
import subprocess

from ._resources import project_root

__all__ = ["TRACKED_PACKAGES", "library_versions", "code_commit", "package_version"]

TRACKED_PACKAGES = ("jumpstart-zoo", "d3rlpy", "torch", "gymnasium", "minari", "mujoco",
                    "ale-py", "gymnasium-robotics", "numpy", "safetensors")


def package_version(name: str) -> str | None:
    """Installed version of a distribution, or None if it is not installed."""
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


@functools.lru_cache(maxsize=1)
def library_versions() -> dict[str, str | None]:
    """``{distribution name: version}`` for :data:`TRACKED_PACKAGES` (None if absent)."""
    return {name: package_version(name) for name in TRACKED_PACKAGES}


@functools.lru_cache(maxsize=1)
def code_commit() -> str | None:
    """The git commit of this checkout (suffixed ``-dirty`` when modified), or None."""
    root = project_root()
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return rev + ("-dirty" if dirty else "")

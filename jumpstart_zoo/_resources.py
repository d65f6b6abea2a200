"""Where the project's data of record (``manifests/``) and templates (``model_cards/``) live.

The project is installed editable (``pip install -e .``, what the README's commands do), so
these folders sit beside the package. ``JUMPSTART_ZOO_MANIFESTS`` overrides the manifests
folder, e.g. for a deployment that ships them elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["project_root", "manifests_dir", "model_cards_dir"]


def project_root() -> Path:
    """The checkout root: the folder holding ``jumpstart_zoo/`` and ``manifests/``."""
    return Path(__file__).resolve().parents[1]


def manifests_dir() -> Path:
    """The folder of data files of record (dataset catalog, search spaces, protocols)."""
    override = os.environ.get("JUMPSTART_ZOO_MANIFESTS")
    return Path(override) if override else project_root() / "manifests"


def model_cards_dir() -> Path:
    """The folder of Jinja model-card templates."""
    return project_root() / "model_cards"

"""Rollout previews attached to published policies (``preview.mp4``, optional, hashed).

Rendering needs an environment and a policy rollout, which is the evaluation harness's job: it
registers a renderer under the entry point group :data:`PREVIEWS_GROUP`, so this package never
imports it. :func:`render_run_preview` rebuilds the policy from a run directory's own files (the
weights that get published) and asks the renderer for a few seconds of the protocol's first
episode.
"""

from __future__ import annotations

from collections.abc import Callable
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from ..errors import DependencyNotInstalled

__all__ = ["PREVIEWS_GROUP", "find_preview_renderer", "render_run_preview"]

#: Entry-point group of preview renderers: ``fn(policy, out_path, *, dataset, protocol=None)``.
PREVIEWS_GROUP = "jumpstart_zoo.previews"


def find_preview_renderer() -> Callable[..., Path] | None:
    """The first registered preview renderer, or None."""
    for ep in sorted(entry_points(group=PREVIEWS_GROUP), key=lambda e: e.name):
        return ep.load()
    return None


def render_run_preview(run_dir: str | Path, out_path: str | Path, *,
                       protocol: str | None = None) -> Path:
    """Render a preview of the policy in ``run_dir`` to ``out_path`` (an MP4).

    Raises:
        DependencyNotInstalled: no renderer is registered (the evaluation harness).
        ArtifactError: the run's files are malformed.
    """
    from .. import catalog
    from ..artifacts.files import read_run, read_tensors
    from ..backends import get_backend

    renderer = find_preview_renderer()
    if renderer is None:
        raise DependencyNotInstalled("jumpstart-zoo", "rendering a preview (the evaluation "
                                                      f"harness's entry point {PREVIEWS_GROUP})")
    src = Path(run_dir)
    config, provenance = read_run(src)
    tensors = read_tensors((src / "model.safetensors").read_bytes(),
                           (src / "config.json").read_bytes(), str(src / "model.safetensors"))
    backend = get_backend(config["backend"])
    policy: Any = backend.policy(backend.build(config, tensors), config)
    dataset = catalog.get(provenance["dataset"]["name"]).dataset
    return renderer(policy, out_path, dataset=dataset, protocol=protocol)

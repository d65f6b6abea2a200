"""The ``chunked`` backend: ACT (and the other chunked policies) as native torch modules.

``backend_config`` (in config.json) holds everything that rebuilds the module and its
inputs/outputs: the algorithm, the model sizes, ``obs_dim``/``act_dim``, ``chunk_size``,
``action_horizon`` (both as clamped and used), the observation and action normalization modes
and the fitted normalizer. Tensors are the module's ``state_dict`` (for Diffusion Policy: the
EMA weights it acts with, never the online ones).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..backends.base import Backend, Exported
from ..errors import ArtifactError, UnknownAlgorithm
from ..policy import Policy
from .base_models import MODELS, build_model
from .policy import ChunkedPolicy

__all__ = ["ChunkedBackend", "ChunkedTrained"]


@dataclass
class ChunkedTrained:
    """A trained chunked model and its rebuild document.

    Attributes:
        algorithm: ``act`` (or another chunked algorithm).
        module: the model to export (the EMA copy where there is one).
        backend_config: see the module docstring.
        online: the online (optimizer-stepped) model where ``module`` is its EMA; never
            exported (kept for diagnostics and tests).
    """

    algorithm: str
    module: Any
    backend_config: dict[str, Any]
    online: Any = field(default=None, repr=False)


class ChunkedBackend(Backend):
    """Export, rebuild and wrap chunked policies."""

    name = "chunked"

    def export(self, trained: Any, *, algorithm: str, action_space: dict[str, Any],
               inference: dict[str, Any] | None = None) -> Exported:
        """Tensors and rebuild config of a :class:`ChunkedTrained`."""
        if not isinstance(trained, ChunkedTrained) or trained.algorithm != algorithm:
            raise UnknownAlgorithm(algorithm, sorted(MODELS),
                                   reason="not a trained chunked model of algorithm")
        tensors = {k: v.detach().cpu().clone().contiguous()  # a GPU run exports CPU tensors
                   for k, v in trained.module.state_dict().items()}
        bc = trained.backend_config
        return Exported(tensors=tensors, backend_config=bc, observation_shape=[int(bc["obs_dim"])],
                        action_space=action_space, inference=dict(inference or {}))

    def check_shapes(self, config: dict[str, Any], tensors: dict[str, Any]) -> None:
        """Refuse a config whose model's names and shapes differ from ``tensors`` (meta: no memory)."""
        import torch

        from ..backends.shape_check import check_planned_shapes

        try:
            with torch.device("meta"):
                planned = build_model(config.get("backend_config") or {})
        except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as exc:
            raise ArtifactError("config.json", f"invalid chunked backend config: {exc}") from None
        check_planned_shapes({"": planned}, tensors, "config.json")

    def build(self, config: dict[str, Any], tensors: dict[str, Any], *, device: str = "cpu:0") -> Any:
        """The model in eval mode with exactly the stored tensors, on ``device`` (torch device).

        Raises:
            ArtifactError: unknown algorithm, bad sizes, or missing/unexpected tensors.
        """
        import torch

        from ..backends.shape_check import check_planned_shapes

        bc = config.get("backend_config") or {}
        try:
            with torch.device("meta"):
                planned = build_model(bc)
            check_planned_shapes({"": planned}, tensors, "config.json")
            model = build_model(bc)
        except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as exc:
            if isinstance(exc, ArtifactError):
                raise
            raise ArtifactError("config.json", f"invalid chunked backend config: {exc}") from None
        try:
            model.load_state_dict(tensors, strict=True)
        except RuntimeError as exc:
            raise ArtifactError("model.safetensors", f"tensors do not fit the model: {exc}") from None
        return model.to(torch.device(device)).eval()

    def policy(self, module: Any, config: dict[str, Any], *, policy_id: str | None = None,
               files: dict[str, str] | None = None) -> Policy:
        """A :class:`~jumpstart_zoo.chunked.policy.ChunkedPolicy`."""
        return ChunkedPolicy(module, config, policy_id=policy_id, files=files)

"""The backend interface: ``export`` a trained object, ``build`` it back, wrap it as a Policy."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

from ..policy import Policy

__all__ = ["Exported", "Backend"]


@dataclass
class Exported:
    """What a backend extracts from a trained object.

    Attributes:
        tensors: flat ``{"<module>.<param>": torch.Tensor}``, written to model.safetensors.
        backend_config: JSON-able document that rebuilds the (untrained) module.
        observation_shape: shape of one observation.
        action_space: ``{"type": "box", "shape", "low", "high"}`` or ``{"type": "discrete", "n"}``.
        inference: JSON-able inference settings (e.g. DT's target return).
    """

    tensors: dict[str, Any]
    backend_config: dict[str, Any]
    observation_shape: list[int]
    action_space: dict[str, Any]
    inference: dict[str, Any] = field(default_factory=dict)


class Backend(ABC):
    """Turns trained objects into artifacts and artifacts back into policies."""

    name: str

    @abstractmethod
    def export(self, trained: Any, *, algorithm: str, action_space: dict[str, Any],
               inference: dict[str, Any] | None = None) -> Exported:
        """Extract tensors and a rebuild config from a trained object.

        Raises:
            UnknownAlgorithm: ``trained`` is not an instance of ``algorithm`` for this backend.
        """

    @abstractmethod
    def build(self, config: dict[str, Any], tensors: dict[str, Any], *,
              device: str = "cpu:0") -> Any:
        """Rebuild the module from ``config.json`` and load ``tensors`` into it (strictly).

        Raises:
            ArtifactError: the backend config is invalid, or tensors are missing/unexpected.
        """

    def check_shapes(self, config: dict[str, Any], tensors: dict[str, Any]) -> None:
        """Refuse a config whose modules' parameter names and shapes differ from ``tensors``.

        Only ``tensor.shape`` is read, so ``tensors`` may live on torch's ``meta`` device (a
        submission's header, checked before its data is read). Backends build on ``meta``; this
        default builds for real.

        Raises:
            ArtifactError: names the first differences.
        """
        self.build(config, tensors)

    @abstractmethod
    def policy(self, module: Any, config: dict[str, Any], *, policy_id: str | None = None,
               files: dict[str, str] | None = None) -> Policy:
        """Wrap a built module as a :class:`Policy`."""

"""Refuse a config whose networks do not match the stored tensors before allocating them.

A crafted ``config.json`` can ask for networks far larger than its ``model.safetensors`` (a
20,000-wide layer is 3 GB of weights). Each backend first builds its modules on torch's
``meta`` device — shapes only, no memory — and compares every parameter's name and shape with
the tensors it was given; only a config that matches is built for real.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ..errors import ArtifactError

__all__ = ["check_planned_shapes"]


def check_planned_shapes(modules: Mapping[str, Any], tensors: Mapping[str, Any], where: str) -> None:
    """Compare modules built on ``meta`` with the stored tensors, by name and shape.

    Args:
        modules: ``{prefix: torch.nn.Module}`` (prefix ``""``: the tensors are the module's own
            names; else ``"<prefix>.<param>"``); non-modules are skipped.
        tensors: the stored ``{name: tensor}``.
        where: names the config in the error.

    Raises:
        ArtifactError: the first names or shapes that differ.
    """
    import torch

    planned: dict[str, tuple[int, ...]] = {}
    for prefix, module in modules.items():
        if isinstance(module, torch.nn.Module):
            head = f"{prefix}." if prefix else ""
            planned.update({head + k: tuple(v.shape) for k, v in module.state_dict().items()})
    stored = {k: tuple(v.shape) for k, v in tensors.items()
              if any(not p or k.startswith(f"{p}.") for p in modules)}
    if planned != stored:
        diff = sorted(set(planned.items()) ^ set(stored.items()))[:3]
        raise ArtifactError(where, f"the config's networks do not match model.safetensors "
                                   f"(first differences: {diff}); nothing was allocated")

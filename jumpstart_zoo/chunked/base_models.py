"""The chunked algorithms' model table: class, sizes, action scaling, default hyperparameters."""

from __future__ import annotations

from typing import Any

from .act import ACT_DEFAULTS, ACT_DEMO, ACTModel

__all__ = ["MODELS", "build_model", "model_sizes"]

#: algorithm → model class, the study's sizes (``default``), CPU-demo sizes (``small``), the
#: action normalization the model works in, and hyperparameters used when a run gives none.
MODELS: dict[str, dict[str, Any]] = {
    "act": {"cls": ACTModel, "default": ACT_DEFAULTS, "small": ACT_DEMO, "action_mode": "zscore",
            "hyperparameters": {"learning_rate": 1e-4, "kl_weight": 10.0, "chunk_size": 8,
                                "action_horizon": 1, "weight_decay": 1e-4, "grad_clip": 1.0}},
}


def model_sizes(algorithm: str, model: str | dict[str, Any] | None) -> dict[str, Any]:
    """Sizes of ``algorithm``'s model: ``"default"`` (None), ``"small"``, or explicit overrides.

    Raises:
        ValueError: an unknown preset or size name.
    """
    spec = MODELS[algorithm]
    if model is None or model == "default":
        return dict(spec["default"])
    if model == "small":
        return dict(spec["small"])
    if isinstance(model, dict):
        unknown = sorted(set(model) - set(spec["default"]))
        if unknown:
            raise ValueError(f"unknown {algorithm} model size(s) {unknown}; valid: {sorted(spec['default'])}")
        return {**spec["default"], **model}
    raise ValueError(f"model must be 'default', 'small' or a dict of sizes, not {model!r}")


def build_model(bc: dict[str, Any]) -> Any:
    """An untrained model from a backend config (``algorithm``, ``obs_dim``, ``act_dim``,
    ``chunk_size``, ``model``, plus algorithm-specific fields)."""
    spec = MODELS[bc["algorithm"]]
    extra = {k: bc[k] for k in spec.get("model_fields", ())}
    return spec["cls"](int(bc["obs_dim"]), int(bc["act_dim"]), int(bc["chunk_size"]), **bc["model"], **extra)

"""The chunked algorithms' model table: class, sizes, action scaling, default hyperparameters."""

from __future__ import annotations

from typing import Any

from .act import ACT_DEFAULTS, ACT_DEMO, ACTModel
from .diffusion import DIFFUSION_DEFAULTS, DIFFUSION_DEMO, DiffusionModel
from .vqbet import VQBET_DEFAULTS, VQBET_DEMO, VQBeTModel

__all__ = ["MODELS", "build_model", "model_sizes"]

#: algorithm → model class, the study's sizes (``default``), CPU-demo sizes (``small``), the
#: observation and action normalizations the model works in (LeRobot's mappings: ACT mean/std;
#: Diffusion Policy min/max for both), and hyperparameters used when a run gives none.
MODELS: dict[str, dict[str, Any]] = {
    "act": {"cls": ACTModel, "default": ACT_DEFAULTS, "small": ACT_DEMO, "obs_mode": "zscore",
            "action_mode": "zscore",
            "hyperparameters": {"learning_rate": 1e-4, "kl_weight": 10.0, "chunk_size": 8,
                                "action_horizon": 1, "weight_decay": 1e-4, "grad_clip": 1.0}},
    "diffusion": {"cls": DiffusionModel, "default": DIFFUSION_DEFAULTS, "small": DIFFUSION_DEMO,
                  "obs_mode": "minmax", "action_mode": "minmax", "ema": True,
                  "model_fields": ("diffusion_steps", "inference_steps"),
                  "hyperparameters": {"learning_rate": 1e-4, "diffusion_steps": 100,
                                      "inference_steps": 20, "chunk_size": 16, "action_horizon": 4,
                                      "weight_decay": 1e-6, "grad_clip": 1.0}},
    "vqbet": {"cls": VQBeTModel, "default": VQBET_DEFAULTS, "small": VQBET_DEMO,
              "obs_mode": "zscore", "action_mode": "zscore",
              "hyperparameters": {"learning_rate": 1e-3, "offset_learning_rate": 1e-3, "chunk_size": 8,
                                  "action_horizon": 1, "vqvae_step_ratio": 0.25,
                                  "commitment_weight": 0.25, "focal_gamma": 2.0,
                                  "offset_loss_weight": 1.0, "primary_code_weight": 5.0,
                                  "secondary_code_weight": 0.5, "weight_decay": 1e-4,
                                  "grad_clip": 1.0}},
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
    """An untrained model from a backend config.

    Uses ``algorithm``, ``obs_dim``, ``act_dim``, ``chunk_size``, ``model`` and the algorithm's
    ``model_fields``.
    """
    spec = MODELS[bc["algorithm"]]
    extra = {k: bc[k] for k in spec.get("model_fields", ())}
    return spec["cls"](int(bc["obs_dim"]), int(bc["act_dim"]), int(bc["chunk_size"]), **bc["model"], **extra)

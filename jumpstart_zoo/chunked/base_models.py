"""The chunked algorithms' model table, and their model-size presets read from the study files.

Sizes are data: ``manifests/study/<algorithm>.json`` → ``models`` holds the presets (``study``:
the study's sizes, the default; ``lerobot``: LeRobot's defaults, recorded as ``"default"`` by
earlier runs and sweeps, still accepted as an alias; ``small``: the CPU demo's), and
``normalization`` the observation and action scaling each model works in. A run's
``fixed["model"]`` is a preset name, or a dict of size overrides on a preset (``"preset"`` in
the dict names it; ``study`` otherwise).

A preset's entries are the model constructor's keyword arguments, except :data:`TRAINING_KEYS`
(Diffusion Policy's ``ema``), which configure training and are not stored in the module's
rebuild config. Artifacts store the resolved sizes themselves (``backend_config.model``), so an
artifact never depends on what a preset says today.
"""

from __future__ import annotations

import copy
import inspect
from dataclasses import dataclass, field
from typing import Any

from .. import study_config
from ..errors import InvalidOption
from .act import ACTModel
from .diffusion import DiffusionModel, check_ema_config
from .vqbet import VQBeTModel

__all__ = ["MODELS", "PRESET_ALIASES", "TRAINING_KEYS", "ModelChoice", "resolve_model", "model_sizes",
           "normalization_modes", "default_hyperparameters", "build_model"]

#: algorithm → model class, extra constructor fields taken from the backend config
#: (``model_fields``), whether training keeps an EMA of the weights, and the hyperparameters
#: used when a run gives none (weight decay and clip come from the study file's optimizer).
MODELS: dict[str, dict[str, Any]] = {
    "act": {"cls": ACTModel,
            "hyperparameters": {"learning_rate": 1e-4, "kl_weight": 10.0, "chunk_size": 8,
                                "action_horizon": 1}},
    "diffusion": {"cls": DiffusionModel, "ema": True,
                  "model_fields": ("diffusion_steps", "inference_steps"),
                  "hyperparameters": {"learning_rate": 1e-4, "diffusion_steps": 100,
                                      "inference_steps": 20, "chunk_size": 16, "action_horizon": 4}},
    "vqbet": {"cls": VQBeTModel,
              "hyperparameters": {"learning_rate": 1e-3, "offset_learning_rate": 1e-3, "chunk_size": 8,
                                  "action_horizon": 1, "vqvae_step_ratio": 0.25,
                                  "commitment_weight": 0.25, "focal_gamma": 2.0,
                                  "offset_loss_weight": 1.0, "primary_code_weight": 5.0,
                                  "secondary_code_weight": 0.5}},
}
#: Old preset names → the preset they meant.
PRESET_ALIASES: dict[str, str] = {"default": "lerobot"}
#: Preset entries that configure training rather than the module.
TRAINING_KEYS: tuple[str, ...] = ("ema",)


@dataclass(frozen=True)
class ModelChoice:
    """A resolved ``fixed["model"]``.

    Attributes:
        preset: the preset the sizes start from (aliases resolved).
        sizes: the module's constructor fields (stored as ``backend_config.model``).
        training: training settings from the preset (``{"ema": {...}}`` for Diffusion Policy).
        overrides: the sizes a dict gave on top of the preset (empty for a plain name).
    """

    preset: str
    sizes: dict[str, Any]
    training: dict[str, Any] = field(default_factory=dict)
    overrides: dict[str, Any] = field(default_factory=dict)


def _constructor_fields(algorithm: str) -> list[str]:
    """The module's keyword-only size arguments (without the backend-config ``model_fields``)."""
    spec = MODELS[algorithm]
    sig = inspect.signature(spec["cls"].__init__)
    return sorted(n for n, p in sig.parameters.items() if p.kind is inspect.Parameter.KEYWORD_ONLY
                  and n not in spec.get("model_fields", ()))


def _presets(algorithm: str) -> list[str]:
    return sorted(study_config.load(algorithm).get("models") or {})


def _preset(algorithm: str, name: Any) -> tuple[str, dict[str, Any]]:
    valid = _presets(algorithm)
    if not isinstance(name, str) or PRESET_ALIASES.get(name, name) not in valid:
        raise InvalidOption("model", name, valid,
                            reason=f"{algorithm} model presets; 'default' is an alias of 'lerobot'")
    real = PRESET_ALIASES.get(name, name)
    return real, study_config.model_preset(algorithm, real)


def resolve_model(algorithm: str, model: str | dict[str, Any] | None) -> ModelChoice:
    """Resolve ``fixed["model"]``: None (``study``), a preset name, or a dict of overrides.

    Raises:
        UnknownAlgorithm: not a chunked algorithm.
        InvalidOption: an unknown preset, size name, training key, or a value of the wrong kind.
    """
    if algorithm not in MODELS:
        from ..errors import UnknownAlgorithm

        raise UnknownAlgorithm(algorithm, sorted(MODELS), reason="not a chunked algorithm")
    overrides: dict[str, Any] = {}
    if model is None or isinstance(model, str):
        name, doc = _preset(algorithm, "study" if model is None else model)
    elif isinstance(model, dict):
        overrides = {k: v for k, v in model.items() if k != "preset"}
        name, doc = _preset(algorithm, model.get("preset", "study"))
        allowed = set(_constructor_fields(algorithm)) | (set(TRAINING_KEYS) & set(doc))
        bad = sorted(set(overrides) - allowed)
        if bad:
            raise InvalidOption(f"{algorithm} model size", bad[0], sorted(allowed))
        doc = {**doc, **overrides}
    else:
        raise InvalidOption("model", model, [*_presets(algorithm), "a dict of sizes"])
    doc = copy.deepcopy(doc)  # never share lists with the cached study file
    sizes = {k: v for k, v in doc.items() if k not in TRAINING_KEYS}
    training = {k: v for k, v in doc.items() if k in TRAINING_KEYS}
    if "ema" in training:
        training["ema"] = check_ema_config(training["ema"])
    return ModelChoice(name, sizes, training, overrides)


def model_sizes(algorithm: str, model: str | dict[str, Any] | None) -> dict[str, Any]:
    """The constructor sizes of :func:`resolve_model` (``study`` for None)."""
    return dict(resolve_model(algorithm, model).sizes)


def normalization_modes(algorithm: str) -> tuple[str, str]:
    """``(observation mode, action mode)`` of ``algorithm`` from its study file's ``normalization``."""
    norm = study_config.load(algorithm).get("normalization") or {}
    return str(norm.get("observations", "zscore")), str(norm.get("actions", "zscore"))


def default_hyperparameters(algorithm: str) -> dict[str, Any]:
    """Hyperparameters a run gives none of.

    The model table's, with the study file's default ``weight_decay`` and ``grad_clip`` (its
    optimizer's).
    """
    opt = study_config.load(algorithm)["optimizer"]
    return {**MODELS[algorithm]["hyperparameters"], "weight_decay": float(opt["weight_decay"]),
            "grad_clip": float(opt["grad_clip"])}


def build_model(bc: dict[str, Any]) -> Any:
    """An untrained model from a backend config.

    Uses ``algorithm``, ``obs_dim``, ``act_dim``, ``chunk_size``, ``model`` (the stored sizes)
    and the algorithm's ``model_fields``.
    """
    spec = MODELS[bc["algorithm"]]
    extra = {k: bc[k] for k in spec.get("model_fields", ())}
    return spec["cls"](int(bc["obs_dim"]), int(bc["act_dim"]), int(bc["chunk_size"]), **bc["model"], **extra)

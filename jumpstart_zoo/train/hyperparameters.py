"""The study's hyperparameters → d3rlpy config arguments, one table per algorithm.

Every parameter of the study's search spaces (``manifests/search_spaces.json``) has a place:

- plain fields are renamed onto the d3rlpy config (``expectile`` → ``IQLConfig.expectile``,
  discrete BC's ``regularization`` → ``DiscreteBCConfig.beta``, ...);
- ``weight_decay`` and ``grad_clip`` build the optimizer factory: decoupled weight decay,
  ``AdamWFactory(weight_decay=..., clip_grad_norm=...)`` (DT: ``GPTAdamWFactory``, d3rlpy's DT
  default, which exempts biases, norms and embeddings). Not Adam's coupled L2: with Adam the
  L2 term is divided by the gradient's running RMS, so even the range's bottom, 1e-4, shrinks
  weights whose loss gradient is small at about the learning rate per step; BC on the demo's
  InvertedPendulum data fell from 1.0 to 0.15 with coupled ``weight_decay=1e-4``;
- ``hidden_units`` and ``dropout`` build the encoder factory (``VectorEncoderFactory`` with
  ``[h, h]`` for BC/BCP and ``[h, h, h]`` for DT — DT's transformer width is the encoder's
  output size —, or ``PixelEncoderFactory(feature_size=h)`` on image observations); DT's
  ``dropout`` sets its attention, residual and embedding dropout;
- DT's ``reward_scale`` ∈ {0, 1} is a switch, not a factor (a factor 0 would erase the
  returns-to-go DT conditions on): 0 = raw rewards, 1 = rewards and returns-to-go scaled by
  ``MultiplyRewardScaler(1 / max |episode return|)`` of the training data (stored, fitted, in
  the artifact's config);
- BCP's ``train_percentile`` is not a d3rlpy field: it filters the training trajectories.

:func:`validate` checks names, types and ranges first, so bad input fails before training.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from .. import search_spaces
from ..errors import JumpStartZooError

__all__ = ["HyperparameterError", "D3rlpyArgs", "validate", "check_constraints", "clamp_chunking", "CLAMPS", "to_d3rlpy",
           "RENAMES"]


class HyperparameterError(JumpStartZooError, ValueError):
    """A hyperparameter is unknown, of the wrong type, or outside the study's range.

    Attributes:
        name: the parameter.
        value: the value given.
    """

    def __init__(self, name: str, value: Any, reason: str):
        self.name = name
        self.value = value
        super().__init__(f"hyperparameter '{name}' = {value!r}: {reason}")


#: (algorithm, action kind) → {study parameter: d3rlpy config field} for plain renames.
RENAMES: dict[tuple[str, str], dict[str, str]] = {
    ("bc", "continuous"): {"learning_rate": "learning_rate", "policy_type": "policy_type"},
    ("bcq", "continuous"): {p: p for p in (
        "actor_learning_rate", "critic_learning_rate", "imitator_learning_rate", "gamma", "tau",
        "n_critics", "update_actor_interval", "lam", "n_action_samples", "rl_start_step", "beta")},
    ("cql", "continuous"): {p: p for p in (
        "actor_learning_rate", "critic_learning_rate", "temp_learning_rate", "alpha_learning_rate",
        "gamma", "tau", "conservative_weight", "alpha_threshold", "n_action_samples", "n_critics")},
    ("dt", "continuous"): {"learning_rate": "learning_rate", "context_size": "context_size",
                           "num_heads": "num_heads", "num_layers": "num_layers", "gamma": "gamma"},
    ("iql", "continuous"): {p: p for p in (
        "actor_learning_rate", "critic_learning_rate", "gamma", "tau", "n_critics", "expectile",
        "weight_temp")},
    ("rebrac", "continuous"): {p: p for p in (
        "actor_learning_rate", "critic_learning_rate", "actor_beta", "critic_beta", "gamma", "tau",
        "n_critics", "target_smoothing_sigma", "target_smoothing_clip")},
    ("bc", "discrete"): {"learning_rate": "learning_rate", "regularization": "beta"},
    ("bcq", "discrete"): {p: p for p in (
        "learning_rate", "gamma", "n_critics", "target_update_interval", "action_flexibility",
        "beta")},
    ("cql", "discrete"): {p: p for p in (
        "learning_rate", "gamma", "n_critics", "target_update_interval", "alpha")},
}
RENAMES[("bcp", "continuous")] = RENAMES[("bc", "continuous")]
RENAMES[("bcp", "discrete")] = RENAMES[("bc", "discrete")]
RENAMES[("dt", "discrete")] = RENAMES[("dt", "continuous")]

_COMPOSITE = {"weight_decay", "grad_clip", "hidden_units", "dropout", "reward_scale",
              "train_percentile"}


@dataclass
class D3rlpyArgs:
    """What a study configuration becomes.

    Attributes:
        kwargs: keyword arguments of the d3rlpy config.
        train_percentile: BCP's trajectory filter (None for other algorithms).
        mapped: ``{study parameter: where it went}`` (for provenance and tests).
    """

    kwargs: dict[str, Any] = field(default_factory=dict)
    train_percentile: float | None = None
    mapped: dict[str, str] = field(default_factory=dict)


def _check_value(p: dict[str, Any], value: Any) -> Any:
    name = p["name"]
    if p["dist"] == "categorical":
        if value not in p["choices"] or isinstance(value, bool) != isinstance(p["choices"][0], bool):
            raise HyperparameterError(name, value, f"must be one of {p['choices']}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise HyperparameterError(name, value, f"must be a number in [{p['low']}, {p['high']}]")
    if p["dist"] == "int":
        if isinstance(value, float) and not value.is_integer():
            raise HyperparameterError(name, value, "must be an integer")
        value = int(value)
    elif not math.isfinite(value):
        raise HyperparameterError(name, value, "must be finite")
    if not p["low"] <= value <= p["high"]:
        raise HyperparameterError(name, value, f"outside the study's range [{p['low']}, {p['high']}]")
    return float(value) if p["dist"] in ("uniform", "loguniform") else value


def validate(algorithm: str, action_kind: str, params: Mapping[str, Any]) -> dict[str, Any]:
    """Check a configuration against the study's search space; return it with clean types.

    Raises:
        UnknownAlgorithm: no search space for (algorithm, action kind).
        HyperparameterError: unknown name (with the valid names), wrong type, or out of range.
    """
    space = {p["name"]: p for p in search_spaces.params(algorithm, action_kind)}
    out = {}
    for name, value in params.items():
        if name not in space:
            from ..errors import close_matches

            near = close_matches(name, space)
            hint = f"did you mean '{near[0]}'?" if near else "valid: " + ", ".join(sorted(space))
            raise HyperparameterError(name, value, f"not a {algorithm} ({action_kind}) "
                                                   f"hyperparameter; {hint}")
        out[name] = _check_value(space[name], value)
    return out


#: (parameter, its bound): the study clamps the first to the second, never rejects.
CLAMPS: tuple[tuple[str, str], ...] = (("action_horizon", "chunk_size"),
                                       ("inference_steps", "diffusion_steps"))


def clamp_chunking(params: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, dict[str, int]]]:
    """Clamp the chunking parameters the way the study did, never resampling.

    ``action_horizon`` becomes ``min(action_horizon, chunk_size)`` and ``inference_steps``
    ``min(inference_steps, diffusion_steps)`` (``study_settings.md`` §3): a quarter of the
    study's ACT/VQ-BeT trials and a third of its Diffusion trials sit on those edges, so
    rejecting or resampling them would change the search distribution.

    Returns:
        ``(params with the values used, {parameter: {"requested": r, "used": u}}`` for each
        parameter that was clamped; empty when none was).
    """
    out = dict(params)
    clamped: dict[str, dict[str, int]] = {}
    for name, bound in CLAMPS:
        value, limit = out.get(name), out.get(bound)
        if value is not None and limit is not None and value > limit:
            clamped[name] = {"requested": int(value), "used": int(limit)}
            out[name] = limit
    return out, clamped


def check_constraints(algorithm: str, params: Mapping[str, Any]) -> None:
    """Kept for callers of the old API: the chunking parameters are now clamped, never
    rejected (:func:`clamp_chunking`), so no combination of in-range values is invalid."""
    del algorithm, params


def to_d3rlpy(algorithm: str, action_kind: str, params: Mapping[str, Any], *,
              image_observations: bool = False, max_abs_return: float | None = None) -> D3rlpyArgs:
    """Map a validated configuration onto d3rlpy config arguments (see module docstring).

    Args:
        algorithm: study algorithm.
        action_kind: ``continuous`` or ``discrete``.
        params: the study configuration (validated here).
        image_observations: build a pixel encoder instead of an MLP.
        max_abs_return: the training data's largest |episode return|, for DT's
            ``reward_scale=1`` (None or 0: no scaling).

    Raises:
        HyperparameterError, UnknownAlgorithm: as :func:`validate`.
    """
    from d3rlpy.models.encoders import PixelEncoderFactory, VectorEncoderFactory
    from d3rlpy.optimizers import AdamWFactory, GPTAdamWFactory
    from d3rlpy.preprocessing import MultiplyRewardScaler

    clean = validate(algorithm, action_kind, params)
    renames = RENAMES.get((algorithm, action_kind), {})
    args = D3rlpyArgs()
    for name, value in clean.items():
        if name in renames:
            args.kwargs[renames[name]] = value
            args.mapped[name] = renames[name]
        elif name not in _COMPOSITE:  # pragma: no cover - guarded by test_every_parameter_is_mapped
            raise HyperparameterError(name, value, f"no mapping for {algorithm} yet")
    if "weight_decay" in clean or "grad_clip" in clean:
        factory = GPTAdamWFactory if algorithm == "dt" else AdamWFactory
        args.kwargs["optim_factory"] = factory(weight_decay=clean.get("weight_decay", 0.0),
                                               clip_grad_norm=clean.get("grad_clip"))
        args.mapped.update({k: "optim_factory" for k in ("weight_decay", "grad_clip") if k in clean})
    if "hidden_units" in clean or ("dropout" in clean and algorithm != "dt"):
        width = clean.get("hidden_units", 256)
        dropout = None if algorithm == "dt" else clean.get("dropout")
        if image_observations:
            enc = PixelEncoderFactory(feature_size=width, dropout_rate=dropout)
        else:
            layers = 3 if algorithm == "dt" else 2
            enc = VectorEncoderFactory(hidden_units=[width] * layers, dropout_rate=dropout)
        args.kwargs["encoder_factory"] = enc
        args.mapped.update({k: "encoder_factory" for k in ("hidden_units", "dropout")
                            if k in clean and not (k == "dropout" and algorithm == "dt")})
    if algorithm == "dt" and "dropout" in clean:
        for f in ("attn_dropout", "resid_dropout", "embed_dropout"):
            args.kwargs[f] = clean["dropout"]
        args.mapped["dropout"] = "attn_dropout,resid_dropout,embed_dropout"
    if "reward_scale" in clean:
        if clean["reward_scale"] == 1 and max_abs_return:
            args.kwargs["reward_scaler"] = MultiplyRewardScaler(multiplier=1.0 / float(max_abs_return))
        args.mapped["reward_scale"] = "reward_scaler"
    if "train_percentile" in clean:
        args.train_percentile = clean["train_percentile"]
        args.mapped["train_percentile"] = "trajectory filter"
    return args

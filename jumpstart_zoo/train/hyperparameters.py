"""The study's hyperparameters → d3rlpy config arguments, one table per algorithm.

Every parameter of the study's search spaces (``manifests/search_spaces.json``) has a place:

- plain fields are renamed onto the d3rlpy config (``expectile`` → ``IQLConfig.expectile``,
  discrete BC's ``regularization`` → ``DiscreteBCConfig.beta``, ...);
- ``weight_decay`` and ``grad_clip`` set every optimizer the study configured (AdamW, decoupled
  weight decay on all parameters, as the study's ``get_optimizer_factory``; DT too, where
  d3rlpy's own default would exempt biases and norms). Not Adam's coupled L2: with Adam the
  L2 term is divided by the gradient's running RMS, so even the range's bottom, 1e-4, shrinks
  weights whose loss gradient is small at about the learning rate per step; BC on the demo's
  InvertedPendulum data fell from 1.0 to 0.15 with coupled ``weight_decay=1e-4``;
- ``hidden_units`` and ``dropout`` set the encoders' width and dropout (``[h, h]`` for BC/BCP,
  ``[h, h, h]`` for DT — DT's transformer width is the encoder's output size —, or the Nature
  CNN with ``feature_size=h`` on image observations); DT's ``dropout`` sets its attention,
  residual and embedding dropout;
- everything the study fixed (value networks 256×3, schedules, scalers, ...) comes from
  ``manifests/study/<algorithm>.json`` through :mod:`.study_settings`;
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

__all__ = ["HyperparameterError", "D3rlpyArgs", "validate", "clamp_chunking",
           "CLAMPS", "to_d3rlpy", "RENAMES"]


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
        study: the study's fixed settings applied (provenance ``study_settings``).
        batch_size: the study's batch size for the algorithm (a run's ``batch_size`` wins).
    """

    kwargs: dict[str, Any] = field(default_factory=dict)
    train_percentile: float | None = None
    mapped: dict[str, str] = field(default_factory=dict)
    study: dict[str, Any] = field(default_factory=dict)
    batch_size: int = 256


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


def to_d3rlpy(algorithm: str, action_kind: str, params: Mapping[str, Any], *,
              image_observations: bool = False, max_abs_return: float | None = None,
              n_steps: int = 1, atari: bool = False, episode_returns: Any = None,
              schedule: str | None = None) -> D3rlpyArgs:
    """Map a validated configuration onto d3rlpy config arguments (see module docstring).

    The study's fixed settings (``manifests/study/<algorithm>.json``: optimizers, LR schedule,
    encoders, fixed fields, reward and observation scaling) come first
    (:func:`~.study_settings.study_settings`); the searched values are mapped over them.

    Args:
        algorithm: study algorithm.
        action_kind: ``continuous`` or ``discrete``.
        params: the study configuration (validated here).
        image_observations: build a pixel encoder instead of an MLP.
        max_abs_return: the training data's largest |episode return|, for DT's
            ``reward_scale=1`` (None or 0: no scaling).
        n_steps: the run's gradient steps (the LR schedule's length).
        atari: an Atari dataset (DT's warmup is 100 steps there).
        episode_returns: ``(n_episodes,)`` training returns, for the study's reward scaling.
        schedule: override the file's LR schedule kind.

    Raises:
        HyperparameterError, UnknownAlgorithm: as :func:`validate`.
        InvalidOption: an unknown schedule.
    """
    from d3rlpy.preprocessing import MultiplyRewardScaler

    from ..backends.d3rlpy_backend import d3rlpy_config_class, d3rlpy_config_type
    from .study_settings import study_settings

    clean = validate(algorithm, action_kind, params)
    renames = RENAMES.get((algorithm, action_kind), {})
    args = D3rlpyArgs()
    cls = d3rlpy_config_class(d3rlpy_config_type(algorithm, action_kind))
    fixed = study_settings(algorithm, action_kind, clean, config_cls=cls, n_steps=n_steps,
                           image_observations=image_observations, atari=atari,
                           episode_returns=episode_returns, schedule=schedule)
    args.kwargs.update(fixed.kwargs)
    args.study = fixed.record
    args.batch_size = fixed.batch_size
    for name, value in clean.items():
        if name in renames:
            args.kwargs[renames[name]] = value
            args.mapped[name] = renames[name]
        elif name not in _COMPOSITE:  # pragma: no cover - guarded by test_every_parameter_is_mapped
            raise HyperparameterError(name, value, f"no mapping for {algorithm} yet")
    args.mapped.update({k: "optim_factory" for k in ("weight_decay", "grad_clip") if k in clean})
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

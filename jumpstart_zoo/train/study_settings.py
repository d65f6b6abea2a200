"""The study's fixed settings on a d3rlpy config: optimizers, schedules, encoders, scalers.

Reads ``manifests/study/<algorithm>.json`` (:mod:`jumpstart_zoo.study_config`) and turns it,
with the run's searched hyperparameters, into d3rlpy config keyword arguments:

- every optimizer the study configured is ``AdamWFactory(betas, eps, weight_decay,
  clip_grad_norm)`` (weight decay on all parameters, as the study; CQL's temperature and alpha
  optimizers keep d3rlpy's Adam), with the LR schedule the file names (BC/BCP/DT:
  ``warmup-cosine`` with the study's warmup, DT on Atari 100 steps) over the run's steps;
- every encoder is an MLP of ``layers × width`` (value networks: 256×3; BC/BCP: 2 layers and DT
  3 of the searched width), ReBRAC's critic with LayerNorm; pixel observations get the Nature
  CNN with ``feature_size = width``;
- the d3rlpy fields the file fixes per action kind (BCQ ``action_flexibility`` 0.05, ReBRAC
  ``update_actor_interval`` 2, IQL ``max_weight`` 100, CQL's initial temperature and alpha);
- CQL/BCQ/IQL/ReBRAC rewards × ``1 / (std(episode returns) + 1e-8)``; IQL observations
  standardized (d3rlpy's ``StandardObservationScaler``, fitted on the data).

A value the run sets explicitly (a searched hyperparameter, a ``d3rlpy_kwargs`` field) wins.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from .. import study_config
from .schedules import check_schedule, d3rlpy_scheduler_factory

__all__ = ["StudySettings", "study_settings", "REWARD_EPS", "LONGEST_EPISODE"]

#: A study file's value for DT's ``max_timestep``: the longest training episode.
LONGEST_EPISODE = "longest-episode"
#: The study's epsilon in ``1 / (std(returns) + eps)`` (ut/data_stats.py).
REWARD_EPS = 1e-8
#: Optimizers the study left at d3rlpy's default Adam (no decay, clip or schedule).
_DEFAULT_ADAM = ("temp_optim_factory", "alpha_optim_factory")


@dataclasses.dataclass
class StudySettings:
    """What the study's fixed settings put on one run.

    Attributes:
        kwargs: d3rlpy config keyword arguments (factories, scalers, fixed fields).
        record: JSON-able summary for provenance (``study_settings``).
        batch_size: the study's batch size for this algorithm.
    """

    kwargs: dict[str, Any]
    record: dict[str, Any]
    batch_size: int


def _fields(config_cls: Any, suffix: str) -> list[str]:
    return [f.name for f in dataclasses.fields(config_cls) if f.name.endswith(suffix)]


def study_settings(algorithm: str, action_kind: str, searched: dict[str, Any], *, config_cls: Any,
                   n_steps: int, image_observations: bool = False, atari: bool = False,
                   episode_returns: np.ndarray | None = None,
                   schedule: str | None = None) -> StudySettings:
    """The study's fixed settings for one run (see module docstring).

    Args:
        algorithm: study algorithm.
        action_kind: ``continuous`` or ``discrete``.
        searched: the run's validated search-space hyperparameters (``weight_decay``,
            ``grad_clip``, ``hidden_units``, ``dropout`` override the file's defaults).
        config_cls: the d3rlpy config class (its fields say which factories exist).
        n_steps: gradient steps of the run (the schedule's length).
        image_observations: pixel encoder instead of an MLP.
        atari: the dataset is Atari (DT's warmup is 100 steps there).
        episode_returns: ``(n_episodes,)`` returns of the training data, for reward scaling.
        schedule: ``constant``, ``warmup-cosine`` or ``study-chained`` instead of the file's
            kind (the warmup length stays the study's).

    Raises:
        InvalidOption: an unknown schedule.
    """
    from d3rlpy.models.encoders import PixelEncoderFactory, VectorEncoderFactory
    from d3rlpy.optimizers import AdamWFactory
    from d3rlpy.preprocessing import MultiplyRewardScaler, StandardObservationScaler


    doc = study_config.load(algorithm)
    opt = doc["optimizer"]
    kind, warmup = study_config.schedule(algorithm, atari=atari)
    if schedule is not None:
        kind = schedule
    # validates the kind (InvalidOption) and clamps W to N - 1, as the study
    _, warmup = check_schedule(kind, n_steps, warmup)
    kwargs: dict[str, Any] = {}
    wd = float(searched.get("weight_decay", opt["weight_decay"]))
    clip = searched.get("grad_clip", opt["grad_clip"])
    for name in _fields(config_cls, "optim_factory"):
        if name in _DEFAULT_ADAM:
            continue
        kwargs[name] = AdamWFactory(betas=tuple(opt["betas"]), eps=float(opt["eps"]),
                                    weight_decay=wd, clip_grad_norm=clip,
                                    lr_scheduler_factory=d3rlpy_scheduler_factory(kind, n_steps, warmup))
    enc = doc["encoder"]
    width = int(searched.get("hidden_units", enc["width"]))
    dropout = None if algorithm == "dt" else searched.get("dropout")
    for name in _fields(config_cls, "encoder_factory"):
        if image_observations:
            kwargs[name] = PixelEncoderFactory(feature_size=width, dropout_rate=dropout)
        else:
            norm = bool(enc.get("critic_layer_norm")) and name == "critic_encoder_factory"
            kwargs[name] = VectorEncoderFactory(hidden_units=[width] * int(enc["layers"]),
                                                dropout_rate=dropout, use_layer_norm=norm)
    # A rule the data resolves ("longest-episode": DT's max_timestep) is left to the trainer,
    # which sets it once the episodes are converted; d3rlpy never sees the placeholder.
    kwargs.update({k: v for k, v in doc.get("d3rlpy", {}).get(action_kind, {}).items()
                   if v != LONGEST_EPISODE})
    record: dict[str, Any] = {
        "source": doc["source"], "optimizer": {"name": "adamw", "betas": list(opt["betas"]),
                                               "eps": opt["eps"], "weight_decay": wd, "grad_clip": clip},
        "schedule": {"kind": kind, "warmup_steps": warmup if kind != "constant" else 0,
                     "total_steps": int(n_steps)},
        "encoder": {"layers": int(enc["layers"]), "width": width,
                    "kind": "nature-cnn" if image_observations else "mlp",
                    **({"critic_layer_norm": True} if enc.get("critic_layer_norm") else {})},
        "fixed_fields": dict(doc.get("d3rlpy", {}).get(action_kind, {})),
    }
    if algorithm == "dt" and action_kind == "discrete":
        record["schedule"]["overridden_by"] = (
            "d3rlpy's discrete DT resets the rate after every step by token count (warmup "
            "10,240 tokens, cosine to 3e7 tokens, floor 0.1x), as in the study")
    if doc.get("reward_scaling") == "inverse-return-std" and episode_returns is not None \
            and episode_returns.size:
        multiplier = 1.0 / (float(np.std(episode_returns)) + REWARD_EPS)
        kwargs["reward_scaler"] = MultiplyRewardScaler(multiplier=multiplier)
        record["reward_scaler"] = {"kind": "inverse-return-std", "multiplier": multiplier}
    if doc.get("observation_scaler") == "standard":
        kwargs["observation_scaler"] = StandardObservationScaler()
        record["observation_scaler"] = "standard"
    return StudySettings(kwargs=kwargs, record=record, batch_size=int(doc["batch_size"]))

"""Train a d3rlpy algorithm on a catalog dataset and write its run directory.

This is the small, direct training path (used by the demo and the tests): explicit d3rlpy
config keyword arguments and a gradient-step budget. BCP is BC on the episodes at or above
the ``train_percentile``-th return percentile, a real filter on the dataset.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import catalog, study_config
from ..artifacts.files import write_run
from ..artifacts.provenance import make_config, make_provenance
from ..backends import backend_for
from ..backends.d3rlpy_backend import d3rlpy_config_class, d3rlpy_config_type
from ..datasets.convert import ConvertedDataset, to_mdp_dataset, top_percentile_episodes
from ..datasets.minari_io import content_sha256, episode_returns, load_dataset
from ..devices import resolve_device
from ..preprocessing import default_recipe
from .hyperparameters import to_d3rlpy, validate
from .study_settings import LONGEST_EPISODE

__all__ = ["TrainedRun", "quiet_d3rlpy", "d3rlpy_config_class", "make_d3rlpy_config", "train",
           "export_run"]


@dataclass
class TrainedRun:
    """A trained algorithm and the facts its artifact records.

    Attributes:
        algorithm: study algorithm name.
        dataset: catalog short name.
        algo: the trained d3rlpy algorithm.
        data: the converted (and, for BCP, filtered) training data.
        hyperparameters: study-level hyperparameters of the run.
        seed: training seed.
        gradient_steps: gradient steps run.
        wall_time_s: training wall time (s).
        dataset_sha256: content hash of the full Minari dataset.
        env_spec: the dataset's collection env spec JSON.
        eval_env_spec: the dataset's eval env spec JSON.
        inference: inference settings (DT's target return).
        extra: further provenance facts.
        fit_metrics: d3rlpy's per-epoch metrics from ``fit`` (None where it returns none).
        device: the torch device trained on (``"cpu:0"``, ``"cuda:0"``).
    """

    algorithm: str
    dataset: str
    algo: Any
    data: ConvertedDataset
    hyperparameters: dict[str, Any]
    seed: int
    gradient_steps: int
    wall_time_s: float
    dataset_sha256: str
    env_spec: str | None
    eval_env_spec: str | None
    inference: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    fit_metrics: list[tuple[int, dict[str, float]]] | None = None
    device: str = "cpu:0"


def quiet_d3rlpy() -> None:
    """Silence d3rlpy's per-step structlog output (warnings still show)."""
    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))


def make_d3rlpy_config(algorithm: str, action_kind: str, kwargs: dict[str, Any] | None = None) -> Any:
    """The d3rlpy config object implementing a study algorithm, from config keyword arguments.

    Raises:
        UnknownAlgorithm: no d3rlpy variant for (algorithm, action kind).
        TypeError: a keyword is not a field of that d3rlpy config.
    """
    return d3rlpy_config_class(d3rlpy_config_type(algorithm, action_kind))(**(kwargs or {}))


def train(
    algorithm: str,
    dataset: str,
    *,
    n_steps: int,
    seed: int = 0,
    d3rlpy_kwargs: dict[str, Any] | None = None,
    hyperparameters: dict[str, Any] | None = None,
    train_percentile: float | None = None,
    target_return: float | None = None,
    show_progress: bool = False,
    device: str | None = "cpu",
) -> TrainedRun:
    """Train one d3rlpy algorithm on a catalog dataset (which must be available locally).

    Args:
        algorithm: study algorithm (``bc``, ``bcp``, ``bcq``, ``cql``, ``dt``, ``iql``, ``rebrac``).
        dataset: catalog short name or Minari id.
        n_steps: gradient steps.
        seed: seeds Python, NumPy and torch through ``d3rlpy.seed``.
        d3rlpy_kwargs: keyword arguments of the d3rlpy config (fixed settings such as
            ``batch_size``).
        hyperparameters: the study's hyperparameters (names of its search spaces), validated
            and mapped onto the d3rlpy config by :mod:`~jumpstart_zoo.train.hyperparameters`.
        train_percentile: BCP only: keep episodes at or above this return percentile
            (default 0 = all).
        target_return: DT only: the return to condition on (default: best dataset return).
        show_progress: d3rlpy's tqdm bar.
        device: ``cpu``, ``cuda``, ``cuda:N`` or ``auto``
            (:func:`~jumpstart_zoo.devices.resolve_device`); recorded in provenance.

    Raises:
        DeviceError: a device this machine does not have (before anything is loaded).
        UnknownAlgorithm: the algorithm has no d3rlpy variant for the dataset's action space.
        HyperparameterError: a study hyperparameter is unknown, mistyped or out of range.
        ValueError: ``n_steps`` < 1, ``train_percentile`` given for another algorithm, or a
            setting given both as a hyperparameter and as a d3rlpy keyword.
    """
    import d3rlpy

    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1, got {n_steps}")
    where = resolve_device(device)
    entry = catalog.get(dataset)
    backend_for(algorithm)
    if train_percentile is not None and algorithm != "bcp":
        raise ValueError(f"train_percentile is a BCP hyperparameter, not {algorithm}'s")
    study = validate(algorithm, entry.action_space, hyperparameters or {})
    fixed = dict(d3rlpy_kwargs or {})
    schedule = fixed.pop("schedule", None)
    quiet_d3rlpy()
    minari_ds = load_dataset(entry.dataset)
    recipe = default_recipe(entry.domain, minari_ds.observation_space)
    image = len(recipe.observation_shape(minari_ds.observation_space.sample())) == 3
    returns = episode_returns(minari_ds)
    mapped = to_d3rlpy(algorithm, entry.action_space, study, image_observations=image,
                       max_abs_return=float(np.abs(returns).max()) if returns.size else None,
                       n_steps=n_steps, atari=entry.domain == "Atari", episode_returns=returns,
                       schedule=schedule)
    searched_fields = {mapped.mapped[k] for k in study if k in mapped.mapped}
    clash = sorted(searched_fields & set(fixed))
    if clash:
        raise ValueError(f"{clash} set both by hyperparameters and by d3rlpy_kwargs")
    fixed.setdefault("batch_size", mapped.batch_size)
    config = make_d3rlpy_config(algorithm, entry.action_space, {**mapped.kwargs, **fixed})
    if mapped.train_percentile is not None:
        train_percentile = mapped.train_percentile
    hyperparameters = {**study, **{k: v for k, v in fixed.items()
                                   if isinstance(v, (int, float, str, bool))},
                       "schedule": mapped.study["schedule"]["kind"]}
    extra: dict[str, Any] = {"study_settings": mapped.study}
    indices = None
    if algorithm == "bcp":
        pct = 0.0 if train_percentile is None else float(train_percentile)
        indices = top_percentile_episodes(returns, pct)
        hyperparameters["train_percentile"] = pct
        extra["bcp_kept_episodes"] = len(indices)
        extra["bcp_total_episodes"] = int(returns.size)
    data = to_mdp_dataset(minari_ds, indices, recipe=recipe)
    rule = study_config.load(algorithm).get("d3rlpy", {}).get(entry.action_space, {})
    if rule.get("max_timestep") == LONGEST_EPISODE and "max_timestep" not in fixed:
        config.max_timestep = max(int(e.size()) for e in data.mdp.episodes)  # DT: the study's rule
        extra["study_settings"]["max_timestep"] = config.max_timestep
    inference: dict[str, Any] = {}
    if algorithm == "dt":
        inference["target_return"] = float(returns.max() if target_return is None else target_return)
    d3rlpy.seed(seed)
    algo = config.create(device=where)
    t0 = time.perf_counter()
    metrics = algo.fit(data.mdp, n_steps=n_steps, n_steps_per_epoch=n_steps,
                       show_progress=show_progress, save_interval=n_steps + 1,
                       logger_adapter=d3rlpy.logging.NoopAdapterFactory())
    wall = time.perf_counter() - t0
    meta = minari_ds.storage.metadata
    return TrainedRun(algorithm=algorithm, dataset=entry.dataset, algo=algo, data=data,
                      hyperparameters=hyperparameters, seed=seed, gradient_steps=n_steps,
                      wall_time_s=wall, dataset_sha256=content_sha256(minari_ds),
                      env_spec=meta.get("env_spec"), eval_env_spec=meta.get("eval_env_spec"),
                      inference=inference, extra=extra, fit_metrics=metrics, device=where)


def export_run(run: TrainedRun, out_dir: str | Path, *, trial: int | None = None,
               search: str | None = None, evaluation: dict[str, Any] | None = None,
               epochs: int | None = None, study: str | None = None) -> Path:
    """Write a trained run as a run directory (model.safetensors, config.json, provenance.json).

    Raises:
        ArtifactError: the folder exists and is not empty.
    """
    backend = backend_for(run.algorithm)
    exported = backend.export(run.algo, algorithm=run.algorithm, action_space=run.data.action_space,
                              inference=run.inference)
    config = make_config(run.algorithm, backend.name, exported, run.hyperparameters,
                         preprocessing=run.data.recipe.to_config())
    provenance = make_provenance(
        run.dataset, dataset_sha256=run.dataset_sha256, env_spec=run.env_spec,
        eval_env_spec=run.eval_env_spec, seed=run.seed, trial=trial, search=search,
        study=study, gradient_steps=run.gradient_steps, epochs=epochs, wall_time_s=run.wall_time_s,
        device=run.device, evaluation=evaluation,
        extra=run.extra or None)
    return write_run(out_dir, exported.tensors, config, provenance)

"""One run of the study's pipeline: train → evaluate → publish as ``<algo>/<dataset>/trial-<n>``.

Budgets default to the study's (``manifests/search_spaces.json``): value-based algorithms run
500k gradient steps on continuous data and 250k on discrete data; BC, BCP and DT run 50 epochs
(epochs × transitions / batch size gradient steps), on Atari ``int(15000·256/N)`` epochs.
``steps``/``epochs`` shrink them and the manifest records what actually ran.

Evaluation goes through an *evaluator plugin* found by entry point (group
``jumpstart_zoo.evaluators``): the evaluation harness registers one, so this package never
imports the harness. Without a plugin, runs are published unevaluated.

A run whose loss or weights become non-finite raises :class:`TrainingDiverged` and is never
published.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

from .. import catalog, search_spaces
from ..errors import JumpStartZooError

__all__ = ["TrainingDiverged", "Budget", "budget_for", "find_evaluator", "train_and_export",
           "train_and_publish",
           "EVALUATOR_GROUP"]

EVALUATOR_GROUP = "jumpstart_zoo.evaluators"
Evaluator = Callable[..., dict[str, Any]]


class TrainingDiverged(JumpStartZooError, RuntimeError):
    """A loss or a weight became NaN/inf; the run is not published."""


@dataclass(frozen=True)
class Budget:
    """Gradient steps to run, and the epochs they correspond to (epoch-budgeted algorithms)."""

    gradient_steps: int
    epochs: int | None
    steps_per_epoch: int


def budget_for(algorithm: str, action_kind: str, transitions: int, batch_size: int, *,
               steps: int | None = None, epochs: int | None = None,
               atari: bool = False) -> Budget:
    """The study's budget for an algorithm, or the override.

    On Atari (``atari``), BC, BCP and DT run the study's ``int(15000·256/N)`` epochs of
    ``ceil(N/batch)`` steps, about 15,000 gradient steps whatever the dataset's size ``N``
    (``manifests/study/<algorithm>.json`` ``atari_epochs``); elsewhere their 50 epochs.

    Raises:
        ValueError: both ``steps`` and ``epochs``, or a non-positive override.
    """
    if steps is not None and epochs is not None:
        raise ValueError("give --steps or --epochs, not both")
    for name, v in (("steps", steps), ("epochs", epochs)):
        if v is not None and v < 1:
            raise ValueError(f"{name} must be >= 1, got {v}")
    per_epoch = max(1, math.ceil(transitions / batch_size))
    study = search_spaces.load()["budgets"][action_kind].get(algorithm, {})
    if steps is not None:
        return Budget(steps, None, per_epoch)
    if epochs is None and atari and "epochs" in study:
        from .. import study_config

        rule = study_config.atari_epochs(algorithm, transitions) \
            if algorithm in study_config.algorithms() else None
        if rule is not None:
            return Budget(rule * per_epoch, rule, per_epoch)
    if epochs is not None or "epochs" in study:
        n = epochs if epochs is not None else int(study["epochs"])
        return Budget(n * per_epoch, n, per_epoch)
    return Budget(int(study["gradient_steps"]), None, per_epoch)


def find_evaluator(name: str | None = None) -> Evaluator | None:
    """The registered evaluator plugin (``name`` or the first one), or None."""
    for ep in entry_points(group=EVALUATOR_GROUP):
        if name is None or ep.name == name:
            return ep.load()
    return None


def _finite_weights(algo: Any) -> bool:
    import torch

    if hasattr(algo, "module"):  # a chunked model
        modules = [algo.module]
    else:
        modules = [m for m in algo.impl.modules.create_checkpointer("cpu:0").modules.values()
                   if isinstance(m, torch.nn.Module)]
    for mod in modules:
        for t in mod.state_dict().values():
            if t.is_floating_point() and not torch.isfinite(t).all():
                return False
    return True


def train_run(algorithm: str, dataset: str, *, n_steps: int, seed: int,
              d3rlpy_kwargs: dict[str, Any] | None, hyperparameters: dict[str, Any] | None,
              show_progress: bool, device: str | None = "cpu") -> Any:
    """One training run on the algorithm's backend (d3rlpy, or the native chunked policies).

    ``d3rlpy_kwargs`` are the run's fixed settings: d3rlpy config fields, or for chunked
    policies ``batch_size`` and ``model``. ``device``: see
    :func:`~jumpstart_zoo.devices.resolve_device`.
    """
    from ..backends import backend_for

    if backend_for(algorithm).name == "chunked":
        from ..chunked.train import train_chunked

        return train_chunked(algorithm, dataset, n_steps=n_steps, seed=seed,
                             hyperparameters=hyperparameters, fixed=d3rlpy_kwargs,
                             show_progress=show_progress, device=device)
    from .d3rlpy_run import train

    if "model" in (d3rlpy_kwargs or {}):
        from ..errors import InvalidOption

        raise InvalidOption("model", d3rlpy_kwargs["model"], ["act", "vqbet", "diffusion"],
                            reason=f"model size presets are for the chunked algorithms, not {algorithm}")
    return train(algorithm, dataset, n_steps=n_steps, seed=seed, d3rlpy_kwargs=d3rlpy_kwargs,
                 hyperparameters=hyperparameters, show_progress=show_progress, device=device)


def train_and_export(
    algorithm: str,
    dataset: str,
    out_dir: str | Path,
    *,
    hyperparameters: dict[str, Any] | None = None,
    d3rlpy_kwargs: dict[str, Any] | None = None,
    steps: int | None = None,
    epochs: int | None = None,
    seed: int = 0,
    trial: int | None = None,
    search: str | None = None,
    study: str | None = None,
    protocol: str | None = None,
    evaluate: bool = True,
    show_progress: bool = True,
    device: str | None = "cpu",
) -> tuple[Path, dict[str, Any] | None]:
    """Train one run and evaluate it (if an evaluator plugin is installed) into ``out_dir``.

    The run directory (model.safetensors, config.json, provenance.json, the evaluation in
    provenance) is what :func:`train_and_publish` publishes; nothing is written anywhere else
    (a Ray sweep trial ships these files to its driver, which publishes them).

    Returns:
        ``(the run directory, evaluation document or None)``.

    Raises:
        As :func:`train_and_publish`; ArtifactError: ``out_dir`` exists and is not empty.
    """
    from ..artifacts.files import read_run, read_tensors
    from ..backends import backend_for
    from ..devices import resolve_device
    from .d3rlpy_run import export_run

    device = resolve_device(device)
    entry = catalog.get(dataset)
    from .. import study_config
    from ..datasets.minari_io import load_dataset

    default_batch = (study_config.load(algorithm)["batch_size"]
                     if algorithm in study_config.algorithms() else 256)
    batch_size = int((d3rlpy_kwargs or {}).get("batch_size", default_batch))
    transitions = int(load_dataset(entry.dataset).total_steps)
    budget = budget_for(algorithm, entry.action_space, transitions, batch_size, steps=steps,
                        epochs=epochs, atari=entry.domain == "Atari")
    run = train_run(algorithm, entry.dataset, n_steps=budget.gradient_steps, seed=seed,
                    d3rlpy_kwargs=d3rlpy_kwargs, hyperparameters=hyperparameters,
                    show_progress=show_progress, device=device)
    losses = [v for _, metrics in (run.fit_metrics or []) for k, v in metrics.items()
              if k.endswith("loss")]
    if any(not math.isfinite(v) for v in losses) or not _finite_weights(run.algo):
        raise TrainingDiverged(f"{algorithm} on {entry.dataset} (trial {trial}) diverged: "
                               "non-finite loss or weights")
    run.extra["budget"] = {"gradient_steps": budget.gradient_steps, "epochs": budget.epochs,
                           "steps_per_epoch": budget.steps_per_epoch}
    evaluation = None
    evaluator = find_evaluator() if evaluate else None
    if evaluator is None:
        return export_run(run, out_dir, trial=trial, search=search, epochs=budget.epochs,
                          study=study), None
    with tempfile.TemporaryDirectory(prefix="jumpstart-run-") as tmp:
        first = export_run(run, Path(tmp) / "unevaluated", trial=trial, search=search, study=study)
        # Evaluate the policy rebuilt from the written artifact, not the in-memory algo:
        # the score then belongs to exactly the weights that get published.
        config, _ = read_run(first)
        tensors = read_tensors((first / "model.safetensors").read_bytes(),
                               (first / "config.json").read_bytes(), str(first))
        backend = backend_for(algorithm)
        policy = backend.policy(backend.build(config, tensors, device=device), config)
        evaluation = evaluator(policy, dataset=entry.dataset, protocol=protocol)
    final = export_run(run, out_dir, trial=trial, search=search, evaluation=evaluation,
                       epochs=budget.epochs, study=study)
    return final, evaluation


def train_and_publish(
    algorithm: str,
    dataset: str,
    *,
    hyperparameters: dict[str, Any] | None = None,
    d3rlpy_kwargs: dict[str, Any] | None = None,
    steps: int | None = None,
    epochs: int | None = None,
    seed: int = 0,
    trial: int | None = None,
    search: str | None = None,
    study: str | None = None,
    protocol: str | None = None,
    evaluate: bool = True,
    zoo: str | Path | None = None,
    policy_id: str | None = None,
    aliases: tuple[str, ...] = (),
    overwrite: bool = False,
    show_progress: bool = True,
    device: str | None = "cpu",
    with_video: bool = False,
) -> tuple[str, dict[str, Any] | None]:
    """Train one run, evaluate it (if an evaluator plugin is installed), publish it.

    ``with_video`` attaches a few seconds of the protocol's first episode as the artifact's
    ``preview.mp4`` (:mod:`jumpstart_zoo.registry.previews`).

    ``device`` (``cpu``, ``cuda``, ``cuda:N``, ``auto``) is where the run trains and is
    evaluated; it is recorded in provenance. The published tensors are CPU tensors, so the
    policy loads on any machine.

    A sweep trial passes its ``study``: it is recorded in provenance and the manifest, and the
    trial may replace only a row of that same study (a resumed sweep), never another's.

    Returns:
        ``(policy id, evaluation document or None)``.

    Raises:
        UnknownAlgorithm, DatasetNotFound, HyperparameterError, DeviceError, ValueError:
            before training.
        TrainingDiverged: non-finite loss or weights; nothing is published.
    """
    from ..api import publish

    with tempfile.TemporaryDirectory(prefix="jumpstart-run-") as tmp:
        final, evaluation = train_and_export(
            algorithm, dataset, Path(tmp) / "final", hyperparameters=hyperparameters,
            d3rlpy_kwargs=d3rlpy_kwargs, steps=steps, epochs=epochs, seed=seed, trial=trial,
            search=search, study=study, protocol=protocol, evaluate=evaluate,
            show_progress=show_progress, device=device)
        [pid] = publish(final, zoo=zoo, policy_id=policy_id, aliases=aliases, overwrite=overwrite,
                        replace_own_trials=study is not None, with_video=with_video,
                        protocol=protocol)
    return pid, evaluation

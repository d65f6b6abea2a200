"""Building the ``provenance.json`` and ``config.json`` documents of a run."""

from __future__ import annotations

import datetime as _dt
from typing import Any

from .. import catalog
from ..backends.base import Exported
from ..versions import code_commit, library_versions
from .files import CONFIG_SCHEMA_VERSION, PROVENANCE_SCHEMA_VERSION

__all__ = ["utc_now", "make_config", "make_provenance"]


def utc_now() -> str:
    """Current UTC time, ISO 8601 with microseconds and ``+00:00``."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="microseconds")


def make_config(algorithm: str, backend: str, exported: Exported, hyperparameters: dict[str, Any],
                preprocessing: dict[str, Any] | None = None) -> dict[str, Any]:
    """The config.json document for an exported module."""
    return {
        "schema_version": CONFIG_SCHEMA_VERSION,
        "algorithm": algorithm,
        "backend": backend,
        "backend_config": exported.backend_config,
        "hyperparameters": dict(hyperparameters),
        "observation_shape": list(exported.observation_shape),
        "action_space": exported.action_space,
        "preprocessing": preprocessing or {"recipe": "identity", "params": {}},
        "inference": exported.inference,
    }


def make_provenance(
    dataset: str,
    *,
    dataset_sha256: str | None,
    env_spec: str | None,
    eval_env_spec: str | None,
    seed: int | None,
    trial: int | None = None,
    search: str | None = None,
    study: str | None = None,
    gradient_steps: int | None = None,
    epochs: int | None = None,
    wall_time_s: float | None = None,
    device: str | None = None,
    evaluation: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The provenance.json document of a run.

    Args:
        dataset: catalog short name or Minari id of the training data.
        dataset_sha256: content hash of the data actually trained on (before filters).
        env_spec: the dataset's collection env spec (Gymnasium JSON), if known.
        eval_env_spec: the dataset's eval env spec (Gymnasium JSON), if known.
        seed: training seed (None when unknown, e.g. imported from the study's release).
        trial: trial number within a sweep, if any.
        search: ``tpe``/``random``/None.
        study: the sweep's study (``<name>@<storage fingerprint>``) a trial belongs to.
        gradient_steps: gradient steps actually run.
        epochs: epochs actually run (epoch-budgeted algorithms).
        wall_time_s: training wall time in seconds.
        device: the torch device trained on (``"cpu:0"``, ``"cuda:0"``; None: not recorded).
        evaluation: evaluation results, if evaluated.
        extra: further JSON-able facts (e.g. BCP's kept episodes).
    """
    entry = catalog.get(dataset)
    doc: dict[str, Any] = {
        "schema_version": PROVENANCE_SCHEMA_VERSION,
        "dataset": {"name": entry.dataset, "minari_id": entry.minari_id, "sha256": dataset_sha256},
        "env_spec": {"collection": env_spec, "eval": eval_env_spec},
        "libraries": library_versions(),
        "code_commit": code_commit(),
        "seed": None if seed is None else int(seed),
        "trial": None if trial is None else int(trial),
        "search": search,
        "study": study,
        "gradient_steps": gradient_steps,
        "epochs": epochs,
        "wall_time_s": wall_time_s,
        "device": device,
        "created_at": utc_now(),
        "evaluation": evaluation,
    }
    if extra:
        doc["extra"] = extra
    return doc

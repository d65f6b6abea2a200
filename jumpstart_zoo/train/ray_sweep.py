"""The Ray executor of a sweep: trials run as Ray Tune trials, sampled by ``OptunaSearch``.

``OptunaSearch`` is given the same Optuna study (same RDB storage and study name) that the local
executor uses, so the two executors share trial numbering, resumption and the ``best`` trial: a
sweep started locally can be continued on Ray and the other way round. The search space is a
define-by-run function over the study's tables (:func:`jumpstart_zoo.train.sweep.suggest`) that
also hands the Optuna trial number to the trial as the constant ``_trial_number``; the trial is
published as ``<algo>/<dataset>/trial-<number>``.

Each Ray trial trains, evaluates and publishes in its worker (publishing is atomic and locked,
so concurrent trials are safe) and reports ``{"score": normalized score}``. A trial that crashes
or diverges records its failure in the zoo's manifest and raises, so Ray marks it errored and
``OptunaSearch`` tells the study ``FAIL``; the driver then copies the reason into the study.

Without ``address`` a local Ray is started with ``num_cpus`` CPUs (default: all) and stopped at
the end; with ``address`` (``ray://host:10001`` or ``auto``) the sweep runs on that cluster,
whose workers must have this package and the datasets installed.

A sweep on a CUDA device (``job["device"]`` ``cuda:N``) asks Ray for one GPU per trial
(``{"cpu": 1, "gpu": 1}``); Ray then shows each trial only its assigned GPU, which the trial
trains on as ``cuda:0``. On CPU each trial takes one CPU.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

__all__ = ["run_ray_trials", "FORWARDED_ENV"]

#: Environment variables forwarded to Ray workers (where the zoo, datasets and HF cache live).
FORWARDED_ENV = ("JUMPSTART_ZOO_HOME", "MINARI_DATASETS_PATH", "HF_HOME", "HF_HUB_CACHE",
                 "HF_HUB_OFFLINE", "JUMPSTART_ZOO_DEFAULT")
TRIAL_NUMBER_KEY = "_trial_number"


def _ray_trial(config: dict[str, Any], *, job: dict[str, Any]) -> None:
    """One Ray Tune trial (runs in a Ray worker): train → evaluate → publish, report the score."""
    import torch
    from ray import tune

    from ..registry.publish import record_failed_run
    from .sweep import run_trial

    torch.set_num_threads(1)
    params = dict(config)
    number = int(params.pop(TRIAL_NUMBER_KEY))
    algorithm, dataset = job["algorithm"], job["dataset"]
    try:
        score = run_trial(algorithm, dataset, params, number, steps=job["steps"],
                          epochs=job["epochs"], d3rlpy_kwargs=job["d3rlpy_kwargs"], seed=job["seed"],
                          search=job["search"], protocol=job["protocol"], zoo=job["zoo"],
                          study=job.get("study"), device=_trial_device(job))
    except Exception as exc:
        reason = f"{type(exc).__name__}: {exc}"
        record_failed_run(job["zoo"], f"{algorithm}/{dataset}/trial-{number}", hyperparameters=params,
                          reason=reason, trial=number, seed=job["seed"], search=job["search"],
                          study=job.get("study"))
        _set_failure(job, number, reason)
        raise
    tune.report({"score": float(score), "trial_number": number})


def _trial_device(job: dict[str, Any]) -> str:
    """The device a Ray trial trains on: its one Ray-assigned GPU (``cuda:0``) or the CPU."""
    return "cuda:0" if str(job.get("device", "cpu")).startswith("cuda") else "cpu:0"


def _set_failure(job: dict[str, Any], number: int, reason: str) -> None:
    """Store the failure reason on the (still running) Optuna trial, as the local executor does."""
    import optuna

    storage = optuna.storages.RDBStorage(job["storage_url"])
    study_id = storage.get_study_id_from_name(job["study_name"])
    trial_id = storage.get_trial_id_from_study_id_trial_number(study_id, number)
    storage.set_trial_user_attr(trial_id, "failure", reason[:2000])


def run_ray_trials(
    *,
    study_name: str,
    storage: Any,
    sampler: Any,
    space: Any,
    n_trials: int,
    job: dict[str, Any],
    address: str | None = None,
    num_cpus: int | None = None,
    progress: Any = None,
) -> tuple[list[int], list[tuple[int, str]]]:
    """Run ``n_trials`` more trials of the study on Ray Tune.

    Args:
        study_name: the Optuna study (already created) that ``OptunaSearch`` loads.
        storage: its RDB storage.
        sampler: the Optuna sampler (TPE or random).
        n_trials: trials to run.
        space: define-by-run function ``(optuna trial) -> {"_trial_number": n}``.
        job: what every trial trains (algorithm, dataset, steps, epochs, d3rlpy_kwargs, seed,
            search, protocol, zoo).
        address: a Ray cluster address; None starts a local Ray.
        num_cpus: CPUs of the local Ray (ignored with ``address``).
        progress: callable ``(number, score | None)`` called as each trial ends.

    Returns:
        ``(completed trial numbers, [(failed trial number, reason), ...])``.
    """
    import ray
    from ray import tune
    from ray.tune.search.optuna import OptunaSearch

    job = {**job, "storage_url": storage.url, "study_name": study_name}
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # Tune's legacy reporter honours verbose=0
    env = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}
    env["OMP_NUM_THREADS"] = "1"
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"runtime_env": {"env_vars": env}, "include_dashboard": False,
                                  "log_to_driver": False, "logging_level": "ERROR"}
        if address is None:
            kwargs["num_cpus"] = num_cpus or os.cpu_count() or 1
        else:
            kwargs["address"] = address
        ray.init(**kwargs)
        started = True
    try:
        search = OptunaSearch(space=space, metric="score", mode="max", sampler=sampler,
                              study_name=study_name, storage=storage)
        callbacks = [_ProgressCallback(progress)] if progress is not None else []
        from .. import paths

        results_dir = Path(paths.zoo_home()) / "ray_results"
        results_dir.mkdir(parents=True, exist_ok=True)
        tuner = tune.Tuner(
            tune.with_resources(tune.with_parameters(_ray_trial, job=job),
                                {"cpu": 1, **({"gpu": 1} if _trial_device(job) != "cpu:0" else {})}),
            tune_config=tune.TuneConfig(search_alg=search, num_samples=n_trials),
            run_config=tune.RunConfig(name=re.sub(r"[^A-Za-z0-9_.-]+", "_", study_name),
                                      storage_path=str(results_dir), verbose=0,
                                      callbacks=callbacks),
        )
        grid = tuner.fit()
    finally:
        if started:
            ray.shutdown()
    completed, failed = [], []
    for result in grid:
        number = int(result.config[TRIAL_NUMBER_KEY])
        if result.error is not None:
            failed.append((number, _error_reason(result.error)))
        else:
            completed.append(number)
    return sorted(completed), sorted(failed)


def _error_reason(error: BaseException) -> str:
    """The original exception's ``Type: message`` from a Ray ``TuneError``/``RayTaskError``."""
    cause = getattr(error, "cause", None) or error.__cause__ or error
    text = f"{type(cause).__name__}: {cause}"
    last = [ln for ln in str(cause).splitlines() if ln.strip()]
    return last[-1] if last and ":" in last[-1] else text


class _ProgressCallback:
    """Adapts Ray Tune's callback interface to a ``(number, score | None)`` function.

    Tune pickles its run config for restoration; the function (which holds a live progress
    bar) is dropped from the pickle, so a restored callback does nothing.
    """

    def __new__(cls, fn: Any) -> Any:
        from ray.tune import Callback

        class _Cb(Callback):
            def __init__(self, fn: Any) -> None:
                self.fn = fn

            def __getstate__(self) -> dict[str, Any]:
                return {"fn": None}

            def _call(self, trial: Any, score: float | None) -> None:
                if self.fn is not None:
                    self.fn(int(trial.config[TRIAL_NUMBER_KEY]), score)

            def on_trial_complete(self, iteration, trials, trial, **info):  # noqa: ANN001
                self._call(trial, (trial.last_result or {}).get("score"))

            def on_trial_error(self, iteration, trials, trial, **info):  # noqa: ANN001
                self._call(trial, None)

        return _Cb(fn)

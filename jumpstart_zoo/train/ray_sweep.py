"""The Ray executor of a sweep: trials run as Ray Tune trials, sampled by ``OptunaSearch``.

``OptunaSearch`` is given the same Optuna study (same RDB storage and study name) that the local
executor uses, so the two executors share trial numbering, resumption and the ``best`` trial: a
sweep started locally can be continued on Ray and the other way round. The search space is a
define-by-run function over the study's tables (:func:`jumpstart_zoo.train.sweep.suggest`) that
also hands the Optuna trial number to the trial as the constant ``_trial_number``; the trial is
published as ``<algo>/<dataset>/trial-<number>``.

No shared filesystem is assumed. Each Ray trial trains and evaluates in its worker into a
temporary run directory (:func:`~jumpstart_zoo.train.pipeline.train_and_export`), sends the run's
files as bytes to an *inbox* actor pinned to the driver's node, and reports
``{"score": normalized score}``. Only the driver writes the zoo and the study: its searcher
(:class:`OptunaSearch` with one extra step) takes the files from the inbox when Tune says the
trial completed, publishes them, and only then tells the study ``COMPLETE`` — the local
executor's order, so a driver killed in between leaves a ``RUNNING`` trial that the next run
settles from the zoo. A trial that crashes or diverges sends its reason instead; the driver
stores it on the Optuna trial, records the failure in the zoo's manifest and tells ``FAIL``.

A trial whose node dies is restarted by Tune (``max_failures`` times, from scratch: trials do
not checkpoint); the inbox keeps the last files sent per trial number, so a trial that ran
twice is published once.

Without ``address`` a local Ray is started with ``num_cpus`` CPUs (default: all) and stopped at
the end; with ``address`` (``auto`` or the head's ``<host>:<port>``; see
:mod:`jumpstart_zoo.ray_cluster`) the sweep runs on that cluster, whose workers must have this
package and the datasets installed (``MINARI_DATASETS_PATH`` is forwarded). Ray Client
(``ray://``) is refused: under it Tune's driver loop, and so the publishing, would run on the
head node, not here.

A sweep on a CUDA device (``job["device"]`` ``cuda:N``) asks Ray for one GPU per trial
(``{"cpu": 1, "gpu": 1}``); Ray then shows each trial only its assigned GPU, which the trial
trains on as ``cuda:0``. On CPU each trial takes one CPU.
"""

from __future__ import annotations

import math
import re
import tempfile
import uuid
from pathlib import Path
from typing import Any

from ..ray_cluster import FORWARDED_ENV

__all__ = ["run_ray_trials", "FORWARDED_ENV", "MAX_RUN_BYTES"]

TRIAL_NUMBER_KEY = "_trial_number"
#: Largest run a trial may send to the driver (bytes, all files together).
MAX_RUN_BYTES = 2 * 1024**3
_RUN_FILE = re.compile(r"^[A-Za-z0-9_.-]{1,100}$")


def _ray_trial(config: dict[str, Any], *, job: dict[str, Any]) -> None:
    """One Ray Tune trial (runs in a Ray worker): train → evaluate, send the run to the driver."""
    import ray
    import torch
    from ray import tune

    from .pipeline import train_and_export

    torch.set_num_threads(1)
    params = dict(config)
    number = int(params.pop(TRIAL_NUMBER_KEY))
    inbox = ray.get_actor(job["inbox"])
    node = ray.get_runtime_context().get_node_id()
    try:
        with tempfile.TemporaryDirectory(prefix="jumpstart-trial-") as tmp:
            folder, evaluation = train_and_export(
                job["algorithm"], job["dataset"], Path(tmp) / "run", hyperparameters=params,
                d3rlpy_kwargs=job["d3rlpy_kwargs"], steps=job["steps"], epochs=job["epochs"],
                seed=job["seed"], trial=number, search=job["search"], study=job.get("study"),
                protocol=job["protocol"], show_progress=False, device=_trial_device(job))
            score = None if evaluation is None else evaluation.get("normalized_score")
            if score is None:
                raise RuntimeError("the run was not evaluated (no evaluator plugin installed)")
            files = {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}
        ray.get(inbox.put.remote(number, {"files": files, "node": node}))
        tune.report({"score": float(score), "trial_number": number, "node": node})
    except Exception as exc:  # sent to the driver, which records it; Tune retries only crashes
        ray.get(inbox.put.remote(number, {"failure": f"{type(exc).__name__}: {exc}"[:2000],
                                          "node": node}))
        tune.report({"score": float("nan"), "trial_number": number, "node": node, "failed": 1})


def _trial_device(job: dict[str, Any]) -> str:
    """The device a Ray trial trains on: its one Ray-assigned GPU (``cuda:0``) or the CPU."""
    return "cuda:0" if str(job.get("device", "cpu")).startswith("cuda") else "cpu:0"


def _storage_trial(job: dict[str, Any], number: int) -> tuple[Any, int]:
    """``(RDB storage, storage trial id)`` of trial ``number`` of the job's study."""
    import optuna

    storage = optuna.storages.RDBStorage(job["storage_url"])
    study_id = storage.get_study_id_from_name(job["study_name"])
    return storage, storage.get_trial_id_from_study_id_trial_number(study_id, number)


def _set_failure(job: dict[str, Any], number: int, reason: str) -> None:
    """Store the failure reason on the (still running) Optuna trial, as the local executor does."""
    storage, trial_id = _storage_trial(job, number)
    storage.set_trial_user_attr(trial_id, "failure", reason[:2000])


def _trial_params(job: dict[str, Any], number: int) -> dict[str, Any]:
    """The hyperparameters the study sampled for trial ``number``."""
    storage, trial_id = _storage_trial(job, number)
    return dict(storage.get_trial(trial_id).params)


def _unpack_run(message: Any, dest: Path) -> Path:
    """Write a trial's ``{"files": {name: bytes}}`` under ``dest``; refuse anything else.

    Raises:
        ValueError: not a dict of plain file names to bytes, or over :data:`MAX_RUN_BYTES`.
    """
    files = message.get("files") if isinstance(message, dict) else None
    if not isinstance(files, dict) or not files:
        raise ValueError("the trial sent no run files")
    total = 0
    for name, data in files.items():
        if not isinstance(name, str) or not _RUN_FILE.match(name) or name in (".", ".."):
            raise ValueError(f"the trial sent a file with a bad name: {str(name)[:80]!r}")
        if not isinstance(data, bytes):
            raise ValueError(f"the trial sent {name} as {type(data).__name__}, not bytes")
        total += len(data)
    if total > MAX_RUN_BYTES:
        raise ValueError(f"the trial sent {total} bytes, over the {MAX_RUN_BYTES} limit")
    dest.mkdir(parents=True)
    for name, data in files.items():
        (dest / name).write_bytes(data)
    return dest


def _inbox_class() -> Any:
    """The inbox actor class: ``put(number, message)`` from trials, ``take(number)`` by the driver."""
    import ray

    @ray.remote(num_cpus=0)
    class Inbox:
        def __init__(self) -> None:
            self.messages: dict[int, Any] = {}

        def put(self, number: int, message: Any) -> None:
            self.messages[int(number)] = message  # a trial that ran twice: the last run wins

        def take(self, number: int) -> Any:
            return self.messages.pop(int(number), None)

    return Inbox


def _searcher(job: dict[str, Any], **optuna_kwargs: Any) -> Any:
    """``OptunaSearch`` that publishes (or records the failure of) a trial before telling the study.

    Runs in the driver. ``outcomes`` collects ``(number, None | reason)`` per finished trial and
    ``nodes`` the Ray node each trial's last run came from. Its state is plain data (Tune pickles
    searchers into its experiment checkpoints).
    """
    import ray
    from ray.tune.search.optuna import OptunaSearch

    class PublishingOptunaSearch(OptunaSearch):
        def __init__(self) -> None:
            super().__init__(**optuna_kwargs)
            self.job = job
            self.numbers: dict[str, int] = {}
            self.outcomes: list[tuple[int, str | None]] = []
            self.nodes: dict[int, str] = {}

        def suggest(self, trial_id: str) -> Any:
            config = super().suggest(trial_id)
            if isinstance(config, dict) and TRIAL_NUMBER_KEY in config:
                self.numbers[trial_id] = int(config[TRIAL_NUMBER_KEY])
            return config

        def on_trial_result(self, trial_id: str, result: dict[str, Any]) -> None:
            if not result.get("failed") and math.isfinite(result.get("score", math.nan)):
                super().on_trial_result(trial_id, result)

        def on_trial_complete(self, trial_id: str, result: dict[str, Any] | None = None,
                              error: bool = False) -> None:
            number = self.numbers.get(trial_id)
            if number is None or trial_id in self._completed_trials:
                return super().on_trial_complete(trial_id, result, error)
            inbox = ray.get_actor(self.job["inbox"])
            message = ray.get(inbox.take.remote(number))
            if isinstance(message, dict) and isinstance(message.get("node"), str):
                self.nodes[number] = message["node"]
            reason = _publish(self.job, number, message, error)
            self.outcomes.append((number, reason))
            if reason is not None:
                _record_failure(self.job, number, reason)
                return super().on_trial_complete(trial_id, None, error=True)
            return super().on_trial_complete(trial_id, result, error=False)

    return PublishingOptunaSearch()


def _publish(job: dict[str, Any], number: int, message: Any, error: bool) -> str | None:
    """Publish a trial's run into the zoo (the driver's only zoo write); the failure reason or None."""
    from ..api import publish

    if error:
        return "the trial's Ray worker failed (its node died?) more often than Tune retries it"
    if isinstance(message, dict) and isinstance(message.get("failure"), str):
        return message["failure"]
    try:
        with tempfile.TemporaryDirectory(prefix="jumpstart-trial-") as tmp:
            run = _unpack_run(message, Path(tmp) / "run")
            publish(run, zoo=job["zoo"], replace_own_trials=job.get("study") is not None)
    except Exception as exc:  # a run the zoo refuses is this trial's failure, not the sweep's
        return f"{type(exc).__name__}: {exc}"
    return None


def _record_failure(job: dict[str, Any], number: int, reason: str) -> None:
    """The failure on the Optuna trial and as a failed row in the zoo (driver side)."""
    from ..errors import PolicyExists
    from ..registry.publish import record_failed_run

    _set_failure(job, number, reason)
    try:
        record_failed_run(job["zoo"], f"{job['algorithm']}/{job['dataset']}/trial-{number}",
                          hyperparameters=_trial_params(job, number), reason=reason, trial=number,
                          seed=job["seed"], search=job["search"], study=job.get("study"))
    except PolicyExists:
        pass  # a published row is never replaced by a failure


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
    max_failures: int = 3,
    nodes: dict[int, str] | None = None,
) -> tuple[list[int], list[tuple[int, str]]]:
    """Run ``n_trials`` more trials of the study on Ray Tune.

    Args:
        study_name: the Optuna study (already created) that ``OptunaSearch`` loads.
        storage: its RDB storage.
        sampler: the Optuna sampler (TPE or random).
        n_trials: trials to run.
        space: define-by-run function ``(optuna trial) -> {"_trial_number": n}``.
        job: what every trial trains (algorithm, dataset, steps, epochs, d3rlpy_kwargs, seed,
            search, protocol, zoo, study, device).
        address: a Ray cluster address; None starts a local Ray.
        num_cpus: CPUs of the local Ray (ignored with ``address``).
        progress: callable ``(number, score | None)`` called as each trial ends.
        max_failures: restarts of a trial whose worker or node died.
        nodes: filled with ``{trial number: Ray node id}`` of each finished trial's last run.

    Returns:
        ``(completed trial numbers, [(failed trial number, reason), ...])``.

    Raises:
        InvalidOption: a malformed, unreachable or ``ray://`` address.
    """
    import os

    import ray
    from ray import tune
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    from .. import paths
    from ..errors import InvalidOption
    from ..ray_cluster import ADDRESS_FORMS, check_address, connected

    if address is not None:
        check_address(address, reachable=False)
        if address.strip().startswith("ray://"):
            raise InvalidOption("ray-address", address, [f for f in ADDRESS_FORMS if "ray://" not in f],
                                reason="under Ray Client Tune's driver, which publishes the "
                                       "trials, would run on the head node; run the sweep on a "
                                       "cluster node")
    job = {**job, "storage_url": storage.url, "study_name": study_name,
           "inbox": f"jumpstart-sweep-inbox-{uuid.uuid4().hex}"}
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # Tune's legacy reporter honours verbose=0
    with connected(address, num_cpus=num_cpus):
        here = ray.get_runtime_context().get_node_id()
        inbox = _inbox_class().options(  # noqa: F841 (kept alive for the sweep)
            name=job["inbox"], scheduling_strategy=NodeAffinitySchedulingStrategy(here, soft=False)
        ).remote()
        search = _searcher(job, space=space, metric="score", mode="max", sampler=sampler,
                           study_name=study_name, storage=storage)
        callbacks = [_ProgressCallback(progress)] if progress is not None else []
        results_dir = Path(paths.zoo_home()) / "ray_results"
        results_dir.mkdir(parents=True, exist_ok=True)
        # Trials get what they train, never where the zoo or the study lives.
        worker_job = {k: v for k, v in job.items() if k not in ("zoo", "storage_url")}
        tuner = tune.Tuner(
            tune.with_resources(tune.with_parameters(_ray_trial, job=worker_job),
                                {"cpu": 1, **({"gpu": 1} if _trial_device(job) != "cpu:0" else {})}),
            tune_config=tune.TuneConfig(search_alg=search, num_samples=n_trials),
            run_config=tune.RunConfig(name=re.sub(r"[^A-Za-z0-9_.-]+", "_", study_name),
                                      storage_path=str(results_dir), verbose=0,
                                      callbacks=callbacks,
                                      failure_config=tune.FailureConfig(max_failures=max_failures)),
        )
        tuner.fit()
        ray.kill(inbox)
    if nodes is not None:
        nodes.update(search.nodes)
    completed = sorted(n for n, reason in search.outcomes if reason is None)
    failed = sorted((n, reason) for n, reason in search.outcomes if reason is not None)
    return completed, failed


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

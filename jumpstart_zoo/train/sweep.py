"""Hyperparameter sweeps with Optuna (TPE or random search), resumable from an RDB storage.

The study lives in an Optuna RDB storage (SQLite by default: ``$JUMPSTART_ZOO_HOME/sweeps.db``),
so a sweep can be killed and rerun: the rerun loads the study, settles trials the kill left
``RUNNING`` (completed from the zoo if the policy was published before the kill, else marked
failed), and runs trials until ``trials`` have finished. Optuna assigns trial numbers, so no
number is used twice; each finished trial is published as ``<algo>/<dataset>/trial-<number>``
with its normalized score as the objective. A trial that crashes or diverges is recorded as
failed in the study and in the manifest (``status="failed"``) and the sweep goes on. A sampled
``action_horizon > chunk_size`` or ``inference_steps > diffusion_steps`` (the study's ranges
are independent) is clamped at training, as the study did, never resampled: the artifact and
the manifest record the value used (:func:`~.hyperparameters.clamp_chunking`).

``executor="local"`` runs trials one after another in this process; ``executor="ray"`` runs them
as Ray Tune trials sampled by ``OptunaSearch`` over the same study (see :mod:`.ray_sweep`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .. import catalog, search_spaces
from ..errors import InvalidOption
from ..paths import zoo_home
from .hyperparameters import HyperparameterError, validate

__all__ = ["SweepReport", "default_storage", "open_storage", "run_trial", "suggest", "sweep"]

SEARCHES = ("tpe", "random")
EXECUTORS = ("local", "ray")


@dataclass
class SweepReport:
    """What a sweep call did.

    Attributes:
        study_name: the Optuna study.
        completed: trial numbers published by this call.
        failed: ``(trial number, reason)`` of trials that failed in this call.
        recovered: trial numbers left RUNNING by an earlier, killed call and settled now.
        best: ``(policy id, normalized score)`` of the best trial so far, if any.
        nodes: Ray executor: ``{trial number: Ray node id}`` of the run each trial ended with.
    """

    study_name: str
    completed: list[int] = field(default_factory=list)
    failed: list[tuple[int, str]] = field(default_factory=list)
    recovered: list[int] = field(default_factory=list)
    best: tuple[str, float] | None = None
    nodes: dict[int, str] = field(default_factory=dict)


def default_storage() -> str:
    """``sqlite:///$JUMPSTART_ZOO_HOME/sweeps.db``."""
    path = zoo_home() / "sweeps.db"
    path.parent.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{path}"


def open_storage(url: str, engine_kwargs: dict[str, Any] | None = None) -> Any:
    """An Optuna RDB storage, tolerating another process that creates the schema at the same time.

    Two sweeps started together on a fresh SQLite file race on Optuna's version table.
    """
    import optuna
    import sqlalchemy.exc

    try:
        return optuna.storages.RDBStorage(url, engine_kwargs=engine_kwargs)
    except sqlalchemy.exc.IntegrityError:  # the other process won: the schema exists now
        return optuna.storages.RDBStorage(url, engine_kwargs=engine_kwargs)


def suggest(trial: Any, algorithm: str, action_kind: str) -> dict[str, Any]:
    """Sample one configuration from the study's search space with an Optuna trial."""
    out: dict[str, Any] = {}
    for p in search_spaces.params(algorithm, action_kind):
        name = p["name"]
        if p["dist"] == "categorical":
            out[name] = trial.suggest_categorical(name, p["choices"])
        elif p["dist"] == "int":
            out[name] = trial.suggest_int(name, int(p["low"]), int(p["high"]))
        else:
            out[name] = trial.suggest_float(name, float(p["low"]), float(p["high"]),
                                            log=p["dist"] == "loguniform")
    return out


@dataclass(frozen=True)
class DefineByRun:
    """Picklable define-by-run space for Ray's ``OptunaSearch``.

    Samples the study's space and passes the Optuna trial number on as ``_trial_number``.
    """

    algorithm: str
    action_kind: str

    def __call__(self, trial: Any) -> dict[str, Any]:
        suggest(trial, self.algorithm, self.action_kind)
        return {"_trial_number": trial.number}


def run_trial(algorithm: str, dataset: str, params: dict[str, Any], number: int, *,
              steps: int | None, epochs: int | None, d3rlpy_kwargs: dict[str, Any] | None,
              seed: int, search: str, protocol: str | None, zoo: str | Path | None,
              study: str | None = None, device: str | None = "cpu") -> float:
    """Train, evaluate and publish trial ``number`` as ``<algo>/<dataset>/trial-<number>``.

    Both executors run a trial through here. Returns its normalized score. ``study`` (see
    :func:`study_key`) is recorded with the trial; it may replace only that study's own row.

    Raises:
        RuntimeError: no evaluator plugin scored the run; whatever training raises.
    """
    from .pipeline import train_and_publish

    _, evaluation = train_and_publish(
        algorithm, dataset, hyperparameters=params, d3rlpy_kwargs=d3rlpy_kwargs, steps=steps,
        epochs=epochs, seed=seed, trial=number, search=search, study=study, protocol=protocol,
        zoo=zoo, show_progress=False, device=device)
    score = None if evaluation is None else evaluation.get("normalized_score")
    if score is None:
        raise RuntimeError("the run was not evaluated (no evaluator plugin installed)")
    return float(score)


def study_key(name: str, storage_url: str) -> str:
    """``<study name>@<12 hex of the storage URL's sha256>``: which study a trial came from.

    Two studies of one name in different storages number their trials independently, so the
    storage is part of the key (hashed: a URL may hold a password).
    """
    return f"{name}@{hashlib.sha256(storage_url.encode()).hexdigest()[:12]}"


def _owns(owner: str | None, row_search: str | None, key: str, search: str, legacy: bool) -> bool:
    """Whether a trial row belongs to the sweep ``key``.

    Rows of zoos written before the ``study`` column have no owner; a sweep under the default
    study name (``<algo>/<dataset>/<search>``, the only name those versions used by default)
    adopts such rows of its own search.
    """
    return owner == key or (legacy and owner is None and row_search == search)


def _check_trial_owner(zoo: Any, algorithm: str, dataset: str, key: str, search: str,
                       legacy: bool) -> None:
    """Refuse a sweep whose trial ids another study (or a run outside any sweep) already holds.

    Trial ids are unique per zoo.

    Raises:
        PolicyExists: names the first such id and the study that owns it.
    """
    import pyarrow.compute as pc

    from ..errors import PolicyExists
    from ..registry.registry import Registry

    reg = Registry(zoo)
    table = reg.manifest()
    mine = pc.and_(pc.equal(table.column("algorithm"), algorithm),
                   pc.equal(table.column("dataset"), dataset))
    trials = table.filter(pc.and_(mine, pc.equal(table.column("selector_kind"), "trial")))
    for pid, owner, row_search in zip(trials.column("policy_id").to_pylist(),
                                      trials.column("study").to_pylist(),
                                      trials.column("search").to_pylist(), strict=True):
        if not _owns(owner, row_search, key, search, legacy):
            holder = (repr(owner) if owner else "a run with no recorded study (published "
                      "outside a sweep, or by an older version)")
            raise PolicyExists(pid, reg.url, f"its trial ids are taken by {holder}, not study "
                                             f"{key!r}: continue that study (same --search, "
                                             "--storage and study name) or sweep into another zoo")


def _settle_stale(study: Any, storage: Any, algorithm: str, dataset: str, zoo: Any,
                  report: SweepReport, key: str, search: str, legacy: bool) -> None:
    """Trials left RUNNING by a killed sweep: complete them from the zoo, or mark them failed."""
    import optuna

    from ..registry.registry import Registry

    reg = Registry(zoo)
    for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        pid = f"{algorithm}/{dataset}/trial-{t.number}"
        try:
            row = reg.resolve(pid)
            mine = _owns(row.get("study"), row.get("search"), key, search, legacy)
            score = row["normalized_score"] if mine else None
        except LookupError:
            row, score = None, None
        if row is not None and score is not None:
            storage.set_trial_state_values(t._trial_id, optuna.trial.TrialState.COMPLETE, [score])
        else:
            storage.set_trial_user_attr(t._trial_id, "failure", "interrupted (sweep was killed)")
            storage.set_trial_state_values(t._trial_id, optuna.trial.TrialState.FAIL)
        report.recovered.append(t.number)


def sweep(
    algorithm: str,
    dataset: str,
    *,
    trials: int,
    search: str = "tpe",
    seed: int = 0,
    storage: str | None = None,
    study_name: str | None = None,
    steps: int | None = None,
    epochs: int | None = None,
    d3rlpy_kwargs: dict[str, Any] | None = None,
    protocol: str | None = None,
    zoo: str | Path | None = None,
    progress: bool = True,
    executor: str = "local",
    initial: list[dict[str, Any]] | None = None,
    ray_address: str | None = None,
    ray_num_cpus: int | None = None,
    device: str | None = "cpu",
) -> SweepReport:
    """Run (or resume) a sweep until ``trials`` trials have finished (completed or failed).

    Args:
        algorithm: study algorithm.
        dataset: catalog dataset.
        trials: finished trials (completed or failed) to reach.
        search: ``tpe`` or ``random`` (Optuna sampler, seeded with ``seed``).
        seed: sampler seed and every trial's training seed.
        storage: Optuna RDB URL (default :func:`default_storage`).
        study_name: default ``<algo>/<dataset>/<search>``.
        steps: gradient steps per trial (default: the study's budget).
        epochs: epochs per trial instead of ``steps``.
        d3rlpy_kwargs: fixed d3rlpy settings (e.g. ``batch_size``).
        protocol: evaluation protocol (file, name or id; default the study's).
        zoo: where trials are published (default zoo).
        progress: show the sweep's progress bar.
        executor: ``"local"`` (trials in this process) or ``"ray"`` (Ray Tune + OptunaSearch).
        ray_address: Ray cluster address for ``executor="ray"`` (``auto`` or the head's
            ``<host>:<port>``); None starts a local Ray.
        ray_num_cpus: CPUs of that local Ray (default: all).
        device: where every trial trains (``cpu``, ``cuda``, ``cuda:N``, ``auto``; see
            :func:`~jumpstart_zoo.devices.resolve_device`), checked before any trial runs.
        initial: configurations to evaluate first (Optuna ``enqueue_trial``, only while the
            study has no trials), e.g. a known-good default; validated before anything runs.

    Raises:
        UnknownAlgorithm, DatasetNotFound, DeviceError, ValueError: bad input, before any
            trial runs.
        InvalidOption: an unknown search or executor, or a malformed or unreachable Ray
            address (:func:`jumpstart_zoo.ray_cluster.check_address`).
    """
    import optuna
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from ..devices import resolve_device
    from ..registry.publish import record_failed_run

    device = resolve_device(device)
    entry = catalog.get(dataset)
    if search not in SEARCHES:
        raise InvalidOption("search", search, SEARCHES)
    if executor not in EXECUTORS:
        raise InvalidOption("executor", executor, EXECUTORS)
    if ray_address is not None and executor != "ray":
        raise InvalidOption("executor", executor, ["ray"], reason="a Ray address needs executor 'ray'")
    if ray_address is not None:
        from ..ray_cluster import check_address

        ray_address = check_address(ray_address)  # malformed or unreachable: before anything runs
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    search_spaces.params(algorithm, entry.action_space)  # UnknownAlgorithm before anything
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    sampler = (optuna.samplers.TPESampler(seed=seed) if search == "tpe"
               else optuna.samplers.RandomSampler(seed=seed))
    name = study_name or f"{algorithm}/{entry.dataset}/{search}"
    url = storage or default_storage()
    # SQLite: wait for other writers (parallel sweeps share one file) instead of failing at 5 s.
    engine = {"connect_args": {"timeout": 120}} if url.startswith("sqlite") else None
    rdb = open_storage(url, engine)
    study = optuna.create_study(study_name=name, storage=rdb, sampler=sampler,
                                direction="maximize", load_if_exists=True)
    report = SweepReport(study_name=name)
    key = study_key(name, url)
    legacy = study_name is None
    _check_trial_owner(zoo, algorithm, entry.dataset, key, search, legacy)
    _settle_stale(study, rdb, algorithm, entry.dataset, zoo, report, key, search, legacy)
    if initial and not study.get_trials(deepcopy=False):
        for params in initial:
            validate(algorithm, entry.action_space, params)
            study.enqueue_trial(params)
    finished_states = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL)

    def n_finished() -> int:
        return len(study.get_trials(deepcopy=False, states=finished_states))

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  disable=not progress) as bar:
        task = bar.add_task(f"sweep {name}", total=trials, completed=min(n_finished(), trials))
        if executor == "ray" and n_finished() < trials:
            from .ray_sweep import run_ray_trials

            def on_trial(number: int, score: float | None) -> None:
                bar.advance(task)

            job = {"algorithm": algorithm, "dataset": entry.dataset, "steps": steps,
                   "epochs": epochs, "d3rlpy_kwargs": d3rlpy_kwargs, "seed": seed,
                   "search": search, "protocol": _absolute(protocol), "zoo": _absolute(zoo),
                   "study": key, "device": device}
            report.completed, report.failed = run_ray_trials(
                study_name=name, storage=rdb, sampler=sampler,
                space=DefineByRun(algorithm, entry.action_space),
                n_trials=trials - n_finished(), job=job, address=ray_address,
                num_cpus=ray_num_cpus, progress=on_trial, nodes=report.nodes)
        while executor == "local" and n_finished() < trials:
            trial = study.ask()
            # Chunking values past their bound are clamped at training (clamp_chunking), as the
            # study did; the trial keeps its sampled values and the artifact records the used ones.
            params = suggest(trial, algorithm, entry.action_space)
            pid = f"{algorithm}/{entry.dataset}/trial-{trial.number}"
            try:
                score = run_trial(algorithm, entry.dataset, params, trial.number, steps=steps,
                                  epochs=epochs, d3rlpy_kwargs=d3rlpy_kwargs, seed=seed,
                                  search=search, protocol=protocol, zoo=zoo, study=key,
                                  device=device)
                study.tell(trial, score)
                report.completed.append(trial.number)
            except (HyperparameterError, KeyboardInterrupt):
                raise
            except Exception as exc:  # a crashed or diverged trial is recorded; the sweep goes on
                reason = f"{type(exc).__name__}: {exc}"
                trial.set_user_attr("failure", reason[:2000])
                study.tell(trial, state=optuna.trial.TrialState.FAIL)
                record_failed_run(zoo, pid, hyperparameters=params, reason=reason,
                                  trial=trial.number, seed=seed, search=search, study=key)
                report.failed.append((trial.number, reason))
            best = _best(study, algorithm, entry.dataset)
            report.best = best
            bar.update(task, completed=min(n_finished(), trials),
                       description=f"sweep {name}" + (f" (best {best[1]:.3f})" if best else ""))
    report.best = _best(study, algorithm, entry.dataset)
    return report


def _absolute(path: str | Path | None) -> str | None:
    """A local path made absolute (Ray trials run in their own working directory)."""
    if path is None or "://" in str(path) or not Path(path).exists():
        return None if path is None else str(path)
    return str(Path(path).resolve())


def _best(study: Any, algorithm: str, dataset: str) -> tuple[str, float] | None:
    import optuna

    done = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    if not done:
        return None
    top = max(done, key=lambda t: (t.value, -t.number))
    return f"{algorithm}/{dataset}/trial-{top.number}", float(top.value)

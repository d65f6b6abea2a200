"""Training commands: ``train``, ``sweep``, ``retrain-p95``, ``baseline`` and the ``demo``."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from .app import DeviceOpt, JsonOpt, ZooOpt, app, console, print_published

ModelOpt = Annotated[str | None, typer.Option("--model", help="ACT/VQ-BeT/Diffusion model size: "
                                              "study (default, the study's) | lerobot | small "
                                              "(CPU demo)")]


ScheduleOpt = Annotated[str | None, typer.Option("--schedule", help="LR schedule: the study "
                                                 "file's (default) | warmup-cosine | "
                                                 "study-chained (the study's chained "
                                                 "scheduler) | constant")]


def _fixed(batch_size: int | None, model: str | None,
           schedule: str | None = None) -> dict[str, Any] | None:
    """The run's fixed settings from ``--batch-size``, ``--model`` and ``--schedule``.

    Unset options keep the study's settings (``manifests/study/<algorithm>.json``).
    """
    from ..errors import InvalidOption
    from ..study_config import MODEL_PRESETS
    from ..train.schedules import SCHEDULE_KINDS

    if model == "default":  # the old name of LeRobot's sizes, recorded by earlier sweeps
        model = "lerobot"
    if model is not None and model not in MODEL_PRESETS:
        raise InvalidOption("--model", model, list(MODEL_PRESETS))
    if schedule is not None and schedule not in SCHEDULE_KINDS:
        raise InvalidOption("--schedule", schedule, list(SCHEDULE_KINDS))
    out = {k: v for k, v in (("batch_size", batch_size), ("model", model), ("schedule", schedule))
           if v}
    return out or None


def _load_params(config: Path | None, trial_params: str | None, algorithm: str) -> dict[str, Any]:
    """Hyperparameters from ``--config FILE`` (JSON or YAML) or ``--trial-params JSON``."""
    from ..errors import ArtifactError

    if config is not None and trial_params is not None:
        raise ArtifactError(str(config), "give --config or --trial-params, not both")
    if trial_params is not None:
        try:
            doc = json.loads(trial_params)
        except json.JSONDecodeError as exc:
            raise ArtifactError("--trial-params", f"not JSON: {exc}") from None
    elif config is not None:
        import yaml

        try:
            doc = yaml.safe_load(config.read_text())
        except (OSError, yaml.YAMLError) as exc:
            raise ArtifactError(str(config), f"unreadable config: {exc}") from None
    else:
        return {}
    if not isinstance(doc, dict):
        raise ArtifactError(str(config or "--trial-params"), "expected a mapping of hyperparameters")
    if "hyperparameters" in doc:  # {"algorithm": ..., "hyperparameters": {...}}
        if doc.get("algorithm", algorithm) != algorithm:
            raise ArtifactError(str(config), f"the config is for {doc['algorithm']}, not {algorithm}")
        doc = doc["hyperparameters"]
    return dict(doc)


@app.command("train")
def train_cmd(
    algorithm: Annotated[str, typer.Option("--algorithm", "-a")],
    dataset: Annotated[str, typer.Option("--dataset", "-d")],
    config: Annotated[Path | None, typer.Option("--config", help="JSON/YAML hyperparameters.")] = None,
    trial_params: Annotated[str | None, typer.Option("--trial-params", help="JSON hyperparameters.")] = None,
    steps: Annotated[int | None, typer.Option("--steps", help="Gradient steps (default: the "
                                              "study's budget).")] = None,
    epochs: Annotated[int | None, typer.Option("--epochs")] = None,
    batch_size: Annotated[int | None, typer.Option("--batch-size")] = None,
    model: ModelOpt = None,
    schedule: ScheduleOpt = None,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    trial: Annotated[int | None, typer.Option("--trial", help="Publish as trial-<n> (default: "
                                              "seed-<seed>).")] = None,
    protocol: Annotated[str | None, typer.Option("--protocol", help="Evaluation protocol "
                                                 "(default: the study's).")] = None,
    no_eval: Annotated[bool, typer.Option("--no-eval")] = False,
    zoo: Annotated[str | None, typer.Option("--zoo", "-z")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite")] = False,
    device: DeviceOpt = "cpu",
    as_json: JsonOpt = False,
) -> None:
    """Train one run, evaluate it with the harness, publish it.

    Example: jumpstart-zoo train --algorithm iql --dataset demo-invertedpendulum-expert --steps 2000
    """
    from ..train.pipeline import train_and_publish

    params = _load_params(config, trial_params, algorithm)
    kwargs = _fixed(batch_size, model, schedule)
    pid, evaluation = train_and_publish(
        algorithm, dataset, hyperparameters=params, d3rlpy_kwargs=kwargs, steps=steps,
        epochs=epochs, seed=seed, trial=trial, protocol=protocol, evaluate=not no_eval, zoo=zoo,
        overwrite=overwrite, show_progress=not as_json, device=device)
    score = None if evaluation is None else evaluation.get("normalized_score")
    if as_json:
        sys.stdout.write(json.dumps({"policy_id": pid, "normalized_score": score}) + "\n")
    else:
        console.print(f"published {pid}" + ("" if score is None else f" (normalized score {score:.3f})"))


@app.command("sweep")
def sweep_cmd(
    algorithm: Annotated[str, typer.Option("--algorithm", "-a")],
    dataset: Annotated[str, typer.Option("--dataset", "-d")],
    trials: Annotated[int, typer.Option("--trials", "-n")] = 50,
    search: Annotated[str, typer.Option("--search", help="tpe | random")] = "tpe",
    executor: Annotated[str, typer.Option("--executor",
                                          help="local | ray (Ray Tune + OptunaSearch)")] = "local",
    ray_address: Annotated[str | None, typer.Option("--ray-address", help="Ray cluster address "
                                                    "(default: start a local Ray)")] = None,
    ray_cpus: Annotated[int | None, typer.Option("--ray-cpus", help="CPUs of the local Ray")] = None,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    storage: Annotated[str | None, typer.Option("--storage", help="Optuna RDB URL (default "
                                                "sqlite:///$JUMPSTART_ZOO_HOME/sweeps.db).")] = None,
    steps: Annotated[int | None, typer.Option("--steps")] = None,
    epochs: Annotated[int | None, typer.Option("--epochs")] = None,
    batch_size: Annotated[int | None, typer.Option("--batch-size")] = None,
    model: ModelOpt = None,
    schedule: ScheduleOpt = None,
    protocol: Annotated[str | None, typer.Option("--protocol")] = None,
    zoo: Annotated[str | None, typer.Option("--zoo", "-z")] = None,
    device: DeviceOpt = "cpu",
    as_json: JsonOpt = False,
) -> None:
    """Tune an algorithm on a dataset (Optuna TPE or random search); resumable.

    Example: jumpstart-zoo sweep -a cql -d demo-invertedpendulum-expert --trials 50 --search tpe
    """
    from ..train.sweep import sweep

    report = sweep(algorithm, dataset, trials=trials, search=search, seed=seed, storage=storage,
                   executor=executor, ray_address=ray_address, ray_num_cpus=ray_cpus,
                   steps=steps, epochs=epochs,
                   d3rlpy_kwargs=_fixed(batch_size, model, schedule),
                   protocol=protocol, zoo=zoo, progress=not as_json, device=device)
    doc = {"study": report.study_name, "completed": report.completed, "failed": report.failed,
           "recovered": report.recovered, "best": report.best}
    if as_json:
        sys.stdout.write(json.dumps(doc) + "\n")
        return
    console.print(f"study {report.study_name}: {len(report.completed)} trials published, "
                  f"{len(report.failed)} failed, {len(report.recovered)} recovered from a kill")
    if report.best:
        console.print(f"best: {report.best[0]} (normalized score {report.best[1]:.3f})")


@app.command("retrain-p95")
def retrain_cmd(
    algorithm: Annotated[str, typer.Option("--algorithm", "-a")],
    dataset: Annotated[str, typer.Option("--dataset", "-d")],
    seeds: Annotated[int, typer.Option("--seeds")] = 5,
    steps: Annotated[int | None, typer.Option("--steps")] = None,
    epochs: Annotated[int | None, typer.Option("--epochs")] = None,
    protocol: Annotated[str | None, typer.Option("--protocol")] = None,
    zoo: Annotated[str | None, typer.Option("--zoo", "-z")] = None,
    device: DeviceOpt = "cpu",
    with_video: Annotated[bool, typer.Option("--with-video", help="Attach a short preview.mp4 "
                                             "of each seed's first protocol episode.")] = False,
    as_json: JsonOpt = False,
) -> None:
    """Retrain the 95th-percentile trial over 5 seeds; publish seed-0..4, alias p95 and best.

    Example: jumpstart-zoo retrain-p95 -a iql -d demo-invertedpendulum-expert --steps 2000
    """
    from ..train.baselines import retrain_p95

    ids = retrain_p95(algorithm, dataset, seeds=seeds, steps=steps, epochs=epochs,
                      protocol=protocol, zoo=zoo, show_progress=not as_json, device=device,
                      with_video=with_video)
    print_published(ids, as_json)


@app.command("baseline")
def baseline_cmd(
    target: Annotated[str, typer.Argument(help="<algorithm>/<dataset>, e.g. iql/antmaze-large-play")],
    zoo: ZooOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """The strong baseline of an algorithm on a dataset: configuration, scores, load/retrain.

    Example: jumpstart-zoo baseline iql/antmaze-large-play
    """
    from ..train.baselines import baseline

    doc = baseline(target, zoo=zoo)
    if as_json:
        sys.stdout.write(json.dumps(doc, indent=1) + "\n")
        return
    console.print(f"[bold]{doc['baseline']}[/bold] → {doc['policy_id']}")
    mean = "—" if doc["score_mean"] is None else f"{doc['score_mean']:.3f} ± {doc['score_std']:.3f}"
    console.print(f"  normalized score over {len(doc['seed_scores'])} seeds: {mean}")
    console.print("  hyperparameters: " + json.dumps(doc["hyperparameters"], sort_keys=True))
    console.print(f"  load:    {doc['load']}")
    console.print(f"  retrain: {doc['retrain']}")


@app.command("demo")
def demo_cmd(
    out: Annotated[Path | None, typer.Option("--out", help="Where to write the demo's "
                                             "outputs (default $JUMPSTART_ZOO_HOME).")] = None,
    quick: Annotated[bool, typer.Option("--quick", help="Smoke run: one 5-step trial per sweep "
                                        "except BC on the correctness-bar datasets.")] = False,
) -> None:
    """The main job: generate the demo datasets, sweep every algorithm, retrain p95, leaderboard."""
    from ..demo import run_demo

    run_demo(out, quick=quick)

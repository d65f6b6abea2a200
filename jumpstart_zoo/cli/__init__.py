"""``jumpstart-zoo``: a thin typer layer over the library.

Examples:
    jumpstart-zoo list --algorithm iql --dataset 'antmaze-*' --sort score --top 10
    jumpstart-zoo info iql/antmaze-large-play/trial-42 --json
    jumpstart-zoo publish runs/iql-0 --zoo ./zoo --alias best
    jumpstart-zoo import-jumpstart --db all_results.db --files d3/ --zoo ./zoo
    jumpstart-zoo demo
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ..devices import DEVICE_HELP
from ..errors import JumpStartZooError

__all__ = ["app", "main", "run_app", "EXIT_CODES"]

app = typer.Typer(name="jumpstart-zoo", no_args_is_help=True, add_completion=False,
                  help="Find, inspect, publish and import JumpStart Zoo policies.")
console = Console()
err_console = Console(stderr=True)


def _add_subcommands() -> None:
    from . import hparams  # noqa: F401  (registers analyze sensitivity|defaults)
    from .analyze import analyze_app
    from .recommend import register

    app.add_typer(analyze_app, name="analyze")
    register(app)
    _add_plugin_commands()


#: Entry-point group of packages that add commands (e.g. ``serve`` from ``jumpstart_site``):
#: each entry is a function called with the typer app; this package imports none of them.
COMMANDS_GROUP = "jumpstart_zoo.commands"


def _add_plugin_commands() -> None:
    """Let installed packages register extra commands through :data:`COMMANDS_GROUP`."""
    from importlib.metadata import entry_points

    for ep in sorted(entry_points(group=COMMANDS_GROUP), key=lambda e: e.name):
        try:
            register = ep.load()
        except ImportError as exc:  # a broken plugin must not take the core commands down
            import warnings

            warnings.warn(f"jumpstart-zoo: commands of '{ep.name}' not loaded: {exc}", stacklevel=1)
            continue
        register(app)

ZooOpt = Annotated[str | None, typer.Option("--zoo", "-z", help="Zoo folder or hf://org/name "
                                             "(default: $JUMPSTART_ZOO_HOME/zoo).")]
RevisionOpt = Annotated[str | None, typer.Option("--revision", help="Revision: of an hf:// zoo a "
                                                 "branch, tag or commit; of a local zoo a table "
                                                 "version of its manifest (0, 1, ...).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Machine-readable JSON on stdout.")]
DeviceOpt = Annotated[str, typer.Option("--device", help=DEVICE_HELP + ".")]

#: One table from exception type to exit code; the message is the exception's own.
EXIT_CODES: list[tuple[type[BaseException], int]] = [
    (JumpStartZooError, 2),
    (FileNotFoundError, 2),
    (FileExistsError, 2),       # e.g. --zoo or --mcap under a path that is a file
    (NotADirectoryError, 2),
    (IsADirectoryError, 2),
    (PermissionError, 2),
]


def _jsonable(v: Any) -> Any:
    if hasattr(v, "isoformat"):
        return v.isoformat()
    if isinstance(v, float) and v != v:
        return None
    if hasattr(v, "tolist"):
        return v.tolist()
    return v


def _print_published(ids: list[str], as_json: bool) -> None:
    if as_json:
        sys.stdout.write(json.dumps(ids) + "\n")
    else:
        for pid in ids:
            console.print(f"published {pid}")


_CONTROL = dict.fromkeys([*range(0x20), 0x7F], "?")


def _text(v: Any) -> str:
    """Data shown on the terminal: control characters replaced, rich markup escaped."""
    return escape(str(v).translate(_CONTROL))


def _cell(v: Any, digits: int | None = None) -> str:
    """A table cell: '—' for missing values, floats to ``digits`` places, text made inert."""
    if v is None or (isinstance(v, float) and v != v):
        return "—"
    if digits is not None and isinstance(v, (int, float)):
        return f"{v:.{digits}f}"
    return _text(v)


@app.command("list")
def list_cmd(
    zoo: ZooOpt = None,
    revision: RevisionOpt = None,
    algorithm: Annotated[list[str] | None, typer.Option("--algorithm", "-a",
                         help="Algorithm or fnmatch pattern; repeatable.")] = None,
    dataset: Annotated[list[str] | None, typer.Option("--dataset", "-d",
                       help="Dataset short name or pattern ('antmaze-*'); repeatable.")] = None,
    collection: Annotated[list[str] | None, typer.Option("--collection", "-c")] = None,
    expert_source: Annotated[list[str] | None, typer.Option("--expert-source")] = None,
    min_score: Annotated[float | None, typer.Option("--min-score")] = None,
    max_score: Annotated[float | None, typer.Option("--max-score")] = None,
    sort: Annotated[str, typer.Option("--sort", help="score, return, created, id, trial, "
                                      "seed, or a manifest column.")] = "score",
    ascending: Annotated[bool, typer.Option("--ascending")] = False,
    top: Annotated[int | None, typer.Option("--top", "-n")] = None,
    as_json: JsonOpt = False,
) -> None:
    """List published policies.

    Example: jumpstart-zoo list --algorithm iql --dataset antmaze-large-play --sort score
    """
    from ..api import list_policies

    df = list_policies(zoo=zoo, revision=revision, algorithm=algorithm, dataset=dataset,
                       collection=collection, expert_source=expert_source, min_score=min_score,
                       max_score=max_score, sort=sort, ascending=ascending, top=top)
    if as_json:
        rows = [{k: _jsonable(v) for k, v in r.items()} for r in df.to_dict(orient="records")]
        sys.stdout.write(json.dumps(rows, indent=1) + "\n")
        return
    table = Table(title=f"{len(df)} policies", show_lines=False)
    for col in ("policy_id", "collection", "expert_source", "normalized_score", "return_mean",
                "protocol_id", "aliases"):
        table.add_column(col)
    for r in df.itertuples(index=False):
        table.add_row(_cell(r.policy_id), _cell(r.collection), _cell(r.expert_source),
                      _cell(r.normalized_score, 3), _cell(r.return_mean, 1), _cell(r.protocol_id),
                      _text(",".join(r.aliases)) if r.aliases is not None else "")
    console.print(table)


@app.command("info")
def info_cmd(policy_id: Annotated[str, typer.Argument(help="e.g. iql/antmaze-large-play/trial-42")],
             zoo: ZooOpt = None, revision: RevisionOpt = None, as_json: JsonOpt = False) -> None:
    """Show a policy's config, provenance, scores and files (all verified).

    Example: jumpstart-zoo info iql/antmaze-large-play/best --json
    """
    from ..api import info
    from ..paths import policy_videos

    card = info(policy_id, zoo=zoo, revision=revision)
    videos = list(dict.fromkeys(v for pid in (card.policy_id, card.requested.split("@")[0])
                                for v in policy_videos(card.zoo, pid)))
    if as_json:
        doc = {**card.to_dict(), "videos": [str(v) for v in videos]}
        sys.stdout.write(json.dumps(doc, indent=1, default=str) + "\n")
        return
    row = card.row
    console.print(f"[bold]{_text(card.policy_id)}[/bold]  ({_text(card.zoo)})")
    if card.requested != card.policy_id:
        console.print(f"  resolved from {_text(card.requested)}")
    for key in ("collection", "expert_source", "minari_id", "backend", "trial", "seed",
                "aliases", "normalized_score", "return_mean", "protocol_id", "gradient_steps",
                "created_at"):
        console.print(f"  {key}: {_text(row.get(key))}")
    console.print("  hyperparameters: " + _text(json.dumps(card.config["hyperparameters"],
                                                           sort_keys=True)))
    console.print(f"  dataset sha256: {_text(card.provenance['dataset'].get('sha256'))}")
    console.print("  libraries: " + _text(", ".join(f"{k}={v}" for k, v in
                                                    card.provenance["libraries"].items())))
    files = Table("file", "sha256", "bytes")
    for f in card.files:
        files.add_row(_text(f["name"]), _text(f["sha256"][:16]) + "…", str(f["size"]))
    console.print(files)
    for v in videos:
        console.print(f"  video: {_text(str(v))}")
    for f in card.files:
        if f["name"] == "preview.mp4":
            console.print(f"  preview: {_text(f['path'])}")


@app.command("publish")
def publish_cmd(
    run_dirs: Annotated[list[Path], typer.Argument(help="Run directories (model.safetensors, "
                                                    "config.json, provenance.json).")],
    zoo: Annotated[str | None, typer.Option("--zoo", "-z", help="Local zoo folder.")] = None,
    policy_id: Annotated[str | None, typer.Option("--id", help="Explicit id (one run).")] = None,
    alias: Annotated[list[str] | None, typer.Option("--alias", help="best / p95; repeatable.")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite")] = False,
    no_verify: Annotated[bool, typer.Option("--no-verify", help="Skip rebuilding the policy.")] = False,
    with_video: Annotated[bool, typer.Option("--with-video", help="Render a few seconds of the "
                                             "protocol's first episode and publish it as the "
                                             "artifact's preview.mp4.")] = False,
    preview: Annotated[Path | None, typer.Option("--preview", help="An MP4 to publish as the "
                                                 "artifact's preview.mp4 (one run).")] = None,
    protocol: Annotated[str | None, typer.Option("--protocol", help="Protocol of the preview's "
                                                 "episode (default: the study's).")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Publish run directories into a zoo, atomically.

    Example: jumpstart-zoo publish runs/iql-3 --zoo ./zoo --alias best --with-video
    """
    from ..api import publish

    ids = publish(run_dirs, zoo=zoo, policy_id=policy_id, aliases=alias or (), overwrite=overwrite,
                  verify=not no_verify, with_video=with_video, preview=preview, protocol=protocol)
    _print_published(ids, as_json)


@app.command("compact")
def compact_cmd(
    zoo: Annotated[str | None, typer.Option("--zoo", "-z", help="Local zoo folder.")] = None,
    vacuum_hours: Annotated[float | None, typer.Option("--vacuum-hours", help="Also delete data "
                                                       "files no version newer than this many "
                                                       "hours needs (older revisions stop being "
                                                       "readable).")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Compact a local zoo's manifest (~1 MiB files by id) and refresh manifests/policies.parquet.

    Example: jumpstart-zoo compact --zoo ./zoo
    """
    from ..manifest.delta import log_for
    from ..manifest.migrate import writable_log
    from ..manifest.store import zoo_lock
    from ..paths import default_zoo

    root = Path(zoo) if zoo else default_zoo()
    if writable_log(root) is None:
        raise JumpStartZooError(f"zoo {root} has no Delta manifest to compact")
    with zoo_lock(root):
        report = log_for(root).compact(vacuum_hours=vacuum_hours)
    if as_json:
        sys.stdout.write(json.dumps(report) + "\n")
        return
    console.print(f"compacted {report['rows']} rows ({report['files_before']} files) into "
                  f"version {report['version']}; {report['vacuumed']} files vacuumed", markup=False)


@app.command("migrate")
def migrate_cmd(
    zoo: Annotated[str | None, typer.Option("--zoo", "-z", help="Local zoo folder.")] = None,
    as_json: JsonOpt = False,
) -> None:
    """Build the Delta manifest of a zoo written in the one-file format (once; idempotent).

    Example: jumpstart-zoo migrate --zoo ./zoo
    """
    from ..manifest.migrate import migrate
    from ..paths import default_zoo

    report = migrate(Path(zoo) if zoo else default_zoo())
    if as_json:
        sys.stdout.write(json.dumps(report) + "\n")
        return
    if report["migrated"]:
        console.print(f"migrated {report['rows']} rows to the Delta manifest (version "
                      f"{report['version']})", markup=False)
    else:
        console.print(f"already a Delta manifest ({report['rows']} rows, version "
                      f"{report['version']})", markup=False)


@app.command("import-jumpstart")
def import_cmd(
    db: Annotated[Path, typer.Option("--db", help="The release's all_results.db.")],
    files: Annotated[Path, typer.Option("--files", help="Folder file_path is relative to.")],
    zoo: Annotated[str | None, typer.Option("--zoo", "-z", help="Local zoo folder.")] = None,
    skip_bad: Annotated[bool, typer.Option("--skip-bad", help="Import good rows, report bad.")] = False,
    dt_target_return: Annotated[float | None, typer.Option("--dt-target-return")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite")] = False,
    batch_size: Annotated[int, typer.Option("--batch-size", min=1, help="Converted rows per "
                                            "manifest commit (memory and temp disk are "
                                            "bounded by one batch).")] = 256,
    resume: Annotated[bool, typer.Option("--resume/--no-resume", help="Skip rows the zoo "
                                         "already holds from the same release row.")] = True,
    as_json: JsonOpt = False,
) -> None:
    """Import the JumpStart release (.d3 files + SQLite) without unpickling code.

    Published a batch per manifest commit; a rerun after an interruption resumes.

    Example: jumpstart-zoo import-jumpstart --db all_results.db --files d3/ --zoo ./zoo
    """
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from ..importer.release import import_release

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=err_console,
                  transient=True) as prog:
        task = prog.add_task("importing .d3 files", total=None)

        def committed(r: Any) -> None:
            prog.update(task, description=f"importing .d3 files ({len(r.imported)} published "
                                          f"in {r.commits} commits)")

        report = import_release(db, files, zoo, skip_bad=skip_bad, dt_target_return=dt_target_return,
                                overwrite=overwrite, batch_size=batch_size, resume=resume,
                                progress=lambda d, t: prog.update(task, completed=d, total=t),
                                on_commit=committed)
    if as_json:
        sys.stdout.write(json.dumps({"imported": report.imported, "skipped": report.skipped,
                                     "already_imported": report.already_imported,
                                     "commits": report.commits,
                                     "ignored_tables": report.ignored_tables}) + "\n")
        return
    console.print(f"imported {len(report.imported)} policies in {report.commits} commits; "
                  f"{len(report.already_imported)} already imported (skipped)")
    for table, rowid, why in report.skipped:
        console.print(f"[yellow]skipped[/yellow] {escape(str(table))} rowid {rowid}: {escape(why)}")
    if report.ignored_tables:
        console.print("ignored tables: " + ", ".join(report.ignored_tables), markup=False)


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
    _print_published(ids, as_json)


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


def main() -> None:
    """Console-script entry point: typed errors become one-line messages and exit code 2."""
    run_app(app)


_add_subcommands()


def _one_line(text: str) -> str:
    """A message on one line (a wrapped library message must not spill onto a second)."""
    return " ".join(line.strip() for line in str(text).splitlines() if line.strip())


def _usage_line(exc: BaseException) -> tuple[str, int] | None:
    """``(message, exit code)`` of a click/typer usage error (typer bundles its own click)."""
    from typer.exceptions import TyperException

    kinds: tuple[type[BaseException], ...] = (TyperException,)
    try:
        import click

        kinds += (click.exceptions.ClickException,)
    except ImportError:  # pragma: no cover - typer may not need click
        pass
    if not isinstance(exc, kinds) or not hasattr(exc, "format_message"):
        return None
    message = _one_line(exc.format_message())
    ctx = getattr(exc, "ctx", None)
    if ctx is not None:
        message += f" (see '{ctx.command_path} --help')"
    return message, int(getattr(exc, "exit_code", 2))


def run_app(typer_app: typer.Typer) -> None:
    """Run a typer app; usage errors and :data:`EXIT_CODES` errors print one line and exit.

    A usage error (unknown flag, missing argument, a value of the wrong type) exits with
    click's code 2; the library's typed errors with their :data:`EXIT_CODES` code. Anything
    else is a bug and keeps its traceback.
    """
    from ..env_packages import quiet_banners

    quiet_banners()
    try:
        typer_app(standalone_mode=False)
    except typer.Exit as exc:
        raise SystemExit(exc.exit_code) from None
    except typer.Abort:
        raise SystemExit(1) from None
    except Exception as exc:  # map usage and typed errors to one line; let bugs show a traceback
        usage = _usage_line(exc)
        if usage is not None:
            err_console.print(f"[red]error:[/red] {escape(usage[0])}", highlight=False,
                              soft_wrap=True)
            raise SystemExit(usage[1]) from None
        for etype, code in EXIT_CODES:
            if isinstance(exc, etype):
                err_console.print(f"[red]error:[/red] {escape(_one_line(str(exc)))}", highlight=False,
                                  soft_wrap=True)
                raise SystemExit(code) from None
        raise

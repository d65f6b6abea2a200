"""Commands over a zoo: ``list``, ``info``, ``publish``, ``compact``, ``migrate``."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from ..errors import JumpStartZooError
from .app import JsonOpt, RevisionOpt, ZooOpt, app, cell, console, jsonable, print_published, text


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
        rows = [{k: jsonable(v) for k, v in r.items()} for r in df.to_dict(orient="records")]
        sys.stdout.write(json.dumps(rows, indent=1) + "\n")
        return
    table = Table(title=f"{len(df)} policies", show_lines=False)
    for col in ("policy_id", "collection", "expert_source", "normalized_score", "return_mean",
                "protocol_id", "aliases"):
        table.add_column(col)
    for r in df.itertuples(index=False):
        table.add_row(cell(r.policy_id), cell(r.collection), cell(r.expert_source),
                      cell(r.normalized_score, 3), cell(r.return_mean, 1), cell(r.protocol_id),
                      text(",".join(r.aliases)) if r.aliases is not None else "")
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
    console.print(f"[bold]{text(card.policy_id)}[/bold]  ({text(card.zoo)})")
    if card.requested != card.policy_id:
        console.print(f"  resolved from {text(card.requested)}")
    for key in ("collection", "expert_source", "minari_id", "backend", "trial", "seed",
                "aliases", "normalized_score", "return_mean", "protocol_id", "gradient_steps",
                "created_at"):
        console.print(f"  {key}: {text(row.get(key))}")
    console.print("  hyperparameters: " + text(json.dumps(card.config["hyperparameters"],
                                                           sort_keys=True)))
    console.print(f"  dataset sha256: {text(card.provenance['dataset'].get('sha256'))}")
    console.print("  libraries: " + text(", ".join(f"{k}={v}" for k, v in
                                                    card.provenance["libraries"].items())))
    files = Table("file", "sha256 (manifest)", "bytes", "verified")
    for f in card.files:
        files.add_row(text(f["name"]), text(f["sha256"][:16]) + "…", str(f["size"]),
                      "yes" if f["verified"] else "[red]NO[/red]")
    console.print(files)
    for f in card.files:
        if not f["verified"]:
            console.print(f"  [red]warning[/red]: {text(f['name'])} failed verification: "
                          f"{text(f['problem'])}", soft_wrap=True)
    for v in videos:
        console.print(f"  video: {text(str(v))}")
    for f in card.files:
        if f["name"] == "preview.mp4":
            console.print(f"  preview: {text(f['path'])}")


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
    print_published(ids, as_json)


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
        moved = (f"; {report['moved']} legacy folders moved to content-addressed ones"
                 if report["moved"] else "")
        console.print(f"migrated {report['rows']} rows to the Delta manifest (version "
                      f"{report['version']}){moved}", markup=False)
    else:
        console.print(f"already a Delta manifest ({report['rows']} rows, version "
                      f"{report['version']})", markup=False)

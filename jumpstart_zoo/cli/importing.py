"""``import-jumpstart``: the study's release (``.d3`` files + SQLite) into a zoo, in batches."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape

from .app import JsonOpt, app, console, err_console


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

"""The ``jumpstart-zoo`` typer app, its consoles, shared option aliases and output helpers.

Every command module (:mod:`.zoo`, :mod:`.importing`, :mod:`.training`, :mod:`.analyze`, ...)
registers on :data:`app`; :mod:`jumpstart_zoo.cli` imports them all and is the entry point.
"""

from __future__ import annotations

import json
import sys
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

from ..devices import DEVICE_HELP

__all__ = ["app", "console", "err_console", "ZooOpt", "RevisionOpt", "JsonOpt", "DeviceOpt",
           "jsonable", "print_published", "text", "cell"]

app = typer.Typer(name="jumpstart-zoo", no_args_is_help=True, add_completion=False,
                  help="Find, inspect, publish and import JumpStart Zoo policies.")

console = Console()

err_console = Console(stderr=True)


ZooOpt = Annotated[str | None, typer.Option("--zoo", "-z", help="Zoo folder or hf://org/name "
                                             "(default: $JUMPSTART_ZOO_HOME/zoo).")]


RevisionOpt = Annotated[str | None, typer.Option("--revision", help="Revision: of an hf:// zoo a "
                                                 "branch, tag or commit; of a local zoo a table "
                                                 "version of its manifest (0, 1, ...).")]


JsonOpt = Annotated[bool, typer.Option("--json", help="Machine-readable JSON on stdout.")]


DeviceOpt = Annotated[str, typer.Option("--device", help=DEVICE_HELP + ".")]


def jsonable(v: Any) -> Any:
    """A value JSON can hold: datetimes as ISO text, NaN as None, arrays as lists."""
    if hasattr(v, "isoformat"):
        return v.isoformat()
    if isinstance(v, float) and v != v:
        return None
    if hasattr(v, "tolist"):
        return v.tolist()
    return v


def print_published(ids: list[str], as_json: bool) -> None:
    """Print published ids, one per line, or as a JSON list."""
    if as_json:
        sys.stdout.write(json.dumps(ids) + "\n")
    else:
        for pid in ids:
            console.print(f"published {pid}")


_CONTROL = dict.fromkeys([*range(0x20), 0x7F], "?")


def text(v: Any) -> str:
    """Data shown on the terminal: control characters replaced, rich markup escaped."""
    return escape(str(v).translate(_CONTROL))


def cell(v: Any, digits: int | None = None) -> str:
    """A table cell: '—' for missing values, floats to ``digits`` places, text made inert."""
    if v is None or (isinstance(v, float) and v != v):
        return "—"
    if digits is not None and isinstance(v, (int, float)):
        return f"{v:.{digits}f}"
    return text(v)

"""``jumpstart-zoo``: a thin typer layer over the library.

Examples:
    jumpstart-zoo list --algorithm iql --dataset 'antmaze-*' --sort score --top 10
    jumpstart-zoo info iql/antmaze-large-play/trial-42 --json
    jumpstart-zoo publish runs/iql-0 --zoo ./zoo --alias best
    jumpstart-zoo import-jumpstart --db all_results.db --files d3/ --zoo ./zoo
    jumpstart-zoo demo

The app and its helpers live in :mod:`.app`, the error handling in :mod:`.run`, the commands in
:mod:`.zoo`, :mod:`.importing`, :mod:`.training`, :mod:`.analyze`, :mod:`.hparams` and
:mod:`.recommend`; installed packages add theirs through :data:`COMMANDS_GROUP`.
"""

from __future__ import annotations

# the commands register on app as their modules are imported; `--help` lists them in this order
from . import zoo  # noqa: F401

# isort: split
from . import importing, training  # noqa: F401
from .app import app
from .run import EXIT_CODES, run_app

__all__ = ["app", "main", "run_app", "EXIT_CODES", "COMMANDS_GROUP"]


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


def main() -> None:
    """Console-script entry point: typed errors become one-line messages and exit code 2."""
    run_app(app)

_add_subcommands()

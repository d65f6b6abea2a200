"""Running a typer app: usage mistakes and the library's typed errors as one line, exit code 2.

One table (:data:`EXIT_CODES`) maps exception types to exit codes; ``jumpstart-eval`` and the
site's commands run through the same :func:`run_app`.
"""

from __future__ import annotations

import typer
from rich.markup import escape

from ..errors import JumpStartZooError
from .app import err_console

__all__ = ["EXIT_CODES", "run_app"]


#: One table from exception type to exit code; the message is the exception's own.
EXIT_CODES: list[tuple[type[BaseException], int]] = [
    (JumpStartZooError, 2),
    (FileNotFoundError, 2),
    (FileExistsError, 2),       # e.g. --zoo or --mcap under a path that is a file
    (NotADirectoryError, 2),
    (IsADirectoryError, 2),
    (PermissionError, 2),
]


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

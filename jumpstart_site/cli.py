"""``jumpstart-zoo serve``: the site, added to the zoo's CLI by an entry point.

The ``jumpstart_zoo.commands`` entry point calls :func:`register`; the zoo's package never
imports this one.

Example:
    jumpstart-zoo serve --zoo ./zoo --db sqlite:///site.db --host 127.0.0.1 --port 8000
"""

from __future__ import annotations

from typing import Annotated

import typer

__all__ = ["register", "serve_cmd"]


def serve_cmd(
    zoo: Annotated[str | None, typer.Option("--zoo", "-z", help="Zoo folder or hf://org/name "
                                            "(default: $JUMPSTART_ZOO_HOME/zoo).")] = None,
    db: Annotated[str | None, typer.Option("--db", help="SQLAlchemy URL of the site's store "
                                           "(default: sqlite:///$JUMPSTART_ZOO_HOME/site.db).")] = None,
    host: Annotated[str, typer.Option("--host")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", min=0, max=65535)] = 8000,
) -> None:
    """Serve the site over a zoo: leaderboards, datasets, policies, search, JSON under /api.

    Example: jumpstart-zoo serve --zoo ./zoo --port 8000
    """
    import uvicorn

    from .app import create_app
    from .store.engine import default_db_url, redact_url

    app = create_app(zoo, db)  # opens the zoo and migrates the store before listening
    typer.echo(f"JumpStart Zoo site: http://{host}:{port}/ (zoo {app.state.site.zoo_url}; store "
               f"{redact_url(db or default_db_url())}); Ctrl-C stops it", err=True)
    uvicorn.run(app, host=host, port=port, log_level="warning")


def register(app: typer.Typer) -> None:
    """Add ``serve`` to the ``jumpstart-zoo`` app (the ``jumpstart_zoo.commands`` entry point)."""
    app.command("serve")(serve_cmd)

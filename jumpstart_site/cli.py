"""``jumpstart-zoo serve``, ``worker`` and ``token``: the site's commands, added to the zoo's CLI.

The ``jumpstart_zoo.commands`` entry point calls :func:`register`; the zoo's package never
imports this one.

Examples:
    jumpstart-zoo serve --zoo ./zoo --db sqlite:///site.db --workers 1 --port 8000
    jumpstart-zoo worker --zoo ./zoo --db postgresql+psycopg://zoo@db/site --data /srv/site-data --start fork
    jumpstart-zoo token create --name alice --db sqlite:///site.db
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path
from typing import Annotated

import typer

__all__ = ["register", "serve_cmd", "worker_cmd", "token_app"]

ZooOpt = Annotated[str | None, typer.Option("--zoo", "-z", help="Zoo folder (default: "
                                            "$JUMPSTART_ZOO_HOME/zoo); serve also takes hf://org/name.")]
DbOpt = Annotated[str | None, typer.Option("--db", help="SQLAlchemy URL of the site's store (default: "
                                           "sqlite:///$JUMPSTART_ZOO_HOME/site.db; for several machines "
                                           "postgresql+psycopg://user@host/db).")]
DataOpt = Annotated[Path | None, typer.Option("--data", help="The site's data folder: submitted blobs, "
                                              "job folders (default: $JUMPSTART_ZOO_HOME/site-data).")]
ProtocolOpt = Annotated[str, typer.Option("--protocol", help="The official protocol submissions are "
                                          "verified under (a name in manifests/protocols or a file).")]


def _db_url(db: str | None) -> str:
    """An absolute URL: a relative SQLite path would differ between the site and its workers."""
    from sqlalchemy.engine import make_url

    from .store.engine import default_db_url

    url = db or default_db_url()
    try:
        parsed = make_url(url)
    except Exception:  # noqa: BLE001 - make_engine reports the malformed URL
        return url
    if parsed.get_backend_name() == "sqlite" and parsed.database and parsed.database != ":memory:":
        return parsed.set(database=str(Path(parsed.database).expanduser().resolve())) \
            .render_as_string(hide_password=False)
    return url


def _data_dir(data: Path | None) -> Path:
    from jumpstart_zoo.paths import zoo_home

    return (data or zoo_home() / "site-data").expanduser().resolve()


def serve_cmd(
    zoo: ZooOpt = None, db: DbOpt = None, data: DataOpt = None,
    protocol: ProtocolOpt = "jumpstart-study",
    host: Annotated[str, typer.Option("--host")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", min=0, max=65535)] = 8000,
    workers: Annotated[int, typer.Option("--workers", min=0, max=64, help="Evaluation workers to start "
                                         "beside the site (each runs one job at a time; one that dies "
                                         "is started again, with back-off).")] = 1,
    worker_args: Annotated[list[str] | None, typer.Option(
        "--worker-arg", help="An option passed on to each worker (repeat; e.g. --worker-arg=--start "
        "--worker-arg=spawn).")] = None,
    restart_initial: Annotated[float, typer.Option("--restart-initial", min=0.05, hidden=True,
                                                   help="First restart delay of a dead worker (s).")] = 1.0,
    restart_cap: Annotated[float, typer.Option("--restart-cap", min=0.05, hidden=True,
                                               help="Longest restart delay (s).")] = 60.0,
) -> None:
    """Serve the site over a zoo, with N supervised evaluation workers for submissions.

    Example: jumpstart-zoo serve --zoo ./zoo --workers 2 --port 8000
    """
    import uvicorn

    from .app import create_app
    from .store.engine import redact_url

    url, data_dir = _db_url(db), _data_dir(data)
    app = create_app(zoo, url, data_dir=data_dir, protocol=protocol)  # opens + migrates first
    site = app.state.site
    supervisor = None
    if workers and not site.registry.url.startswith("hf://"):
        from .worker.supervisor import Backoff, Supervisor

        extra = list(worker_args or [])
        stale = _option_value(extra, "--stale", 60.0)

        def argv(worker_id: str) -> list[str]:
            return [sys.executable, "-c", "from jumpstart_zoo.cli import main; main()", "worker",
                    "--zoo", site.registry.url, "--db", url, "--data", str(data_dir), "--protocol", protocol,
                    "--id", worker_id, "--supervised", *extra]

        backoff = Backoff(initial_s=restart_initial, cap_s=max(restart_cap, restart_initial))
        supervisor = Supervisor(site.engine, argv, workers, data_dir=data_dir, stale_s=stale, backoff=backoff)
        supervisor.start()
    typer.echo(f"JumpStart Zoo site: http://{host}:{port}/ (zoo {site.zoo_url}; store {redact_url(url)}; "
               f"{workers if supervisor else 0} supervised worker(s); protocol "
               f"{site.protocol.name or site.protocol.id}); Ctrl-C stops it", err=True)
    try:
        uvicorn.run(app, host=host, port=port, log_level="warning")
    finally:
        if supervisor is not None:
            supervisor.stop()


def _option_value(args: list[str], name: str, default: float) -> float:
    """The value of ``name`` among pass-through worker options (``--x v`` or ``--x=v``)."""
    for i, arg in enumerate(args):
        text = arg.split("=", 1)[1] if arg.startswith(name + "=") else (
            args[i + 1] if arg == name and i + 1 < len(args) else None)
        if text is not None:
            try:
                return float(text)
            except ValueError:
                raise typer.BadParameter(f"{name} {text!r} is not a number",
                                         param_hint="--worker-arg") from None
    return default


def worker_cmd(
    zoo: ZooOpt = None, db: DbOpt = None, data: DataOpt = None,
    protocol: ProtocolOpt = "jumpstart-study",
    once: Annotated[bool, typer.Option("--once", help="Run at most one job, then exit.")] = False,
    heartbeat: Annotated[float, typer.Option("--heartbeat", min=0.2,
                                             help="Seconds between heartbeats.")] = 5.0,
    stale: Annotated[float, typer.Option("--stale", min=1.0, help="Re-queue a RUNNING job whose "
                                         "heartbeat is older than this (s).")] = 60.0,
    memory_gb: Annotated[float, typer.Option("--memory-gb", min=0.5, help="Address-space limit of the "
                                             "evaluation child (GiB), its libraries included: with --start "
                                             "fork the template's pre-imported ones (about 1.2 GiB) count; "
                                             "the worker refuses a limit that leaves under 256 MiB beyond "
                                             "them.")] = 8.0,
    cpu_s: Annotated[int, typer.Option("--cpu-s", min=10, help="CPU-time limit of the child (s).")] = 1800,
    wall_s: Annotated[float, typer.Option("--wall-s", min=10,
                                          help="Wall-clock limit of the child (s).")] = 1800,
    start: Annotated[str, typer.Option("--start", envvar="JUMPSTART_ZOO_WORKER_START",
                                       help="How each job's child starts: fork (from a template that "
                                       "imported torch, d3rlpy and the harness once) or spawn (a fresh "
                                       "interpreter per job).")] = "fork",
    worker_id: Annotated[str | None, typer.Option("--id", hidden=True, help="This worker's id (w- and 12 "
                                                  "hex digits; serve's supervisor passes it).")] = None,
    supervised: Annotated[bool, typer.Option("--supervised", hidden=True)] = False,
) -> None:
    """Run evaluation jobs from the site's queue (start several, on this or other machines).

    Example: jumpstart-zoo worker --zoo ./zoo --db sqlite:///site.db
    """
    import threading

    from eval_harness.protocol import load_protocol
    from jumpstart_zoo.paths import default_zoo

    from .worker import Limits, Worker, WorkerConfig

    zoo_path = Path(zoo).expanduser().resolve() if zoo else default_zoo()
    if str(zoo or "").startswith("hf://"):
        raise typer.BadParameter("a worker publishes verified policies: give a local zoo folder",
                                 param_hint="--zoo")
    limits = Limits(address_space_bytes=int(memory_gb * 2**30), cpu_s=cpu_s, wall_s=wall_s)
    worker = Worker(WorkerConfig(zoo=zoo_path, db_url=_db_url(db), data_dir=_data_dir(data),
                                 protocol=load_protocol(protocol), heartbeat_s=heartbeat,
                                 stale_s=stale, limits=limits, start_method=start),
                    worker_id=worker_id, supervised=supervised)
    stop = threading.Event()

    def on_term(*_: object) -> None:  # a running job is finished first; otherwise stop now
        stop.set()
        if not worker.busy:
            raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    worker.console.log(f"worker {worker.id}: zoo {zoo_path}, protocol {worker.config.protocol.id}")
    try:
        worker.start()
        worker.run_forever(stop, max_jobs=1 if once else None)
    except KeyboardInterrupt:
        pass
    finally:
        worker.close()


token_app = typer.Typer(help="API tokens of the site (only their hashes are stored).", no_args_is_help=True)


@token_app.command("create")
def token_create(
    name: Annotated[str, typer.Option("--name", help="Who the token is for.")],
    db: DbOpt = None,
    maintainer: Annotated[bool, typer.Option("--maintainer", help="May flag and re-run results.")] = False,
    rate: Annotated[int, typer.Option("--rate", min=1, max=10_000, help="Submissions per hour.")] = 20,
) -> None:
    """Create a token and print it once (store it: the site keeps only its hash)."""
    from .auth import create_token
    from .store import open_store

    typer.echo(create_token(open_store(_db_url(db)), name, maintainer=maintainer, rate_per_hour=rate))


@token_app.command("revoke")
def token_revoke(token: Annotated[str, typer.Argument(help="The token to revoke.")],
                 db: DbOpt = None) -> None:
    """Revoke a token: it is refused from now on."""
    from .auth import revoke_token
    from .errors import NotFound
    from .store import open_store

    if not revoke_token(open_store(_db_url(db)), token):
        raise NotFound("token", "(given)", reason="unknown or already revoked")
    typer.echo("revoked")


def register(app: typer.Typer) -> None:
    """Add ``serve``, ``worker`` and ``token`` to ``jumpstart-zoo`` (``jumpstart_zoo.commands``)."""
    app.command("serve")(serve_cmd)
    app.command("worker")(worker_cmd)
    app.add_typer(token_app, name="token")

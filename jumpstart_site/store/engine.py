"""Engines and migrations: SQLite in WAL mode by default, any SQLAlchemy URL through one path.

``open_store(url)`` makes the engine and runs the shipped Alembic migrations to ``head``
programmatically (no ``alembic.ini``). A PostgreSQL URL (``postgresql+psycopg://...``) takes the
same path; only SQLite gets the connection pragmas (WAL, foreign keys, busy timeout). On
PostgreSQL the upgrade holds an advisory lock, so several workers starting at once on a fresh
database migrate it one after the other instead of racing to create the same tables.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError, SQLAlchemyError

from jumpstart_zoo.paths import zoo_home

from ..errors import StoreError

__all__ = ["DEFAULT_DB_NAME", "MIGRATIONS_DIR", "default_db_url", "redact_url", "make_engine",
           "migrate", "open_store", "current_revision"]

DEFAULT_DB_NAME = "site.db"
#: The Alembic scripts shipped in the package.
MIGRATIONS_DIR = Path(__file__).resolve().parents[1] / "migrations"
_BUSY_TIMEOUT_MS = 10_000
#: The PostgreSQL advisory lock key that serializes migrations of one database ("JZST").
_MIGRATION_LOCK_KEY = 0x4A5A5354


def default_db_url() -> str:
    """``sqlite:///$JUMPSTART_ZOO_HOME/site.db``."""
    return f"sqlite:///{zoo_home() / DEFAULT_DB_NAME}"


def redact_url(url: str) -> str:
    """The URL with any password hidden (for messages)."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        return "<unparsable database URL>"


def _sqlite_pragmas(dbapi_conn, _record) -> None:  # noqa: ANN001 - DBAPI types vary by driver
    cur = dbapi_conn.cursor()
    try:
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA busy_timeout={_BUSY_TIMEOUT_MS}")
        cur.execute("PRAGMA synchronous=NORMAL")
    finally:
        cur.close()


def make_engine(url: str | None = None) -> Engine:
    """An engine for ``url`` (default :func:`default_db_url`); SQLite connections in WAL mode.

    Raises:
        StoreError: the URL is malformed, names a driver that is not installed, or a SQLite
            file's folder cannot be created.
    """
    url = url or default_db_url()
    try:
        parsed = make_url(url)
    except ArgumentError as exc:
        raise StoreError(redact_url(url), f"not a database URL ({exc})") from None
    if parsed.get_backend_name() == "sqlite":
        db = parsed.database
        if not db or db == ":memory:":
            raise StoreError(redact_url(url), "an in-memory SQLite database cannot be shared by the "
                                              "site's processes; give a file")
        Path(db).expanduser().parent.mkdir(parents=True, exist_ok=True)
    try:
        engine = create_engine(parsed, pool_pre_ping=True)
    except (ArgumentError, ImportError, SQLAlchemyError) as exc:
        raise StoreError(redact_url(url), f"cannot create an engine: {exc}") from None
    if parsed.get_backend_name() == "sqlite":
        event.listen(engine, "connect", _sqlite_pragmas)
    return engine


def _alembic_config(engine: Engine):  # noqa: ANN202 - alembic.config.Config, imported lazily
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.attributes["engine"] = engine
    return cfg


@contextlib.contextmanager
def _migration_lock(engine: Engine) -> Iterator[None]:
    """Serialize migrations of one database across processes.

    PostgreSQL: a session-level advisory lock (scoped to the database). SQLite: a file lock
    beside the database file (``<file>.migrate.lock``), so workers started at once on a fresh
    file do not race to create the tables.
    """
    if engine.dialect.name == "sqlite":
        from filelock import FileLock

        db = engine.url.database
        with FileLock(str(Path(db).expanduser()) + ".migrate.lock", timeout=120):
            yield
        return
    if engine.dialect.name != "postgresql":
        yield
        return
    with engine.connect() as conn:
        conn.execute(text("SELECT pg_advisory_lock(:k)"), {"k": _MIGRATION_LOCK_KEY})
        conn.commit()  # the lock outlives the transaction; it is released below, or with the connection
        try:
            yield
        finally:
            conn.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": _MIGRATION_LOCK_KEY})
            conn.commit()


def migrate(engine: Engine, revision: str = "head") -> None:
    """Apply the shipped migrations up to ``revision`` (idempotent: at head it does nothing).

    Several processes may call it at once on one database (PostgreSQL or a SQLite file): they
    take turns.

    Raises:
        StoreError: the database cannot be reached or a migration fails.
    """
    from alembic import command
    from alembic.util import CommandError

    url = redact_url(engine.url.render_as_string(hide_password=True))
    try:
        with _migration_lock(engine):
            command.upgrade(_alembic_config(engine), revision)
    except CommandError as exc:  # e.g. the database is at a revision this version does not ship
        raise StoreError(url, f"cannot migrate: {exc}; is it from a newer version of the site?") from None
    except SQLAlchemyError as exc:
        raise StoreError(url, f"migration failed: {' '.join(str(exc).split())[:300]}") from None


def current_revision(engine: Engine) -> str | None:
    """The Alembic revision the database is at (None: never migrated)."""
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def open_store(url: str | None = None) -> Engine:
    """An engine for ``url`` with the schema migrated to ``head``."""
    engine = make_engine(url)
    migrate(engine)
    return engine

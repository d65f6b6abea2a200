"""Alembic environment of the site's store, run programmatically by :func:`jumpstart_site.store.migrate`.

The engine comes in ``config.attributes["engine"]``; there is no ``alembic.ini`` and no logging
set-up (the server's logging stays as it is).
"""

from __future__ import annotations

from alembic import context

from jumpstart_site.store.models import Base

config = context.config
target_metadata = Base.metadata


def run_migrations_online() -> None:
    """Migrate through the engine handed in by the caller, in one transaction."""
    engine = config.attributes["engine"]
    with engine.connect() as connection:
        context.configure(connection=connection, target_metadata=target_metadata,
                          render_as_batch=connection.dialect.name == "sqlite")
        with context.begin_transaction():
            context.run_migrations()


if context.is_offline_mode():  # pragma: no cover - the site always migrates a live database
    raise RuntimeError("the site's migrations run online only (jumpstart_site.store.migrate)")
run_migrations_online()

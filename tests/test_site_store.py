"""The site's store: migrations shipped in the package, applied at start, SQLite in WAL mode."""

import sqlite3

import pytest
from sqlalchemy import inspect, text

from jumpstart_site.errors import StoreError
from jumpstart_site.store import Base, JobState, make_engine, migrate, open_store
from jumpstart_site.store.engine import current_revision, default_db_url

TABLES = {"tokens", "submissions", "jobs", "verified_results", "flags"}


def _head() -> str:
    from alembic.script import ScriptDirectory

    from jumpstart_site.store.engine import _alembic_config

    return ScriptDirectory.from_config(_alembic_config(make_engine(default_db_url()))).get_current_head()


def test_fresh_database_is_migrated_to_head_in_wal_mode(tmp_path):
    url = f"sqlite:///{tmp_path / 'sub' / 'site.db'}"
    engine = open_store(url)
    assert current_revision(engine) == _head()
    assert TABLES <= set(inspect(engine).get_table_names())
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    # WAL is a property of the file: a plain sqlite3 connection sees it too
    assert sqlite3.connect(tmp_path / "sub" / "site.db").execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_migrating_again_is_a_no_op_and_keeps_data(tmp_path):
    url = f"sqlite:///{tmp_path / 'site.db'}"
    engine = open_store(url)
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO tokens (name, token_sha256, is_maintainer, rate_per_hour) "
                          "VALUES ('a', :h, 0, 20)"), {"h": "0" * 64})
    migrate(engine)
    again = open_store(url)  # a second start of the server
    assert current_revision(again) == _head()
    with again.connect() as conn:
        assert conn.execute(text("SELECT count(*) FROM tokens")).scalar() == 1


def test_the_models_match_the_migrations(tmp_path):
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    engine = open_store(f"sqlite:///{tmp_path / 'site.db'}")
    with engine.connect() as conn:
        assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []


def test_job_states_are_constrained(tmp_path):
    from sqlalchemy.exc import IntegrityError

    engine = open_store(f"sqlite:///{tmp_path / 'site.db'}")
    assert [s.value for s in JobState] == ["PENDING", "RUNNING", "FINISHED", "FAILED"]
    with engine.begin() as conn:
        conn.execute(text("INSERT INTO submissions (algorithm, dataset, title, model_sha256, model_size, "
                          "config_sha256, provenance_sha256) VALUES ('bc', 'x', '', :h, 1, :h, :h)"),
                     {"h": "a" * 64})
    with pytest.raises(IntegrityError), engine.begin() as conn:
        conn.execute(text("INSERT INTO jobs (submission_id, protocol_id, state, reason, attempts) "
                          "VALUES (1, 'p', 'EXPLODED', '', 0)"))


def test_a_database_from_a_newer_schema_is_refused(tmp_path):
    engine = open_store(f"sqlite:///{tmp_path / 'site.db'}")
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '9999'"))
    with pytest.raises(StoreError, match="newer version"):
        migrate(engine)


def test_default_url_is_under_the_home_and_bad_urls_are_typed(tmp_path, monkeypatch):
    monkeypatch.setenv("JUMPSTART_ZOO_HOME", str(tmp_path / "home"))
    assert default_db_url() == f"sqlite:///{tmp_path / 'home' / 'site.db'}"
    with pytest.raises(StoreError, match="not a database URL"):
        make_engine("not a url")
    with pytest.raises(StoreError, match="in-memory"):
        make_engine("sqlite://")
    with pytest.raises(StoreError) as info:
        make_engine("nosuchdialect://user:secret@host/db")
    assert "secret" not in str(info.value)


def _open_in_child(url: str, barrier, results) -> None:  # noqa: ANN001 - multiprocessing proxies
    barrier.wait()
    try:
        engine = open_store(url)
        results.put(current_revision(engine))
        engine.dispose()
    except Exception as exc:  # noqa: BLE001 - reported to the parent
        results.put(repr(exc)[:300])


def open_at_once(url: str, n: int = 4) -> list:
    """Open (and so migrate) the store at ``url`` from ``n`` processes released together; each
    one's revision, or its error."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")  # cheap: the children need nothing this process has not imported
    barrier, results = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=_open_in_child, args=(url, barrier, results)) for _ in range(n)]
    for p in procs:
        p.start()
    try:
        return [results.get(timeout=60) for _ in procs]
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()


def test_processes_opening_a_fresh_sqlite_file_at_once_all_migrate(tmp_path):
    # without the file lock they race: "table alembic_version already exists"
    assert open_at_once(f"sqlite:///{tmp_path / 'fresh.db'}") == [_head()] * 4

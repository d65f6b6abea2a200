"""The site's store on a real PostgreSQL server (started by ``tests/pg_server.py``), not SQLite.

The same migrations and models must serve deployments with several workers
(``--db postgresql+psycopg://...``): these tests migrate a fresh database per test, compare the
schema the migration makes with the models, check the constraints and types PostgreSQL enforces,
and serve the app over it.
"""

from __future__ import annotations

import datetime as dt

import pytest
from sqlalchemy import create_engine, inspect, select, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from jumpstart_site.errors import StoreError
from jumpstart_site.store import Base, JobState, Tier, migrate, open_store
from jumpstart_site.store.engine import current_revision
from jumpstart_site.store.models import Job, Submission, Token, VerifiedResult

TABLES = {"tokens", "submissions", "jobs", "verified_results", "flags", "claim_uploads"}
SHA = {"model_sha256": "a" * 64, "config_sha256": "b" * 64, "provenance_sha256": "c" * 64}


def _head() -> str:
    from alembic.script import ScriptDirectory

    from jumpstart_site.store.engine import MIGRATIONS_DIR

    return ScriptDirectory(str(MIGRATIONS_DIR)).get_current_head()


@pytest.fixture
def store(postgres_url):
    engine = open_store(postgres_url)
    yield engine
    engine.dispose()


def _submission(conn) -> int:  # noqa: ANN001
    return conn.execute(text("INSERT INTO submissions (algorithm, dataset, title, model_sha256, model_size, "
                             "config_sha256, provenance_sha256) VALUES ('bc', 'x', '', :m, 1, :c, :p) "
                             "RETURNING id"),
                        {"m": SHA["model_sha256"], "c": SHA["config_sha256"],
                         "p": SHA["provenance_sha256"]}).scalar_one()


def test_the_server_is_loopback_only_without_fsync(postgres_server, postgres_url):
    engine = create_engine(postgres_url)
    with engine.connect() as conn:
        assert conn.exec_driver_sql("SHOW listen_addresses").scalar() == "127.0.0.1"
        assert conn.exec_driver_sql("SHOW fsync").scalar() == "off"
        assert conn.exec_driver_sql("SELECT current_database()").scalar() == postgres_url.rsplit("/", 1)[1]
    assert inspect(engine).get_table_names() == []  # a fresh, empty database per test
    engine.dispose()
    assert postgres_server.running()


def test_open_store_migrates_a_fresh_database_to_head(postgres_url):
    engine = open_store(postgres_url)
    try:
        assert engine.dialect.name == "postgresql"
        assert current_revision(engine) == _head()
        assert TABLES <= set(Base.metadata.tables)  # the migrations make exactly the models' tables
        assert set(Base.metadata.tables) | {"alembic_version"} == set(inspect(engine).get_table_names())
    finally:
        engine.dispose()


def test_migrating_again_is_a_no_op_and_keeps_data(store, postgres_url):
    with store.begin() as conn:
        conn.execute(text("INSERT INTO tokens (name, token_sha256, is_maintainer, rate_per_hour) "
                          "VALUES ('a', :h, false, 20)"), {"h": "0" * 64})
    migrate(store)
    again = open_store(postgres_url)  # a second worker starting on the same database
    try:
        assert current_revision(again) == _head()
        with again.connect() as conn:
            assert conn.execute(text("SELECT count(*) FROM tokens")).scalar() == 1
            assert conn.execute(text("SELECT count(*) FROM alembic_version")).scalar() == 1
    finally:
        again.dispose()


def test_workers_starting_at_once_on_a_fresh_database_all_migrate(postgres_url):
    # without the advisory lock, most lose the race: duplicate key ... (alembic_version) already exists
    from test_site_store import open_at_once

    assert open_at_once(postgres_url) == [_head()] * 4


def test_the_models_match_the_migrations_on_postgresql(store):
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    with store.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True, "compare_server_default": True})
        assert compare_metadata(ctx, Base.metadata) == []
    # autogenerate does not compare CHECK constraints: the enum columns' must exist on both sides
    insp = inspect(store)
    for table, name, values in (("jobs", "job_state", [s.value for s in JobState]),
                                ("verified_results", "result_tier", [t.value for t in Tier])):
        checks = {c["name"]: c["sqltext"] for c in insp.get_check_constraints(table)}
        assert name in checks, checks
        assert all(f"'{v}'" in checks[name] for v in values), checks[name]
        model = {c.name for c in Base.metadata.tables[table].constraints if c.name == name}
        assert model == {name}


def test_enum_columns_reject_a_bad_string_on_postgresql(store):
    with store.begin() as conn:
        sub = _submission(conn)
        conn.execute(text("INSERT INTO jobs (submission_id, protocol_id, state, reason, attempts) "
                          "VALUES (:s, 'p', 'PENDING', '', 0)"), {"s": sub})
    with pytest.raises(IntegrityError, match="job_state"), store.begin() as conn:
        conn.execute(text("INSERT INTO jobs (submission_id, protocol_id, state, reason, attempts) "
                          "VALUES (:s, 'p', 'EXPLODED', '', 0)"), {"s": sub})
    with pytest.raises(IntegrityError, match="job_state"), store.begin() as conn:
        conn.execute(text("UPDATE jobs SET state = 'pending'"))  # case matters
    with pytest.raises(IntegrityError, match="result_tier"), store.begin() as conn:
        conn.execute(text("INSERT INTO verified_results (algorithm, dataset, protocol_id, tier) "
                          "VALUES ('bc', 'x', 'p', 'VERIFIED')"))
    with store.connect() as conn:
        assert conn.execute(text("SELECT state FROM jobs")).scalars().all() == ["PENDING"]


def test_foreign_keys_are_enforced_and_cascade(store):
    with pytest.raises(IntegrityError), store.begin() as conn:
        conn.execute(text("INSERT INTO jobs (submission_id, protocol_id, state, reason, attempts) "
                          "VALUES (12345, 'p', 'PENDING', '', 0)"))
    with store.begin() as conn:
        sub = _submission(conn)
        conn.execute(text("INSERT INTO jobs (submission_id, protocol_id, state, reason, attempts) "
                          "VALUES (:s, 'p', 'PENDING', '', 0)"), {"s": sub})
        conn.execute(text("DELETE FROM submissions"))
        assert conn.execute(text("SELECT count(*) FROM jobs")).scalar() == 0


def test_rows_round_trip_with_json_and_aware_datetimes(store):
    ist = dt.timezone(dt.timedelta(hours=5, minutes=30))
    claimed_at = dt.datetime(2026, 12, 17, 23, 59, 58, 123456, tzinfo=ist)
    claimed = {"normalized_score": 0.75, "nested": {"list": [1, 2.5, None, True], "é": "ünïcode"},
               "big": 2**53}
    returns = [1.0, -2.5, 1e-300, 3.141592653589793]
    before = dt.datetime.now(dt.UTC) - dt.timedelta(minutes=1)
    with Session(store) as s, s.begin():
        token = Token(name="t", token_sha256="d" * 64, is_maintainer=True)
        sub = Submission(algorithm="iql", dataset="demo", model_size=2**40, claimed=claimed, **SHA)
        s.add_all([token, sub])
        s.flush()
        job = Job(submission_id=sub.id, protocol_id="p-study", worker_id="w1", claimed_at=claimed_at,
                  heartbeat_at=claimed_at, state=JobState.RUNNING)
        s.add(job)
        s.flush()
        s.add(VerifiedResult(job_id=job.id, submission_id=sub.id, algorithm="iql", dataset="demo",
                             protocol_id="p-study", tier=Tier.VERIFIED, normalized_score=0.5,
                             returns=returns, n_episodes=4, model_sha256=SHA["model_sha256"]))
    with Session(store) as s:  # a new session: values come from the database, not the identity map
        sub = s.scalars(select(Submission)).one()
        assert sub.claimed == claimed and sub.model_size == 2**40 and sub.title == ""
        assert sub.created_at.tzinfo is not None and sub.created_at > before
        job = s.scalars(select(Job)).one()
        assert job.state is JobState.RUNNING and job.attempts == 0 and job.reason == ""
        assert job.claimed_at == claimed_at and job.claimed_at.utcoffset() is not None
        assert job.claimed_at.astimezone(dt.UTC) == dt.datetime(2026, 12, 17, 18, 29, 58, 123456, tzinfo=dt.UTC)
        assert job.finished_at is None
        result = s.scalars(select(VerifiedResult)).one()
        assert result.tier is Tier.VERIFIED and result.returns == returns and result.job_id == job.id
        assert s.scalars(select(Token)).one().is_maintainer is True
        assert s.scalars(select(Submission).where(Submission.claimed["nested"]["é"].as_string() == "ünïcode")
                         ).one().id == sub.id


@pytest.mark.parametrize("where", ["port", "database"])
def test_an_unreachable_database_is_a_store_error_without_the_password(postgres_server, where):
    from pg_server import _free_port

    port = _free_port() if where == "port" else postgres_server.port  # nothing listens on the first
    db = "jz_no_such_database" if where == "database" else "postgres"
    url = f"postgresql+psycopg://{postgres_server.user}:s3cr3t-pw@127.0.0.1:{port}/{db}"
    with pytest.raises(StoreError) as info:
        open_store(url)
    msg = str(info.value)
    assert "s3cr3t-pw" not in msg and "s3cr3t-pw" not in info.value.url
    assert "***" in info.value.url and f":{port}/{db}" in msg
    assert ("refused" if where == "port" else db) in msg


def test_the_app_serves_the_home_over_postgresql(store, postgres_url, tmp_path):
    from fastapi.testclient import TestClient

    from jumpstart_site import create_app

    with Session(store) as s, s.begin():
        s.add_all([VerifiedResult(algorithm="bc", dataset="x", protocol_id="p", tier=tier)
                   for tier in (Tier.VERIFIED, Tier.VERIFIED, Tier.IMPORTED)])
    zoo = tmp_path / "zoo"  # an empty zoo: the home page's counts are the store's
    with TestClient(create_app(zoo, postgres_url, bootstrap_reps=10)) as client:
        resp = client.get("/api/home")
        assert resp.status_code == 200, resp.text
        data = resp.json()
        assert data["counts"]["site_verified_results"] == 2
        assert data["counts"]["policies"] == 0 and data["leaderboard"] == []
        assert client.get("/").status_code == 200

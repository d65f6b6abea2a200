"""The site's tables (SQLAlchemy 2 declarative), portable between SQLite and PostgreSQL.

The zoo's manifests stay the source of record for policies; these tables hold what only the
site knows: submissions (content-addressed blobs, validated before storage), the evaluation
queue, API tokens (hashed), the results the site's workers measured, and maintainers' flags.

Enumerations are stored as short strings with a CHECK constraint (``native_enum=False``), so
one migration serves both databases. Every change of these classes needs a new Alembic
revision in ``jumpstart_site/migrations/versions/`` (a test compares the two).
"""

from __future__ import annotations

import datetime as dt
import enum

from sqlalchemy import (
    JSON,
    BigInteger,
    DateTime,
    Enum,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

__all__ = ["Base", "JobState", "Tier", "Token", "Submission", "Job", "VerifiedResult", "Flag", "ClaimUpload",
           "WorkerState", "WorkerRecord"]

_SHA = 64  # hex characters of a sha256
_ID = 200  # a policy id's length bound


class JobState(enum.StrEnum):
    """An evaluation job's state: PENDING → RUNNING → FINISHED | FAILED (reason always set)."""

    PENDING = "PENDING"
    RUNNING = "RUNNING"
    FINISHED = "FINISHED"
    FAILED = "FAILED"


class Tier(enum.StrEnum):
    """Where a score comes from: measured by this site, imported from the study, or claimed."""

    VERIFIED = "verified"
    IMPORTED = "imported"
    CLAIMED = "claimed"


class WorkerState(enum.StrEnum):
    """An evaluation worker's state, as it (or its supervisor, ``serve --workers``) last wrote it.

    ``starting`` (spawned, not yet heartbeating), ``idle``/``busy`` (heartbeating; busy: a job
    runs), ``restarting`` (died; its supervisor starts it again at ``retry_at``), ``crashing``
    (died again and again within seconds of starting; retried with the longest back-off),
    ``stopped`` (exited on request). A live state whose heartbeat is older than the worker's
    ``stale_s`` means the worker is gone without a word (killed, or its machine died).
    """

    STARTING = "starting"
    IDLE = "idle"
    BUSY = "busy"
    RESTARTING = "restarting"
    CRASHING = "crashing"
    STOPPED = "stopped"


def _enum(kind: type[enum.Enum], name: str) -> Enum:
    return Enum(kind, name=name, native_enum=False, create_constraint=True, validate_strings=True,
                length=16, values_callable=lambda k: [m.value for m in k])


def _created_at() -> Mapped[dt.datetime]:
    return mapped_column(DateTime(timezone=True), server_default=text("(CURRENT_TIMESTAMP)"))


class Base(DeclarativeBase):
    """Declarative base of the site's tables."""


class Token(Base):
    """An API token: only its sha256 is stored; compared in constant time.

    ``last_used_at`` is written as the first statement of every transaction that stores what
    the token sent (a submission, a claimed-scores table): that write locks the token's row on
    PostgreSQL and takes SQLite's one write lock, so the hourly-limit count that follows and the
    insert are one atomic step (:func:`jumpstart_site.auth.hold_quota`).
    """

    __tablename__ = "tokens"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100))
    token_sha256: Mapped[str] = mapped_column(String(_SHA), unique=True)
    is_maintainer: Mapped[bool] = mapped_column(default=False)
    rate_per_hour: Mapped[int] = mapped_column(Integer, default=20)
    created_at: Mapped[dt.datetime] = _created_at()
    revoked_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    last_used_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))


class Submission(Base):
    """A submitted policy: its parts stored content-addressed (``blobs/sha256/...``)."""

    __tablename__ = "submissions"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    token_id: Mapped[int | None] = mapped_column(ForeignKey("tokens.id", ondelete="SET NULL"))
    algorithm: Mapped[str] = mapped_column(String(32))
    dataset: Mapped[str] = mapped_column(String(100))
    title: Mapped[str] = mapped_column(String(200), default="")
    model_sha256: Mapped[str] = mapped_column(String(_SHA))
    model_size: Mapped[int] = mapped_column(BigInteger)
    config_sha256: Mapped[str] = mapped_column(String(_SHA))
    provenance_sha256: Mapped[str] = mapped_column(String(_SHA))
    claimed: Mapped[dict | None] = mapped_column(JSON)
    created_at: Mapped[dt.datetime] = _created_at()

    __table_args__ = (
        UniqueConstraint("model_sha256", "config_sha256", "provenance_sha256", name="uq_submission_parts"),
        Index("ix_submissions_algorithm_dataset", "algorithm", "dataset"),
        Index("ix_submissions_token_created", "token_id", "created_at"),
    )


class Job(Base):
    """One evaluation of a submission under a protocol, claimed by one worker at a time."""

    __tablename__ = "jobs"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    submission_id: Mapped[int] = mapped_column(ForeignKey("submissions.id", ondelete="CASCADE"))
    protocol_id: Mapped[str] = mapped_column(String(64))
    state: Mapped[JobState] = mapped_column(_enum(JobState, "job_state"), default=JobState.PENDING)
    reason: Mapped[str] = mapped_column(Text, default="")
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    worker_id: Mapped[str | None] = mapped_column(String(100))
    created_at: Mapped[dt.datetime] = _created_at()
    claimed_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    finished_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))

    __table_args__ = (
        Index("ix_jobs_state_created", "state", "created_at"),
        Index("ix_jobs_state_heartbeat", "state", "heartbeat_at"),
    )


class VerifiedResult(Base):
    """A score with its tier: measured by the site's harness run, imported, or only claimed."""

    __tablename__ = "verified_results"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"))
    submission_id: Mapped[int | None] = mapped_column(ForeignKey("submissions.id", ondelete="CASCADE"))
    policy_id: Mapped[str | None] = mapped_column(String(_ID))
    algorithm: Mapped[str] = mapped_column(String(32))
    dataset: Mapped[str] = mapped_column(String(100))
    protocol_id: Mapped[str] = mapped_column(String(64))
    tier: Mapped[Tier] = mapped_column(_enum(Tier, "result_tier"))
    normalized_score: Mapped[float | None] = mapped_column(Float)
    return_mean: Mapped[float | None] = mapped_column(Float)
    return_std: Mapped[float | None] = mapped_column(Float)
    n_episodes: Mapped[int | None] = mapped_column(Integer)
    returns: Mapped[list | None] = mapped_column(JSON)
    model_sha256: Mapped[str | None] = mapped_column(String(_SHA))
    created_at: Mapped[dt.datetime] = _created_at()

    __table_args__ = (
        Index("ix_results_algorithm_dataset", "algorithm", "dataset"),
        Index("ix_results_policy_protocol", "policy_id", "protocol_id"),
    )


class Flag(Base):
    """A maintainer's flag on a result: the result stays visible, with the reason."""

    __tablename__ = "flags"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    result_id: Mapped[int] = mapped_column(ForeignKey("verified_results.id", ondelete="CASCADE"))
    token_id: Mapped[int | None] = mapped_column(ForeignKey("tokens.id", ondelete="SET NULL"))
    reason: Mapped[str] = mapped_column(Text)
    created_at: Mapped[dt.datetime] = _created_at()
    cleared_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))

    __table_args__ = (Index("ix_flags_result", "result_id"),)


class ClaimUpload(Base):
    """A claimed-scores table a token posted that stored at least one new row.

    Counted with the token's submissions against its hourly limit; ``rows`` is how many new
    ``claimed`` results it stored, ``sha256`` the digest of the CSV as received.
    """

    __tablename__ = "claim_uploads"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    token_id: Mapped[int | None] = mapped_column(ForeignKey("tokens.id", ondelete="SET NULL"))
    rows: Mapped[int] = mapped_column(Integer)
    sha256: Mapped[str] = mapped_column(String(_SHA))
    created_at: Mapped[dt.datetime] = _created_at()

    __table_args__ = (Index("ix_claim_uploads_token_created", "token_id", "created_at"),)


class WorkerRecord(Base):
    """An evaluation worker's health: written by the worker (heartbeats) and by ``serve``'s supervisor.

    ``id`` is random (``w-`` and 12 hex digits): it is what pages, the API and ``jobs.worker_id``
    show. ``host`` (the machine's name) is kept for the operator and never served.
    """

    __tablename__ = "workers"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    host: Mapped[str] = mapped_column(String(255), default="")
    pid: Mapped[int | None] = mapped_column(Integer)
    state: Mapped[WorkerState] = mapped_column(_enum(WorkerState, "worker_state"))
    start_method: Mapped[str] = mapped_column(String(16), default="")
    supervised: Mapped[bool] = mapped_column(default=False)
    job_id: Mapped[int | None] = mapped_column(Integer)
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    stale_s: Mapped[float] = mapped_column(Float, default=60.0)
    restarts: Mapped[int] = mapped_column(Integer, default=0)
    last_exit: Mapped[str] = mapped_column(Text, default="")
    retry_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    created_at: Mapped[dt.datetime] = _created_at()

    __table_args__ = (Index("ix_workers_heartbeat", "heartbeat_at"),)

"""The site's store: SQLAlchemy 2 tables, engines (SQLite WAL by default) and migrations."""

from .engine import DEFAULT_DB_NAME, default_db_url, make_engine, migrate, open_store, redact_url
from .models import (
    Base,
    ClaimUpload,
    Flag,
    Job,
    JobState,
    Submission,
    Tier,
    Token,
    VerifiedResult,
    WorkerRecord,
    WorkerState,
)

__all__ = ["DEFAULT_DB_NAME", "default_db_url", "make_engine", "migrate", "open_store", "redact_url",
           "Base", "ClaimUpload", "Flag", "Job", "JobState", "Submission", "Tier", "Token", "VerifiedResult",
           "WorkerRecord", "WorkerState"]

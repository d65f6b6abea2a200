r"""The evaluation queue: PENDING → RUNNING → FINISHED | FAILED, claimed atomically by workers.

- :func:`claim` moves the oldest PENDING job to RUNNING for one worker. On PostgreSQL it locks
  the row with ``SELECT ... FOR UPDATE SKIP LOCKED`` (jobs other workers are claiming are
  skipped), then updates it; on SQLite a single ``UPDATE ... WHERE id IN (SELECT ... LIMIT 1)
  AND state = 'PENDING' RETURNING`` runs while SQLite admits one writer. Either way two workers
  never hold one job (tested with six threads on both).
- A worker :func:`heartbeat`\\ s while it runs a job; :func:`requeue_stale` (run by every worker
  before it claims) puts a RUNNING job whose heartbeat is older than the timeout back to PENDING,
  or FAILED once it has been tried :data:`MAX_ATTEMPTS` times, with the reason saying so.
- :func:`finish` and :func:`fail` only touch a job the calling worker still holds, so a worker
  that was presumed dead and comes back cannot overwrite the new run's outcome.
- :func:`release_worker` re-queues (or fails, likewise) the jobs one worker holds, at once: its
  supervisor saw it die, or it is starting again under the same id and so holds nothing.

The re-queueing functions return ``(job id, attempt)`` pairs: the dead attempts, whose job folders
(``<data>/jobs/<job>-<attempt>-*``) the caller removes (:mod:`jumpstart_site.worker.folders`).
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

from sqlalchemy import Engine, and_, or_, select, update
from sqlalchemy.orm import Session, aliased

from .store.models import Job, JobState

__all__ = ["MAX_ATTEMPTS", "Claimed", "claim", "heartbeat", "finish", "fail", "requeue_stale",
           "requeue_stale_attempts", "release_worker", "rerun", "now"]

MAX_ATTEMPTS = 3
_REASON_MAX = 2000


def now() -> dt.datetime:
    """The current time, timezone-aware (UTC)."""
    return dt.datetime.now(dt.UTC)


@dataclass(frozen=True)
class Claimed:
    """A job this worker holds: its id, submission, protocol and attempt number (1-based)."""

    job_id: int
    submission_id: int
    protocol_id: str
    attempt: int


def claim(engine: Engine, worker_id: str) -> Claimed | None:
    """Take the oldest PENDING job (None when there is none)."""
    t = now()
    other = aliased(Job)  # not correlated with the UPDATE's own table
    pick = (select(other.id).where(other.state == JobState.PENDING)
            .order_by(other.created_at, other.id).limit(1))
    take = dict(state=JobState.RUNNING, worker_id=worker_id, claimed_at=t, heartbeat_at=t,
                attempts=Job.attempts + 1, reason="")
    with Session(engine) as s, s.begin():
        if engine.dialect.name == "postgresql":
            # lock one row, skipping rows other workers hold; inside an UPDATE's IN (...) the
            # planner may re-run a LIMIT subquery per row, so pick first, then update that row
            job_id = s.scalar(pick.with_for_update(skip_locked=True))
            if job_id is None:
                return None
            where = Job.id == job_id
        else:  # SQLite: one writer at a time; the subquery runs once inside the single UPDATE
            where = Job.id.in_(pick.scalar_subquery())
        row = s.execute(update(Job).where(where, Job.state == JobState.PENDING).values(**take)
                        .returning(Job.id, Job.submission_id, Job.protocol_id, Job.attempts)
                        .execution_options(synchronize_session=False)).first()
    return None if row is None else Claimed(row[0], row[1], row[2], row[3])


def _held(job_id: int, worker_id: str):  # noqa: ANN202 - a SQLAlchemy clause
    return and_(Job.id == job_id, Job.worker_id == worker_id, Job.state == JobState.RUNNING)


def heartbeat(engine: Engine, job_id: int, worker_id: str) -> bool:
    """Record that the worker is alive; False when the job is no longer this worker's."""
    with Session(engine) as s, s.begin():
        done = s.execute(update(Job).where(_held(job_id, worker_id)).values(heartbeat_at=now())
                         .execution_options(synchronize_session=False))
        return bool(done.rowcount)


def finish(engine: Engine, job_id: int, worker_id: str, reason: str = "") -> bool:
    """Mark the job FINISHED (False: the job is no longer this worker's; nothing changed)."""
    return _end(engine, job_id, worker_id, JobState.FINISHED, reason)


def fail(engine: Engine, job_id: int, worker_id: str, reason: str) -> bool:
    """Mark the job FAILED with its reason (False: no longer this worker's)."""
    return _end(engine, job_id, worker_id, JobState.FAILED, reason or "failed (no reason given)")


def _end(engine: Engine, job_id: int, worker_id: str, state: JobState, reason: str) -> bool:
    with Session(engine) as s, s.begin():
        done = s.execute(update(Job).where(_held(job_id, worker_id))
                         .values(state=state, reason=reason[:_REASON_MAX], finished_at=now())
                         .execution_options(synchronize_session=False))
        return bool(done.rowcount)


def requeue_stale(engine: Engine, timeout_s: float) -> list[int]:
    """Re-queue RUNNING jobs whose heartbeat is older than ``timeout_s``; return their ids.

    A job already tried :data:`MAX_ATTEMPTS` times is FAILED instead, with the reason.
    """
    return [job_id for job_id, _ in requeue_stale_attempts(engine, timeout_s)]


def requeue_stale_attempts(engine: Engine, timeout_s: float) -> list[tuple[int, int]]:
    """:func:`requeue_stale`, returning ``(job id, the attempt that died)`` pairs."""
    cutoff = now() - dt.timedelta(seconds=timeout_s)
    stale = and_(Job.state == JobState.RUNNING, or_(Job.heartbeat_at.is_(None), Job.heartbeat_at < cutoff))
    return _requeue(engine, stale, f"its worker stopped heartbeating {MAX_ATTEMPTS} times (died or was "
                                   "killed); not retried again",
                    f"re-queued: its worker stopped heartbeating for over {timeout_s:g} s")


def release_worker(engine: Engine, worker_id: str, why: str) -> list[tuple[int, int]]:
    """Re-queue the RUNNING jobs ``worker_id`` holds (FAILED after :data:`MAX_ATTEMPTS`).

    For a worker known to be dead (``why`` says how, e.g. ``its worker was killed by signal
    SIGKILL``) or one starting afresh under the same id; returns ``(job id, attempt)`` pairs.
    """
    held = and_(Job.state == JobState.RUNNING, Job.worker_id == worker_id)
    return _requeue(engine, held, f"{why}, {MAX_ATTEMPTS} times; not retried again", f"re-queued: {why}")


def _requeue(engine: Engine, where, fail_reason: str, requeue_reason: str) -> list[tuple[int, int]]:  # noqa: ANN001
    with Session(engine) as s, s.begin():
        rows = list(s.execute(select(Job.id, Job.attempts).where(where).with_for_update(skip_locked=True)))
        if not rows:
            return []
        ids = [r[0] for r in rows]
        s.execute(update(Job).where(Job.id.in_(ids), where, Job.attempts >= MAX_ATTEMPTS)
                  .values(state=JobState.FAILED, finished_at=now(), reason=fail_reason[:_REASON_MAX])
                  .execution_options(synchronize_session=False))
        s.execute(update(Job).where(Job.id.in_(ids), where)
                  .values(state=JobState.PENDING, worker_id=None, reason=requeue_reason[:_REASON_MAX])
                  .execution_options(synchronize_session=False))
    return [(int(r[0]), int(r[1])) for r in rows]


def rerun(engine: Engine, submission_id: int, protocol_id: str) -> int:
    """Queue a new job for a submission (a maintainer's re-run); return its id."""
    with Session(engine) as s, s.begin():
        job = Job(submission_id=submission_id, protocol_id=protocol_id, state=JobState.PENDING,
                  reason="re-run requested by a maintainer")
        s.add(job)
        s.flush()
        return int(job.id)

"""Worker health in the store (table ``workers``): who is alive, busy, restarting, or gone.

Every worker, wherever it runs, writes its own row: :func:`register` when it starts,
:func:`beat` at every poll of the queue and every tick of a running job, :func:`mark` when it
stops. ``serve --workers N``'s supervisor writes the rows of the workers it started:
:func:`spawned`, and :func:`died` with how the process ended and when it is tried again. The site
reads :func:`workers` and :func:`summary` (``GET /api/workers``, the submissions pages).

A worker is *alive* when its state is ``idle`` or ``busy`` and its last heartbeat is younger
than its ``stale_s`` (the timeout after which its jobs are re-queued): a worker killed without a
word (SIGKILL, a lost machine) turns ``lost`` once that much time has passed.

Worker ids are random (``w-`` + 12 hex digits): the pages and the API never show a host name.
"""

from __future__ import annotations

import datetime as dt
import os
import re
import secrets
import socket
from typing import Any

from sqlalchemy import Engine, delete, func, or_, select, update
from sqlalchemy.orm import Session

from ..errors import JobError
from ..store.models import Job, JobState, WorkerRecord, WorkerState

__all__ = ["new_worker_id", "check_worker_id", "register", "beat", "mark", "spawned", "died",
           "workers", "summary", "status", "prune", "now", "aware", "LIVE_STATES", "WORKER_ID_RE"]

WORKER_ID_RE = re.compile(r"^w-[0-9a-f]{12}$")
LIVE_STATES = (WorkerState.IDLE, WorkerState.BUSY)
_LIST_MAX = 100
_KEEP_DAYS = 7
_EXIT_MAX = 500


def now() -> dt.datetime:
    """The current time, timezone-aware (UTC)."""
    return dt.datetime.now(dt.UTC)


def aware(t: dt.datetime | None) -> dt.datetime | None:
    """``t`` as an aware UTC time (SQLite hands back naive ones; they were written in UTC)."""
    if t is None or t.tzinfo is not None:
        return t
    return t.replace(tzinfo=dt.UTC)


def new_worker_id() -> str:
    """A fresh random worker id, ``w-`` and 12 hex digits (nothing of the host in it)."""
    return f"w-{secrets.token_hex(6)}"


def check_worker_id(worker_id: str) -> str:
    """``worker_id`` if it is ``w-`` and 12 lowercase hex digits.

    Raises:
        JobError: any other string.
    """
    if not isinstance(worker_id, str) or not WORKER_ID_RE.match(worker_id):
        raise JobError(f"worker id {str(worker_id)[:40]!r} is not w- and 12 lowercase hex digits")
    return worker_id


def register(engine: Engine, worker_id: str, *, stale_s: float, start_method: str,
             supervised: bool = False, state: WorkerState = WorkerState.IDLE) -> None:
    """Record that this process (pid, host) now runs as ``worker_id``.

    ``state`` is ``starting`` while its fork server imports (then a :func:`beat` says ``idle``).
    A row the supervisor made keeps its restart count and last exit.
    """
    t = now()
    values = dict(pid=os.getpid(), host=socket.gethostname()[:255], state=state,
                  start_method=start_method, supervised=supervised, job_id=None, started_at=t,
                  heartbeat_at=t, stale_s=float(stale_s), retry_at=None)
    with Session(engine) as s, s.begin():
        row = s.get(WorkerRecord, worker_id)
        if row is None:
            s.add(WorkerRecord(id=worker_id, restarts=0, last_exit="", **values))
        else:
            for key, value in values.items():
                setattr(row, key, value)


def beat(engine: Engine, worker_id: str, state: WorkerState, job_id: int | None = None,
         start_method: str | None = None) -> None:
    """A heartbeat of this process as ``worker_id`` (``idle``, or ``busy`` with ``job_id``)."""
    values: dict[str, Any] = dict(state=state, job_id=job_id, heartbeat_at=now())
    if start_method is not None:
        values["start_method"] = start_method
    with Session(engine) as s, s.begin():
        s.execute(update(WorkerRecord).where(WorkerRecord.id == worker_id, WorkerRecord.pid == os.getpid())
                  .values(**values).execution_options(synchronize_session=False))


def mark(engine: Engine, worker_id: str, state: WorkerState, last_exit: str | None = None,
         pid: int | None = None) -> None:
    """Set the state of ``worker_id``'s row (only while ``pid``, default this process, owns it)."""
    values: dict[str, Any] = dict(state=state, job_id=None)
    if last_exit is not None:
        values["last_exit"] = last_exit[:_EXIT_MAX]
    with Session(engine) as s, s.begin():
        s.execute(update(WorkerRecord)
                  .where(WorkerRecord.id == worker_id, WorkerRecord.pid == (pid or os.getpid()))
                  .values(**values).execution_options(synchronize_session=False))


def spawned(engine: Engine, worker_id: str, pid: int, stale_s: float) -> None:
    """The supervisor started a process for ``worker_id`` (state ``starting``)."""
    t = now()
    values = dict(pid=pid, host=socket.gethostname()[:255], state=WorkerState.STARTING,
                  supervised=True, job_id=None, started_at=t, heartbeat_at=t, stale_s=float(stale_s),
                  retry_at=None)
    with Session(engine) as s, s.begin():
        row = s.get(WorkerRecord, worker_id)
        if row is None:
            s.add(WorkerRecord(id=worker_id, restarts=0, last_exit="", start_method="", **values))
        else:
            for key, value in values.items():
                setattr(row, key, value)


def died(engine: Engine, worker_id: str, *, last_exit: str, state: WorkerState,
         retry_at: dt.datetime | None, restarts: int) -> None:
    """The supervisor saw ``worker_id``'s process end: how, and when it starts it again."""
    with Session(engine) as s, s.begin():
        s.execute(update(WorkerRecord).where(WorkerRecord.id == worker_id)
                  .values(state=state, last_exit=last_exit[:_EXIT_MAX], retry_at=retry_at,
                          restarts=restarts, job_id=None)
                  .execution_options(synchronize_session=False))


def _age(t: dt.datetime | None, at: dt.datetime) -> float | None:
    t = aware(t)
    return None if t is None else max(0.0, (at - t).total_seconds())


def _view(r: WorkerRecord, at: dt.datetime) -> dict[str, Any]:
    age = _age(r.heartbeat_at, at)
    fresh = age is not None and age < r.stale_s
    state = WorkerState(r.state)
    alive = state in LIVE_STATES and fresh
    status = ("lost" if state in (*LIVE_STATES, WorkerState.STARTING) and not fresh else state.value)
    retry = aware(r.retry_at)
    return {"id": r.id, "pid": r.pid, "state": status, "alive": alive, "job_id": r.job_id if alive else None,
            "start_method": r.start_method or None, "supervised": r.supervised,
            "started_at": None if r.started_at is None else aware(r.started_at).isoformat(),
            "last_heartbeat_at": None if r.heartbeat_at is None else aware(r.heartbeat_at).isoformat(),
            "heartbeat_age_s": None if age is None else round(age, 1), "stale_s": r.stale_s,
            "restarts": r.restarts, "last_exit": r.last_exit or None,
            "retry_at": None if retry is None else retry.isoformat(),
            "retry_in_s": None if retry is None else round(max(0.0, (retry - at).total_seconds()), 1)}


def workers(s: Session, limit: int = _LIST_MAX) -> list[dict[str, Any]]:
    """The workers not stopped or heard from in the last day, latest heartbeat first.

    At most ``limit``; each: id, pid, state (``lost`` for a silent one), alive, job, start
    method, heartbeat time and age (s), stale timeout (s), restarts, last exit, next try.
    """
    at = now()
    since = at - dt.timedelta(days=1)
    rows = s.scalars(select(WorkerRecord)
                     .where(or_(WorkerRecord.state != WorkerState.STOPPED,
                                WorkerRecord.heartbeat_at >= since))
                     .order_by(WorkerRecord.heartbeat_at.desc().nulls_last(), WorkerRecord.id).limit(limit))
    return [_view(r, at) for r in rows]


def summary(s: Session) -> dict[str, Any]:
    """Counts over :func:`workers`, the youngest live heartbeat's age, and the rows.

    ``{"alive", "busy", "starting", "restarting", "crashing", "lost", "last_heartbeat_age_s",
    "workers"}``;
    the age is in seconds, None when no worker is alive.
    """
    rows = workers(s)
    live = [w for w in rows if w["alive"]]
    return {"alive": len(live), "busy": sum(1 for w in live if w["state"] == "busy"),
            "starting": sum(1 for w in rows if w["state"] == "starting"),
            "restarting": sum(1 for w in rows if w["state"] == "restarting"),
            "crashing": sum(1 for w in rows if w["state"] == "crashing"),
            "lost": sum(1 for w in rows if w["state"] == "lost"),
            "last_heartbeat_age_s": min((w["heartbeat_age_s"] for w in live), default=None),
            "workers": rows}


def status(s: Session) -> dict[str, Any]:
    """:func:`summary` with the queue's PENDING / RUNNING counts, ``waiting`` and one ``line``.

    ``waiting`` is ``"no live worker"`` while jobs are PENDING and no worker is alive (None
    otherwise); ``line`` is the sentence the pages show, e.g. ``workers: 2 alive (1 busy), last
    heartbeat 3 s ago``.
    """
    out = summary(s)
    counts = dict(s.execute(select(Job.state, func.count()).where(Job.state.in_([JobState.PENDING,
                                                                                 JobState.RUNNING]))
                            .group_by(Job.state)).all())
    pending, running = int(counts.get(JobState.PENDING, 0)), int(counts.get(JobState.RUNNING, 0))
    out.update(pending_jobs=pending, running_jobs=running,
               waiting="no live worker" if pending and not out["alive"] else None)
    parts = [f"workers: {out['alive']} alive" + (f" ({out['busy']} busy)" if out["busy"] else "")]
    if out["last_heartbeat_age_s"] is not None:
        parts[0] += f", last heartbeat {out['last_heartbeat_age_s']:.0f} s ago"
    for key, word in (("starting", "starting"), ("restarting", "restarting"),
                      ("crashing", "crashing at start (see the server's log)"),
                      ("lost", "lost (no heartbeat)")):
        if out[key]:
            parts.append(f"{out[key]} {word}")
    if out["waiting"]:
        parts.append(f"{pending} pending job(s) waiting: no live worker")
    out["line"] = "; ".join(parts)
    return out


def prune(engine: Engine, keep_days: float = _KEEP_DAYS) -> int:
    """Delete rows not heard from in ``keep_days`` days; how many."""
    cutoff = now() - dt.timedelta(days=keep_days)
    with Session(engine) as s, s.begin():
        done = s.execute(delete(WorkerRecord).where(or_(WorkerRecord.heartbeat_at < cutoff,
                                                        WorkerRecord.heartbeat_at.is_(None)))
                         .execution_options(synchronize_session=False))
        return int(done.rowcount or 0)

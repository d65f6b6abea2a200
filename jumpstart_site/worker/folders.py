"""Job folders under ``<data>/jobs/``: named, removed with their attempt, collected when abandoned.

A worker runs attempt ``a`` of job ``j`` in ``<data>/jobs/<j>-<a>-<6 hex>`` and removes it when the
attempt ends. A worker that dies cannot, so:

- whoever re-queues or ends a job removes the folders of its dead attempts
  (:func:`remove_attempts`: attempts up to the one that died; never a later, live one);
- each worker, when it starts, collects every folder whose attempt is not live
  (:func:`collect_abandoned`): live means the job is RUNNING *at that attempt* with a heartbeat
  younger than the stale timeout.

Only entries named like a job folder are touched; a link is unlinked, never followed.
"""

from __future__ import annotations

import os
import re
import secrets
import shutil
from pathlib import Path

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session

from ..store.models import Job, JobState
from .health import aware, now

__all__ = ["JOBS_DIR", "new_folder", "parse_name", "remove_attempts", "collect_abandoned"]

JOBS_DIR = "jobs"
_NAME = re.compile(r"^(\d{1,12})-(\d{1,6})-[0-9a-f]{6}$")


def new_folder(data_dir: Path, job_id: int, attempt: int) -> Path:
    """A fresh (not yet created) folder for attempt ``attempt`` of job ``job_id``."""
    return data_dir / JOBS_DIR / f"{job_id}-{attempt}-{secrets.token_hex(3)}"


def parse_name(name: str) -> tuple[int, int] | None:
    """``(job id, attempt)`` of a job folder's name; None for any other name."""
    m = _NAME.match(name)
    return None if m is None else (int(m.group(1)), int(m.group(2)))


def _remove(path: Path) -> bool:
    try:
        if path.is_symlink() or not path.is_dir():
            path.unlink()
        else:
            shutil.rmtree(path)
    except FileNotFoundError:
        return False
    except OSError:
        shutil.rmtree(path, ignore_errors=True)
    return not os.path.lexists(path)


def _entries(data_dir: Path) -> list[tuple[Path, int, int]]:
    root = data_dir / JOBS_DIR
    try:
        names = os.listdir(root)
    except (FileNotFoundError, NotADirectoryError):
        return []
    out = []
    for name in names:
        parsed = parse_name(name)
        if parsed is not None:
            out.append((root / name, *parsed))
    return out


def remove_attempts(data_dir: Path, job_id: int, up_to: int) -> list[str]:
    """Remove the folders of attempts ``1..up_to`` of ``job_id``; the names removed."""
    return [path.name for path, j, a in _entries(data_dir) if j == job_id and a <= up_to and _remove(path)]


def collect_abandoned(engine: Engine, data_dir: Path, stale_s: float) -> list[str]:
    """Remove every job folder whose attempt is not live (see the module docstring); the names."""
    entries = _entries(data_dir)
    if not entries:
        return []
    ids = sorted({j for _, j, _ in entries})
    with Session(engine) as s:
        rows = {r.id: (r.state, r.attempts, r.heartbeat_at)
                for r in s.execute(select(Job.id, Job.state, Job.attempts, Job.heartbeat_at)
                                   .where(Job.id.in_(ids)))}
    t = now()
    removed = []
    for path, job_id, attempt in entries:
        state, attempts, beat = rows.get(job_id, (None, None, None))
        beat = aware(beat)
        live = (state == JobState.RUNNING and attempts == attempt and beat is not None
                and (t - beat).total_seconds() < stale_s)
        if not live and _remove(path):
            removed.append(path.name)
    return removed

"""``GET /api/workers``: the evaluation workers' health and whether queued jobs are waiting.

The data is the ``workers`` table (:mod:`jumpstart_site.worker.health`): every worker writes its
own heartbeats there, wherever it runs, and ``serve --workers N``'s supervisor records deaths
and restarts. Worker ids are random; no host name, path or address is served.
"""

from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, Request
from pydantic import BaseModel, ConfigDict, Field

from .schemas import errors
from .worker import health

__all__ = ["router", "WorkerRow", "WorkersBody"]

router = APIRouter(prefix="/api", tags=["api"])

WorkerStatus = Literal["starting", "idle", "busy", "restarting", "crashing", "stopped", "lost"]


class WorkerRow(BaseModel):
    """One worker: ``lost`` is a live state whose heartbeat is older than ``stale_s``."""

    model_config = ConfigDict(extra="forbid")

    id: str = Field(description="random id, w- and 12 hex digits (as in jobs' worker_id)")
    pid: int | None = Field(description="its process id on its machine")
    state: WorkerStatus
    alive: bool = Field(description="idle or busy, with a heartbeat younger than stale_s")
    job_id: int | None = Field(description="the job it runs (alive and busy only)")
    start_method: str | None = Field(description="fork (pre-imported template) or spawn")
    supervised: bool = Field(description="started (and restarted) by serve --workers")
    started_at: str | None = Field(description="ISO 8601 with a time zone")
    last_heartbeat_at: str | None = Field(description="ISO 8601 with a time zone")
    heartbeat_age_s: float | None = Field(description="seconds since the last heartbeat")
    stale_s: float = Field(description="heartbeat timeout: its jobs are re-queued past it (s)")
    restarts: int = Field(description="times its supervisor started it again")
    last_exit: str | None = Field(description="how its last process ended, e.g. killed by signal SIGKILL")
    retry_at: str | None = Field(description="when its supervisor starts it again (restarting, crashing)")
    retry_in_s: float | None = Field(description="seconds until then")


class WorkersBody(BaseModel):
    """The workers' health and the queue they serve."""

    model_config = ConfigDict(extra="forbid")

    alive: int
    busy: int
    starting: int = Field(description="started, not yet ready (its fork server imports)")
    restarting: int = Field(description="dead and about to be started again")
    crashing: int = Field(description="died again and again at start; retried with the longest delay")
    lost: int = Field(description="silent past their heartbeat timeout")
    last_heartbeat_age_s: float | None = Field(description="the youngest live heartbeat's age (s)")
    pending_jobs: int
    running_jobs: int
    waiting: Literal["no live worker"] | None = Field(description="set while jobs are pending and no "
                                                                  "worker is alive")
    line: str = Field(description="the sentence the submissions pages show")
    workers: list[WorkerRow] = Field(description="not stopped, or heard from in the last day (at most 100)")


@router.get("/workers", response_model=WorkersBody, responses=errors(422, 500),
            summary="The evaluation workers: alive, busy, restarting, lost; restarts and last exits")
def api_workers(request: Request) -> dict[str, Any]:
    """Worker health, newest heartbeat first, and the PENDING / RUNNING job counts."""
    with request.app.state.site.sessions() as s:
        return health.status(s)

"""``serve --workers N``: start N worker processes and start each again when it dies, with back-off.

Each slot has a random worker id (:func:`~.health.new_worker_id`) that every restart of it
keeps, so ``/api/workers`` shows one row per slot with its restart count and how it last ended.
When a slot's process ends without being asked to, the supervisor

1. records the exit (``killed by signal SIGKILL``, ``exited with status 1``) in the row;
2. re-queues the jobs the dead process held at once (:func:`~jumpstart_site.queue.release_worker`;
   no waiting for the heartbeat timeout; failed after the third attempt, as ever) and removes
   their dead attempts' folders;
3. starts it again after a delay from :class:`Backoff`: ``initial_s``, doubling with each death
   that came within ``stable_s`` of its start, at most ``cap_s``; a process that stayed up
   ``stable_s`` starts the count afresh. After ``crash_after`` quick deaths in a row the row's
   state is ``crashing`` (the site shows it, and the supervisor says so once on stderr) and the
   slot is retried every ``cap_s`` — never in a hot loop, and back by itself once the cause
   (a database restart, a full disk) is gone.

All processes are started and ended by the supervisor's own thread (their death signal,
``PR_SET_PDEATHSIG``, follows the thread that started them). :meth:`Supervisor.stop` sends each
process group SIGTERM, waits, then SIGKILLs what is left.
"""

from __future__ import annotations

import datetime as dt
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from sqlalchemy import Engine

from .. import queue
from ..store.models import WorkerState
from . import folders, health
from .sandbox import die_with_parent, exit_reason

__all__ = ["Backoff", "Supervisor", "Slot"]

_POLL_S = 0.2
_STOP_GRACE_S = 10.0


@dataclass(frozen=True)
class Backoff:
    """How soon a dead worker is started again (seconds).

    Attributes:
        initial_s: delay after a first quick death.
        cap_s: the longest delay.
        stable_s: a process up this long resets the count of quick deaths.
        crash_after: quick deaths in a row after which the slot is reported ``crashing``.
    """

    initial_s: float = 1.0
    cap_s: float = 60.0
    stable_s: float = 60.0
    crash_after: int = 3

    def after(self, quick_deaths: int) -> float:
        """The delay before the next start, ``quick_deaths`` (>= 1) deaths in a row in."""
        return min(self.cap_s, self.initial_s * 2 ** max(0, quick_deaths - 1))

    def on_exit(self, uptime_s: float, quick_deaths: int) -> tuple[int, float, bool]:
        """``(quick deaths now, delay, crashing)`` after a death ``uptime_s`` after its start."""
        quick = quick_deaths + 1 if uptime_s < self.stable_s else 1
        return quick, self.after(quick), quick >= self.crash_after


@dataclass
class Slot:
    """One supervised worker: its id, process, and restart bookkeeping."""

    worker_id: str
    proc: subprocess.Popen | None = None
    started: float = 0.0
    restarts: int = 0
    quick_deaths: int = 0
    retry_at: float | None = 0.0  # monotonic time of the next start (None: running)
    reported: bool = False
    history: list[tuple[str, float]] = field(default_factory=list)  # (exit, delay) per death


class Supervisor:
    """Runs ``n`` worker processes (see the module docstring).

    Args:
        engine: the store (health rows, re-queues).
        argv: the command of one worker, given its worker id.
        n: how many.
        data_dir: the site's data folder (dead attempts' job folders are removed from it).
        stale_s: the workers' heartbeat timeout (recorded in their rows).
        backoff: restart delays.
        log: where one-line notices go (default stderr).
    """

    def __init__(self, engine: Engine, argv: Callable[[str], Sequence[str]], n: int, *,
                 data_dir: os.PathLike[str] | str, stale_s: float = 60.0, backoff: Backoff | None = None,
                 log: Callable[[str], None] | None = None, env: dict[str, str] | None = None):
        from pathlib import Path

        self.engine = engine
        self.argv = argv
        self.data_dir = Path(data_dir)
        self.stale_s = stale_s
        self.backoff = backoff or Backoff()
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.env = env
        self.slots = [Slot(health.new_worker_id()) for _ in range(n)]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    def start(self) -> None:
        """Start the supervising thread (it starts the workers)."""
        self._thread = threading.Thread(target=self._loop, name="jumpstart-worker-supervisor", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop every worker (SIGTERM, then SIGKILL after 10 s) and the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=_STOP_GRACE_S + 30)

    def pids(self) -> list[int | None]:
        """The running process of each slot (None: dead, waiting to be started again)."""
        with self._lock:
            return [s.proc.pid if s.proc is not None else None for s in self.slots]

    # ------------------------------------------------------------------ the thread
    def _loop(self) -> None:
        try:
            while not self._stop.is_set():
                for slot in self.slots:
                    self._tend(slot)
                self._stop.wait(_POLL_S)
        finally:
            self._end_all()

    def _tend(self, slot: Slot) -> None:
        try:
            if slot.proc is not None and slot.proc.poll() is not None:
                self._died(slot)
            if slot.proc is None and slot.retry_at is not None and time.monotonic() >= slot.retry_at:
                self._spawn(slot)
        except Exception as exc:  # noqa: BLE001 - the store may be down: keep supervising
            self.log(f"worker {slot.worker_id}: supervisor error ({type(exc).__name__}: {exc})")
            if slot.proc is None:
                slot.retry_at = time.monotonic() + self.backoff.cap_s

    def _spawn(self, slot: Slot) -> None:
        def detach() -> None:
            os.setsid()
            die_with_parent()

        proc = subprocess.Popen(list(self.argv(slot.worker_id)), preexec_fn=detach, env=self.env,
                                stdin=subprocess.DEVNULL)
        with self._lock:
            slot.proc, slot.started, slot.retry_at = proc, time.monotonic(), None
        health.spawned(self.engine, slot.worker_id, proc.pid, self.stale_s)

    def _died(self, slot: Slot) -> None:
        assert slot.proc is not None
        code, uptime = slot.proc.returncode, time.monotonic() - slot.started
        with self._lock:
            slot.proc = None
        how = f"{exit_reason(code)} after {uptime:.0f} s"
        slot.quick_deaths, delay, crashing = self.backoff.on_exit(uptime, slot.quick_deaths)
        slot.restarts += 1
        slot.retry_at = time.monotonic() + delay
        slot.history.append((how, delay))
        for job_id, attempt in queue.release_worker(self.engine, slot.worker_id,
                                                    f"its worker {slot.worker_id} {exit_reason(code)}"):
            gone = folders.remove_attempts(self.data_dir, job_id, attempt)
            self.log(f"job {job_id}: re-queued (its worker died)"
                     + (f"; removed {', '.join(gone)}" if gone else ""))
        state = WorkerState.CRASHING if crashing else WorkerState.RESTARTING
        health.died(self.engine, slot.worker_id, last_exit=how, state=state, restarts=slot.restarts,
                    retry_at=health.now() + dt.timedelta(seconds=delay))
        if crashing and not slot.reported:
            slot.reported = True
            self.log(f"worker {slot.worker_id}: died {slot.quick_deaths} times within "
                     f"{self.backoff.stable_s:g} s of starting (last: {how}); retried every "
                     f"{self.backoff.cap_s:g} s at most — see its output above")
        else:
            self.log(f"worker {slot.worker_id}: {how}; starting it again in {delay:g} s")
        if not crashing:
            slot.reported = False

    def _end_all(self) -> None:
        running = [s for s in self.slots if s.proc is not None and s.proc.poll() is None]
        for slot in running:
            try:
                os.killpg(slot.proc.pid, signal.SIGTERM)  # type: ignore[union-attr]
            except (ProcessLookupError, PermissionError):
                pass
        deadline = time.monotonic() + _STOP_GRACE_S
        for slot in running:
            assert slot.proc is not None
            try:
                slot.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(slot.proc.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
                slot.proc.wait()
        for slot in self.slots:
            pid = slot.proc.pid if slot.proc is not None else None
            with self._lock:
                slot.proc = None
            try:
                if pid is not None:
                    health.mark(self.engine, slot.worker_id, WorkerState.STOPPED, "stopped with the site",
                                pid=pid)
                why = f"its worker {slot.worker_id} stopped with the site"
                for job_id, attempt in queue.release_worker(self.engine, slot.worker_id, why):
                    folders.remove_attempts(self.data_dir, job_id, attempt)
            except Exception as exc:  # noqa: BLE001 - stopping goes on
                self.log(f"worker {slot.worker_id}: could not record its stop ({type(exc).__name__})")

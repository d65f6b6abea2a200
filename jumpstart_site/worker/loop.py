"""An evaluation worker: claim a job, verify the submission in a sandboxed child, record what it measured.

One worker runs one job at a time; start as many as the machines allow (``jumpstart-zoo worker``,
or ``jumpstart-zoo serve --workers N``), all on the same store (``--db``), blob folder
(``--data``) and zoo (``--zoo``). For a job the worker:

0. when it starts: records itself in the store (:mod:`.health`: random id, heartbeats; the
   site shows them), re-queues any job still held under its id, removes abandoned job folders
   (:mod:`.folders`), and starts its fork server (:mod:`.forkserver`: a template process that
   imported torch, d3rlpy, gymnasium, Minari and the harness once; ``start_method="spawn"``, or
   a template that cannot start, runs each child as a fresh interpreter instead);
1. re-queues jobs whose worker stopped heartbeating (removing their dead attempts' folders),
   then claims the oldest PENDING one;
2. copies the submission's verified blobs into a fresh job folder and writes ``job.json``;
3. runs :mod:`jumpstart_site.worker.child` in a fresh sandboxed child — forked from the template
   (:meth:`.forkserver.ForkServer.run`) or spawned (:func:`~.sandbox.run_sandboxed`), the same
   limits either way — heartbeating every tick; a job taken from it meanwhile (presumed dead)
   kills the child and is left alone;
4. on a result: publishes the policy into the zoo as ``<algorithm>/<dataset>/sub-<n>`` whose
   provenance's ``evaluation`` is the one the harness measured (the submitter's claims never
   reach the manifest), moves the MCAP log into the zoo, records the row in the zoo's
   ``evaluations.parquet`` and a ``verified`` result in the store; the job is FINISHED;
5. otherwise the job is FAILED with the child's typed error, or how it ended (limits).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from eval_harness.protocol import Protocol, list_protocols
from jumpstart_zoo.ids import format_policy_id

from .. import queue
from ..errors import JobError
from ..store import open_store
from ..store.models import Submission, Tier, VerifiedResult, WorkerState
from ..submissions.blobs import BlobStore
from ..submissions.service import JSON_MAX_BYTES, MODEL_MAX_BYTES
from . import child, folders, health
from .forkserver import ForkServer, ForkServerError
from .sandbox import Limits, Outcome, run_sandboxed

__all__ = ["WorkerConfig", "Worker", "submission_policy_id", "START_METHODS"]

_RESULT_MAX_BYTES = 8 * 2**20
#: ``fork``: children forked from a pre-imported template; ``spawn``: a fresh interpreter each.
START_METHODS = ("fork", "spawn")
#: Address space a forked child needs beyond the template's to run a small evaluation.
_MIN_HEADROOM_BYTES = 256 * 2**20


def submission_policy_id(algorithm: str, dataset: str, submission_id: int) -> str:
    """The id a verified submission is published under: ``<algorithm>/<dataset>/sub-<n>``."""
    return format_policy_id(algorithm, dataset, f"sub-{submission_id}")


@dataclass
class WorkerConfig:
    """Where a worker reads and writes, and how it runs jobs.

    Attributes:
        zoo: the local zoo folder verified policies are published into.
        db_url: the site's store.
        data_dir: the site's data folder (blobs, job folders).
        protocol: the site's official protocol (jobs name it by id).
        heartbeat_s: seconds between heartbeats while a job runs.
        stale_s: a RUNNING job without a heartbeat for this long is re-queued.
        poll_s: seconds between looks at an empty queue (and between idle heartbeats).
        limits: the child's resource limits (``address_space_bytes`` bounds the child's whole
            address space: with ``fork`` the template's pre-imported libraries count, and the
            worker refuses to start when the limit leaves the child under 256 MiB beyond them).
        start_method: ``fork`` (default) or ``spawn`` (see :data:`START_METHODS`).
    """

    zoo: Path
    db_url: str
    data_dir: Path
    protocol: Protocol
    heartbeat_s: float = 5.0
    stale_s: float = 60.0
    poll_s: float = 2.0
    limits: Limits = field(default_factory=Limits)
    start_method: str = "fork"


class Worker:
    """Claims and runs jobs until stopped (see the module docstring).

    Args:
        config: where it reads and writes, and how it runs jobs.
        console: where it logs (default stderr).
        worker_id: its id (``w-`` + 12 hex digits; default a new random one). ``serve``'s
            supervisor passes the same id to each restart of one worker.
        supervised: started by ``serve --workers`` (shown in its health row).

    Raises:
        JobError: an unknown ``start_method`` or a malformed ``worker_id``.
    """

    def __init__(self, config: WorkerConfig, console: Console | None = None, *,
                 worker_id: str | None = None, supervised: bool = False):
        if config.start_method not in START_METHODS:
            raise JobError(f"start method {config.start_method!r} is not one of: {', '.join(START_METHODS)}")
        self.config = config
        self.engine: Engine = open_store(config.db_url)
        self.blobs = BlobStore(config.data_dir)
        self.id = health.check_worker_id(worker_id) if worker_id is not None else health.new_worker_id()
        self.supervised = supervised
        self.console = console or Console(stderr=True)
        self.protocols = {p.id: p for p in list_protocols().values()}
        self.protocols[config.protocol.id] = config.protocol
        self.forkserver: ForkServer | None = None
        self.start_method = config.start_method
        #: True from just before a claim until its job is concluded (a stop request waits for it).
        self.busy = False
        self._started = False

    def start(self) -> None:
        """Register, release what this id held, collect abandoned folders, start the fork server.

        Idempotent (:meth:`run_once` calls it).

        Raises:
            JobError: with ``fork``, the address-space limit leaves a child under 256 MiB beyond
                what the template already maps.
        """
        if self._started:
            return
        self._started = True
        health.register(self.engine, self.id, stale_s=self.config.stale_s, state=WorkerState.STARTING,
                        start_method=self.config.start_method, supervised=self.supervised)
        for job_id, attempt in queue.release_worker(self.engine, self.id,
                                                    f"its worker {self.id} started again"):
            self._drop_attempts(job_id, attempt, "re-queued: its worker started again")
        removed = folders.collect_abandoned(self.engine, self.config.data_dir, self.config.stale_s)
        if removed:
            self.console.log(f"removed {len(removed)} abandoned job folder(s): "
                             + ", ".join(sorted(removed)[:10]))
        health.prune(self.engine)
        if self.config.start_method == "fork":
            try:
                self._start_forkserver()
            except JobError as exc:
                health.mark(self.engine, self.id, WorkerState.STOPPED, last_exit=str(exc))
                raise
        health.beat(self.engine, self.id, WorkerState.IDLE, start_method=self.start_method)

    def _start_forkserver(self) -> None:
        server = ForkServer(_child_env())
        try:
            server.start()
        except ForkServerError as exc:
            self.console.log(f"worker {self.id}: fork server unavailable ({exc}); each job starts a "
                             "fresh interpreter instead")
            self.forkserver, self.start_method = None, "spawn"
            return
        limit = self.config.limits.address_space_bytes
        if server.vm_bytes + _MIN_HEADROOM_BYTES > limit:
            server.close()
            raise JobError(f"the evaluation child's address-space limit ({limit / 2**30:.2f} GiB) leaves "
                           f"under {_MIN_HEADROOM_BYTES // 2**20} MiB beyond what the pre-imported template "
                           f"already maps ({server.vm_bytes / 2**30:.2f} GiB): raise --memory-gb, or use "
                           "--start spawn")
        self.console.log(f"worker {self.id}: fork server ready (imports {server.import_s:.1f} s, "
                         f"{server.vm_bytes / 2**30:.2f} GiB mapped)")
        self.forkserver, self.start_method = server, "fork"

    def close(self) -> None:
        """Stop the fork server and record this worker as stopped."""
        if self.forkserver is not None:
            self.forkserver.close()
            self.forkserver = None
        if self._started:
            health.mark(self.engine, self.id, WorkerState.STOPPED, last_exit="stopped on request")

    def _drop_attempts(self, job_id: int, attempt: int, what: str) -> None:
        gone = folders.remove_attempts(self.config.data_dir, job_id, attempt)
        self.console.log(f"job {job_id}: {what}" + (f"; removed {', '.join(gone)}" if gone else ""))

    def run_once(self) -> int | None:
        """Re-queue stale jobs, then claim and run one; its id (None: the queue was empty)."""
        self.start()
        health.beat(self.engine, self.id, WorkerState.IDLE)
        for job_id, attempt in queue.requeue_stale_attempts(self.engine, self.config.stale_s):
            self._drop_attempts(job_id, attempt, "re-queued (its worker stopped heartbeating)")
        self.busy = True
        try:
            claimed = queue.claim(self.engine, self.id)
            if claimed is None:
                return None
            health.beat(self.engine, self.id, WorkerState.BUSY, claimed.job_id)
            self.console.log(f"job {claimed.job_id}: claimed (submission {claimed.submission_id}, "
                             f"attempt {claimed.attempt})")
            try:
                self._run(claimed)
            finally:
                health.beat(self.engine, self.id, WorkerState.IDLE)
            return claimed.job_id
        finally:
            self.busy = False

    def run_forever(self, stop: threading.Event | None = None, max_jobs: int | None = None) -> int:
        """Run jobs until ``stop`` is set or ``max_jobs`` ran; return how many ran (then :meth:`close`)."""
        stop = stop or threading.Event()
        done = 0
        try:
            while not stop.is_set() and (max_jobs is None or done < max_jobs):
                if self.run_once() is None:
                    stop.wait(self.config.poll_s)
                else:
                    done += 1
        finally:
            self.close()
        return done

    # ------------------------------------------------------------------ one job
    def _sandboxed(self, folder: Path, tick: Any) -> Outcome:
        """Run the child on ``folder``: forked from the template, or spawned."""
        limits, tick_s = self.config.limits, self.config.heartbeat_s
        if self.start_method == "fork" and (self.forkserver is None or not self.forkserver.alive):
            self.console.log(f"worker {self.id}: the fork server is gone; starting it again")
            self._start_forkserver()
            health.beat(self.engine, self.id, WorkerState.BUSY, start_method=self.start_method)
        if self.forkserver is not None:
            try:
                return self.forkserver.run(folder, limits, tick=tick, tick_s=tick_s)
            except ForkServerError as exc:
                self.forkserver.close()
                raise JobError(f"the evaluation's template process failed ({exc}); the worker starts "
                               "a new one") from None
        return run_sandboxed([sys.executable, "-m", "jumpstart_site.worker.child", str(folder)],
                             limits, cwd=folder, env=_child_env(), tick=tick, tick_s=tick_s)

    def _run(self, c: queue.Claimed) -> None:
        folder = folders.new_folder(self.config.data_dir, c.job_id, c.attempt)
        try:
            with Session(self.engine) as s:
                sub = s.get(Submission, c.submission_id)
                if sub is None:
                    raise JobError(f"submission {c.submission_id} no longer exists")
                s.expunge(sub)
            protocol = self.protocols.get(c.protocol_id)
            if protocol is None:
                raise JobError(f"protocol {c.protocol_id} is not one this worker knows; known: "
                               + ", ".join(sorted(self.protocols)))
            pid = submission_policy_id(sub.algorithm, sub.dataset, sub.id)
            self._prepare(folder, sub, pid, protocol)
            alive = True

            def tick() -> bool:
                nonlocal alive
                alive = queue.heartbeat(self.engine, c.job_id, self.id)
                health.beat(self.engine, self.id, WorkerState.BUSY, c.job_id)
                return alive

            outcome = self._sandboxed(folder, tick)
            if not alive:
                self.console.log(f"job {c.job_id}: taken from this worker; left to the new run")
                return
            self._conclude(c, sub, pid, protocol, folder, outcome)
        except Exception as exc:  # noqa: BLE001 - every failure becomes the job's reason
            reason = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
            queue.fail(self.engine, c.job_id, self.id, reason)
            self.console.log(f"job {c.job_id}: FAILED ({reason[:200]})")
        finally:
            shutil.rmtree(folder, ignore_errors=True)
            folders.remove_attempts(self.config.data_dir, c.job_id, c.attempt - 1)  # earlier, dead ones

    def _prepare(self, folder: Path, sub: Submission, pid: str, protocol: Protocol) -> None:
        run_dir = folder / "run"
        run_dir.mkdir(parents=True)
        for name, sha, cap in (("model.safetensors", sub.model_sha256, MODEL_MAX_BYTES),
                               ("config.json", sub.config_sha256, JSON_MAX_BYTES),
                               ("provenance.json", sub.provenance_sha256, JSON_MAX_BYTES)):
            (run_dir / name).write_bytes(self.blobs.read(sha, cap))
        (folder / child.JOB_FILE).write_text(json.dumps({"policy_id": pid, "protocol": protocol.to_dict()}))

    def _conclude(self, c: queue.Claimed, sub: Submission, pid: str, protocol: Protocol,
                  folder: Path, outcome: Outcome) -> None:
        net = "network isolated" if outcome.network_isolated else "network NOT isolated (kernel refused)"
        result_path, error_path = folder / child.RESULT_FILE, folder / child.ERROR_FILE
        if outcome.returncode == 0 and result_path.is_file():
            doc = _read_result(result_path)
            score = self._record(c, sub, pid, protocol, folder, doc)
            reason = (f"verified under {protocol.name or protocol.id} ({protocol.id}): normalized score "
                      f"{'—' if score is None else f'{score:.3f}'} over {doc['row']['n_episodes']} "
                      f"episodes in {outcome.wall_s:.0f} s; {net}")
            queue.finish(self.engine, c.job_id, self.id, reason)
            self.console.log(f"job {c.job_id}: FINISHED ({reason})")
            return
        if error_path.is_file() and error_path.stat().st_size < 64 * 1024:
            err = json.loads(error_path.read_text())
            reason = f"{err.get('type', 'Error')}: {str(err.get('message', ''))[:1500]}"
        else:
            last = [ln for ln in outcome.stderr_tail.splitlines() if ln.strip()][-1:] or [""]
            reason = f"the evaluation {outcome.reason}" + (f": {last[0][:300]}" if last[0] else "")
        queue.fail(self.engine, c.job_id, self.id, reason)
        self.console.log(f"job {c.job_id}: FAILED ({reason[:200]})")

    def _record(self, c: queue.Claimed, sub: Submission, pid: str, protocol: Protocol, folder: Path,
                doc: dict[str, Any]) -> float | None:
        from jumpstart_zoo.manifest.evaluations import record_evaluations
        from jumpstart_zoo.registry.publish import prepare_run, publish_runs

        zoo = self.config.zoo
        run_dir = folder / "run"
        prov = json.loads((run_dir / "provenance.json").read_text())
        prov["evaluation"] = {**doc["evaluation"], "source": f"site submission {sub.id}, job {c.job_id}"}
        prov.pop("trial", None)  # a submission is not a trial of any sweep of this zoo
        (run_dir / "provenance.json").write_text(json.dumps(prov, sort_keys=True))
        publish_runs([prepare_run(run_dir, policy_id=pid, verify=False)], zoo, overwrite=True)
        row = dict(doc["row"])
        log = folder / child.LOG_FILE
        if log.is_file():
            dest = zoo / "logs" / "submissions" / pid.replace("/", "__") / f"{protocol.id}.mcap"
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(log), dest)
            row["mcap_path"] = str(dest)
        record_evaluations(zoo, [row])
        with Session(self.engine) as s, s.begin():
            s.add(VerifiedResult(job_id=c.job_id, submission_id=sub.id, policy_id=pid,
                                 algorithm=sub.algorithm, dataset=sub.dataset, protocol_id=protocol.id,
                                 tier=Tier.VERIFIED, normalized_score=row["normalized_score"],
                                 return_mean=row["return_mean"], return_std=row["return_std"],
                                 n_episodes=row["n_episodes"], returns=row["returns"],
                                 model_sha256=sub.model_sha256))
        return row["normalized_score"]


def _child_env() -> dict[str, str]:
    """The worker's environment with one BLAS / OpenMP thread, and no Rust backtraces.

    ``RUST_BACKTRACE`` is off: a Rust extension (safetensors) that panics at the address-space
    limit deadlocks symbolizing its backtrace (the allocation-error hook waits on the lock the
    panic hook holds); without it the child aborts and the job fails at once.
    """
    env = dict(os.environ)
    env.update({"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1",
                "RUST_BACKTRACE": "0"})
    return env


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _read_result(path: Path) -> dict[str, Any]:
    """The child's result, checked: bounded size, the fields the worker uses, finite numbers."""
    if path.stat().st_size > _RESULT_MAX_BYTES:
        raise JobError(f"the evaluation's result is over {_RESULT_MAX_BYTES} bytes")
    doc = json.loads(path.read_text())
    row = doc.get("row") if isinstance(doc, dict) else None
    if not isinstance(row, dict) or not isinstance(doc.get("evaluation"), dict):
        raise JobError("the evaluation's result lacks its row or evaluation")
    for key in ("normalized_score", "return_mean", "return_std"):
        if row.get(key) is not None and not _finite(row[key]):
            raise JobError(f"the evaluation's {key} is not a finite number")
    returns = row.get("returns")
    if not isinstance(returns, list) or len(returns) != row.get("n_episodes") or \
            not all(_finite(r) for r in returns):
        raise JobError("the evaluation's returns do not match its n_episodes")
    return doc


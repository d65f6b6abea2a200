"""Batch re-evaluation: many policies × one protocol, resumable, results recorded in the zoo.

Results land in ``<zoo>/manifests/evaluations.parquet`` keyed by (policy id, protocol id), one
atomic insert per finished policy: kill a batch and rerun it, and it skips what is recorded and
evaluates the rest — nothing duplicated, nothing lost. Policies run sequentially in this process
by default, on a local process pool (``workers > 1``), or as one Ray task each on a Ray cluster
(``executor="ray"``, :mod:`.ray_batch`).

This module is the one place of the batch's semantics for every executor: which policies
(:func:`plan_batch`), what is skipped, and the one writer (this process) that records each
result once — a second result for a (policy id, protocol id) recorded in this batch, e.g. from
a task that ran twice, is ignored (:attr:`BatchReport.duplicates`).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow.compute as pc

from .evaluate import EvalResult, evaluate
from .evaluation_rows import result_row
from .protocol import Protocol

__all__ = ["BatchReport", "result_row", "record_result", "plan_batch", "log_path", "batch_evaluate"]

#: Called after each recorded result: ``(policy id, Ray node id or None)``.
OnResult = Callable[[str, str | None], None]


@dataclass
class BatchReport:
    """What a batch did.

    Attributes:
        evaluated: ids evaluated and recorded now, in finishing order.
        skipped: ids already recorded under the protocol before the batch.
        failed: ``(id, "Type: message")`` of policies that failed (not recorded).
        duplicates: ids whose result arrived again after it was recorded (ignored).
        nodes: Ray executor: ``{id: Ray node id}`` of the node that produced each result.
    """

    evaluated: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    duplicates: list[str] = field(default_factory=list)
    nodes: dict[str, str] = field(default_factory=dict)


def record_result(result: EvalResult, zoo: str | Path) -> None:
    """Record one result in a local zoo's evaluations table (replacing the same key)."""
    from jumpstart_zoo.manifest.evaluations import record_evaluations

    record_evaluations(zoo, [result_row(result)])


def log_path(mcap_dir: str | Path, policy_id: str, protocol_id: str) -> Path:
    """Where a batch writes a policy's audit log: ``<mcap_dir>/<id with / → __>.<protocol id>.mcap``."""
    return Path(mcap_dir) / (policy_id.replace("/", "__") + f".{protocol_id}.mcap")


def _evaluate_one(pid: str, protocol_doc: dict[str, Any], zoo: str, mcap_dir: str | None,
                  device: str = "cpu:0") -> dict[str, Any]:
    protocol = Protocol.from_dict(protocol_doc)
    mcap = str(log_path(mcap_dir, pid, protocol.id)) if mcap_dir else None
    return result_row(evaluate(pid, protocol, zoo=zoo, mcap_path=mcap, progress=False, device=device))


def plan_batch(zoo: str | Path, protocol: Protocol,
               filters: dict[str, Any] | None = None) -> tuple[list[str], list[str]]:
    """``(to evaluate, already recorded)``: published ids matching ``filters``, sorted by id."""
    import jumpstart_zoo as jz
    from jumpstart_zoo.manifest.evaluations import read_evaluations

    ids = jz.list_policies(zoo=str(zoo), sort="id", ascending=True, **(filters or {}))["policy_id"].tolist()
    ev = read_evaluations(zoo)
    done = set(ev.filter(pc.equal(ev.column("protocol_id"), protocol.id)).column("policy_id").to_pylist())
    return [i for i in ids if i not in done], [i for i in ids if i in done]


def _write_log(path: Path, data: bytes) -> None:
    """Write an audit log that came back from a worker, atomically (temp file, then rename).

    Raises:
        McapFormatError: the bytes are not an MCAP file.
    """
    from .errors import McapFormatError

    if not isinstance(data, bytes) or data[:5] != b"\x89MCAP":
        raise McapFormatError(f"the worker's audit log for {path.name} is not an MCAP file")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".incoming-", suffix=".mcap")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def batch_evaluate(zoo: str | Path, protocol: Protocol, *, filters: dict[str, Any] | None = None,
                   mcap_dir: str | Path | None = None, workers: int = 1,
                   progress: bool = True, device: str | None = "cpu", executor: str = "local",
                   ray_address: str | None = None, ray_num_cpus: int | None = None,
                   cpus_per_task: float = 1.0, gpus_per_task: float = 0.0, max_retries: int = 3,
                   on_result: OnResult | None = None) -> BatchReport:
    """Re-evaluate every published policy matching ``filters`` under ``protocol``.

    Args:
        zoo: a local zoo.
        protocol: the protocol.
        filters: ``list_policies`` filters (``algorithm``, ``dataset``, ``collection``, ...).
        mcap_dir: write one audit log per policy here (:func:`log_path`).
        workers: local executor: worker processes (1 = this process).
        progress: a bar over policies.
        device: local executor: where the policies run (``cpu``, ``cuda``, ``cuda:N``,
            ``auto``), checked once before anything runs; every worker process uses it. The
            Ray executor takes ``cpu`` only: its tasks run on the GPU Ray assigns them
            (``gpus_per_task``).
        executor: ``local`` or ``ray`` (one Ray task per policy, :mod:`.ray_batch`).
        ray_address: Ray executor: ``auto``, ``<host>:<port>`` or ``ray://<host>:<port>``;
            None starts a local Ray of ``ray_num_cpus`` CPUs for the batch.
        ray_num_cpus: CPUs of that local Ray (default: all).
        cpus_per_task: Ray executor: CPUs each task declares.
        gpus_per_task: Ray executor: GPUs each task declares (> 0: it evaluates on ``cuda:0``,
            the GPU Ray assigned it).
        max_retries: Ray executor: reruns of a task whose worker or node died.
        on_result: called after each recorded result with ``(id, Ray node id or None)``.

    Returns:
        The report; a failing policy is reported, not recorded, and the batch goes on.

    Raises:
        DeviceError: a device this machine does not have.
        InvalidOption: an unknown executor, a bad Ray address or task resources, or a device
            other than ``cpu`` with the Ray executor.
    """
    from rich.progress import Progress

    from jumpstart_zoo.devices import resolve_device
    from jumpstart_zoo.errors import InvalidOption
    from jumpstart_zoo.manifest.evaluations import record_evaluations
    from jumpstart_zoo.ray_cluster import check_executor

    check_executor(executor)
    if executor == "local":
        if ray_address is not None:
            raise InvalidOption("executor", executor, ["ray"], reason="a Ray address needs executor 'ray'")
        device = resolve_device(device)
    else:
        from .ray_batch import check_ray_options

        check_ray_options(device=device, ray_address=ray_address, cpus_per_task=cpus_per_task,
                          gpus_per_task=gpus_per_task, max_retries=max_retries)
    zoo = str(Path(zoo))
    todo, skipped = plan_batch(zoo, protocol, filters)
    report = BatchReport(skipped=skipped)
    if mcap_dir:
        Path(mcap_dir).mkdir(parents=True, exist_ok=True)
    doc = protocol.to_dict()
    recorded: set[tuple[str, str]] = set()
    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(f"re-evaluating under {protocol.id}", total=len(todo))

        def finish(pid: str, row: dict[str, Any] | None, error: BaseException | str | None,
                   log: bytes | None = None, node: str | None = None) -> None:
            key = (pid, protocol.id)
            if key in recorded:  # the same result again (a task that ran twice): recorded once
                report.duplicates.append(pid)
                return
            try:
                if error is None and row is not None and log is not None and mcap_dir:
                    path = log_path(mcap_dir, pid, protocol.id)
                    _write_log(path, log)
                    row = {**row, "mcap_path": str(path)}
                if error is None:
                    record_evaluations(zoo, [row])
            except Exception as exc:  # a row or log this process refuses fails that policy only
                error = exc
            if error is not None:
                report.failed.append((pid, error if isinstance(error, str)
                                      else f"{type(error).__name__}: {error}"))
            else:
                recorded.add(key)
                report.evaluated.append(pid)
                if node is not None:
                    report.nodes[pid] = node
                if on_result is not None:
                    on_result(pid, node)
            bar.advance(task)

        if executor == "ray":
            from .ray_batch import ray_outcomes

            for outcome in ray_outcomes(zoo, todo, protocol, want_log=bool(mcap_dir),
                                        address=ray_address, num_cpus=ray_num_cpus,
                                        cpus_per_task=cpus_per_task, gpus_per_task=gpus_per_task,
                                        max_retries=max_retries):
                finish(outcome.policy_id, outcome.row, outcome.error, outcome.log, outcome.node)
        elif workers <= 1:
            for pid in todo:
                try:
                    finish(pid, _evaluate_one(pid, doc, zoo, str(mcap_dir) if mcap_dir else None,
                                              device), None)
                except Exception as exc:  # one bad policy must not stop the batch
                    finish(pid, None, exc)
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                futures = {pool.submit(_evaluate_one, pid, doc, zoo,
                                       str(mcap_dir) if mcap_dir else None, device): pid
                           for pid in todo}
                for fut in as_completed(futures):
                    exc = fut.exception()
                    finish(futures[fut], None if exc else fut.result(), exc)
    return report

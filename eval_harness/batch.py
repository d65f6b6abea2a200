"""Batch re-evaluation: many policies × one protocol, resumable, results recorded in the zoo.

Results land in ``<zoo>/manifests/evaluations.parquet`` keyed by (policy id, protocol id), one
atomic insert per finished policy: kill a batch and rerun it, and it skips what is recorded and
evaluates the rest — nothing duplicated, nothing lost. Policies run sequentially in this process
by default, or on a local process pool (``workers > 1``).
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow.compute as pc

from .evaluate import EvalResult, evaluate
from .protocol import Protocol

__all__ = ["BatchReport", "result_row", "record_result", "batch_evaluate"]


@dataclass
class BatchReport:
    """What a batch did: ids evaluated now, ids already recorded, failures ``(id, error)``."""

    evaluated: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)


def result_row(result: EvalResult) -> dict[str, Any]:
    """The evaluations-table row of a result."""
    import json

    return {"policy_id": result.policy_id, "protocol_id": result.protocol_id,
            "protocol": json.dumps(result.protocol.to_dict(), sort_keys=True),
            "normalized_score": result.normalized_score, "return_mean": result.return_mean,
            "return_std": result.return_std, "n_episodes": len(result.returns),
            "returns": result.returns, "lengths": result.lengths, "seeds": result.seeds,
            "r_random": result.r_random, "r_expert": result.r_expert, "env_id": result.env_id,
            "model_sha256": result.weights_sha256.get("model.safetensors"),
            "mcap_path": result.mcap_path, "steps_per_s": result.steps_per_s}


def record_result(result: EvalResult, zoo: str | Path) -> None:
    """Record one result in a local zoo's evaluations table (replacing the same key)."""
    from jumpstart_zoo.manifest.evaluations import record_evaluations

    record_evaluations(zoo, [result_row(result)])


def _evaluate_one(pid: str, protocol_doc: dict[str, Any], zoo: str, mcap_dir: str | None,
                  device: str = "cpu:0") -> dict[str, Any]:
    protocol = Protocol.from_dict(protocol_doc)
    mcap = str(Path(mcap_dir) / (pid.replace("/", "__") + f".{protocol.id}.mcap")) if mcap_dir else None
    return result_row(evaluate(pid, protocol, zoo=zoo, mcap_path=mcap, progress=False, device=device))


def batch_evaluate(zoo: str | Path, protocol: Protocol, *, filters: dict[str, Any] | None = None,
                   mcap_dir: str | Path | None = None, workers: int = 1,
                   progress: bool = True, device: str | None = "cpu") -> BatchReport:
    """Re-evaluate every published policy matching ``filters`` under ``protocol``.

    Args:
        zoo: a local zoo.
        protocol: the protocol.
        filters: ``list_policies`` filters (``algorithm``, ``dataset``, ``collection``, ...).
        mcap_dir: write one audit log per policy here.
        workers: worker processes (1 = this process).
        progress: a bar over policies.
        device: where the policies run (``cpu``, ``cuda``, ``cuda:N``, ``auto``), checked once
            before anything runs; every worker process uses it.

    Returns:
        The report; a failing policy is reported, not recorded, and the batch goes on.

    Raises:
        DeviceError: a device this machine does not have.
    """
    from rich.progress import Progress

    import jumpstart_zoo as jz
    from jumpstart_zoo.devices import resolve_device
    from jumpstart_zoo.manifest.evaluations import read_evaluations, record_evaluations

    device = resolve_device(device)
    zoo = str(Path(zoo))
    ids = jz.list_policies(zoo=zoo, sort="id", ascending=True, **(filters or {}))["policy_id"].tolist()
    ev = read_evaluations(zoo)
    done = set(ev.filter(pc.equal(ev.column("protocol_id"), protocol.id)).column("policy_id").to_pylist())
    report = BatchReport(skipped=[i for i in ids if i in done])
    todo = [i for i in ids if i not in done]
    if mcap_dir:
        Path(mcap_dir).mkdir(parents=True, exist_ok=True)
    doc = protocol.to_dict()
    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(f"re-evaluating under {protocol.id}", total=len(todo))

        def finish(pid: str, row: dict[str, Any] | None, error: BaseException | None) -> None:
            if error is not None:
                report.failed.append((pid, f"{type(error).__name__}: {error}"))
            else:
                record_evaluations(zoo, [row])
                report.evaluated.append(pid)
            bar.advance(task)

        if workers <= 1:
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

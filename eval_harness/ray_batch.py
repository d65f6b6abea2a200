"""The Ray executor of a batch re-evaluation: one Ray task per policy, results back as values.

:func:`eval_harness.batch.batch_evaluate` decides what runs and records every result (it is
the batch's only writer); this module only turns the to-do list into outcomes.

No shared filesystem is assumed, and a task never sees the zoo's path:

- the driver reads each policy's four artifact files from the zoo, checks them against the
  manifest's sha256 (:meth:`jumpstart_zoo.Registry.info` verifies config and provenance) and
  ships their bytes in the task's arguments; the task checks the sha256 again before it
  rebuilds the policy, so a policy corrupted on the way is refused, never scored;
- datasets are **not** shipped: every worker needs this package, the env packages and the
  same Minari datasets (under its ``MINARI_DATASETS_PATH``; the driver's value is forwarded,
  see :data:`jumpstart_zoo.ray_cluster.FORWARDED_ENV`). The driver sends the content sha256
  of its own copy (:func:`~jumpstart_zoo.datasets.minari_io.content_sha256`) and the task
  refuses a dataset whose content differs (``IntegrityError``, reported as that policy's
  failure);
- the driver computes each env's reference returns once (its references cache) and ships the
  cache, so workers score against exactly the driver's references;
- the task returns the evaluations-table row and, when a log is asked for, the MCAP file's
  bytes; the driver writes both.

Each task declares ``cpus_per_task`` CPUs and ``gpus_per_task`` GPUs, is spread over the
cluster's nodes (``SPREAD``) and is retried ``max_retries`` times when its worker or node dies
(never for an exception of the evaluation itself: that is the policy's failure). At most
``window`` tasks are in flight, so the driver holds a bounded number of policies' bytes.
"""

from __future__ import annotations

import hashlib
import math
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .protocol import Protocol

__all__ = ["Outcome", "check_ray_options", "task_payload", "evaluate_shipped", "ray_outcomes"]

#: Tasks in flight at once (per batch), at least this many or twice the cluster's CPUs.
MIN_WINDOW = 8


@dataclass
class Outcome:
    """One policy's outcome as the driver sees it.

    Attributes:
        policy_id: the policy.
        row: its evaluations-table row (None on failure).
        error: ``"Type: message"`` on failure, else None.
        log: the MCAP audit log's bytes, when one was asked for.
        node: the Ray node id that ran the task that produced it.
    """

    policy_id: str
    row: dict[str, Any] | None
    error: str | None
    log: bytes | None = None
    node: str | None = None


def check_ray_options(*, device: Any, ray_address: Any, cpus_per_task: Any, gpus_per_task: Any,
                      max_retries: Any) -> None:
    """Refuse bad Ray executor options before anything runs.

    Raises:
        InvalidOption: a device other than ``cpu``, a malformed or unreachable address,
            non-positive CPUs, negative GPUs or retries.
    """
    from jumpstart_zoo.errors import InvalidOption
    from jumpstart_zoo.ray_cluster import check_address

    if device not in (None, "cpu"):
        raise InvalidOption("device", device, ["cpu"],
                            reason="with --executor ray a task runs on the GPU Ray assigns it: "
                                   "ask for one with --gpus-per-task")
    for name, value, low in (("cpus-per-task", cpus_per_task, 0.0),
                             ("gpus-per-task", gpus_per_task, -1.0)):
        ok = (isinstance(value, int | float) and not isinstance(value, bool)
              and math.isfinite(value) and value > low and value <= 1024)
        if not ok:
            raise InvalidOption(name, value, ["a number > 0" if low == 0 else "a number >= 0"])
    if isinstance(max_retries, bool) or not isinstance(max_retries, int) or not 0 <= max_retries <= 100:
        raise InvalidOption("max-retries", max_retries, ["an integer from 0 to 100"])
    if ray_address is not None:
        check_address(ray_address)


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def task_payload(registry: Any, policy_id: str, dataset_sha256: dict[str, str]) -> dict[str, Any]:
    """What the driver ships for one policy: its verified files and the dataset's content hash.

    Args:
        registry: the zoo's :class:`jumpstart_zoo.Registry` (a local zoo).
        policy_id: the policy.
        dataset_sha256: ``{dataset name: content sha256}``, filled on first use of a dataset.

    Returns:
        ``{"policy_id", "dataset", "dataset_sha256", "files": {name: bytes},
        "sha256": {name: hex}}`` — no path of the driver's machine.

    Raises:
        IntegrityError: a file's bytes differ from the manifest; PolicyNotFound, ArtifactError.
    """
    from jumpstart_zoo.datasets.minari_io import content_sha256, load_dataset
    from jumpstart_zoo.errors import IntegrityError

    info = registry.info(policy_id)
    files, sha = {}, {}
    for f in info.files:
        data = Path(f["path"]).read_bytes()
        if _sha(data) != f["sha256"]:
            raise IntegrityError(f["path"], f["sha256"], _sha(data))
        files[f["name"]], sha[f["name"]] = data, f["sha256"]
    name = info.provenance["dataset"]["name"]
    if name not in dataset_sha256:
        dataset_sha256[name] = content_sha256(load_dataset(name))
    return {"policy_id": info.policy_id, "dataset": name, "dataset_sha256": dataset_sha256[name],
            "files": files, "sha256": sha}


def evaluate_shipped(payload: dict[str, Any], protocol_doc: dict[str, Any], references: bytes | None,
                     want_log: bool, device: str = "cpu") -> dict[str, Any]:
    """Evaluate a shipped policy where this runs (a Ray task's body); writes only temp files.

    Returns:
        ``{"row": evaluations-table row, "log": MCAP bytes | None}``.

    Raises:
        IntegrityError: a shipped file, or this machine's copy of the dataset, differs from
            the driver's; whatever :func:`~eval_harness.evaluate.evaluate` raises.
    """
    from jumpstart_zoo.artifacts.files import (
        CONFIG_FILE,
        MODEL_FILE,
        parse_json,
        read_tensors,
        validate_config,
    )
    from jumpstart_zoo.backends import get_backend
    from jumpstart_zoo.datasets.minari_io import content_sha256, load_dataset
    from jumpstart_zoo.errors import IntegrityError

    from .evaluate import evaluate
    from .evaluation_rows import result_row

    pid = payload["policy_id"]
    files, sha = payload["files"], payload["sha256"]
    for name, data in files.items():
        if _sha(data) != sha.get(name):
            raise IntegrityError(f"{pid}/{name}", str(sha.get(name)), _sha(data),
                                 detail="the bytes changed between the driver and this worker")
    name = payload["dataset"]
    local = content_sha256(load_dataset(name))
    if local != payload["dataset_sha256"]:
        raise IntegrityError(f"dataset {name} on this worker", payload["dataset_sha256"], local,
                             detail="the worker's copy of the dataset differs from the driver's; "
                                    "install the same dataset under its MINARI_DATASETS_PATH")
    where = f"{pid} (shipped)"
    config = validate_config(parse_json(files[CONFIG_FILE], f"{where}/{CONFIG_FILE}"), where)
    tensors = read_tensors(files[MODEL_FILE], files[CONFIG_FILE], f"{where}/{MODEL_FILE}")
    backend = get_backend(config["backend"])
    policy = backend.policy(backend.build(config, tensors, device=device), config,
                            policy_id=pid, files=sha)
    with tempfile.TemporaryDirectory(prefix="jumpstart-batch-") as tmp:
        refs = Path(tmp) / "references.json"
        if references is not None:
            refs.write_bytes(references)
        log = Path(tmp) / "log.mcap" if want_log else None
        result = evaluate(policy, Protocol.from_dict(protocol_doc), dataset=name, mcap_path=log,
                          references_cache=refs, progress=False, device=device)
        row = result_row(result)
        row["mcap_path"] = None
        return {"row": row, "log": log.read_bytes() if log is not None else None}


def _task(payload: dict[str, Any], protocol_doc: dict[str, Any], references: bytes | None,
          want_log: bool, device: str) -> dict[str, Any]:
    """The Ray task: :func:`evaluate_shipped`, plus the node it ran on."""
    import ray
    import torch

    torch.set_num_threads(1)
    out = evaluate_shipped(payload, protocol_doc, references, want_log, device)
    out["node"] = ray.get_runtime_context().get_node_id()
    return out


def _warm_references(zoo: str, todo: list[str], protocol: Protocol) -> bytes | None:
    """Compute (or find cached) the references of every dataset in the batch; the cache's bytes."""
    import jumpstart_zoo as jz
    from jumpstart_zoo.datasets.minari_io import content_sha256, load_dataset

    from .envs import env_info
    from .references import get_references, references_path

    names = set()
    reg = jz.Registry(zoo)
    for pid in todo:
        try:
            names.add(reg.info(pid).provenance["dataset"]["name"])
        except Exception:  # noqa: S112 (that policy fails when its payload is built)
            continue
    for name in sorted(names):
        try:
            ds = load_dataset(name)
            get_references(env_info(name, protocol, ds), ds, content_sha256(ds))
        except Exception:  # noqa: S112 (the worker computes them, or reports the failure)
            continue
    path = references_path()
    return path.read_bytes() if path.exists() else None


def _accepted(pid: str, protocol: Protocol, value: Any) -> Outcome:
    """Check a task's return value before the driver records it (a worker is not trusted)."""
    row = value.get("row") if isinstance(value, dict) else None
    log = value.get("log") if isinstance(value, dict) else None
    node = value.get("node") if isinstance(value, dict) else None
    if not isinstance(row, dict):
        return Outcome(pid, None, "ValueError: the task returned no evaluation row")
    if row.get("policy_id") != pid or row.get("protocol_id") != protocol.id:
        return Outcome(pid, None, f"ValueError: the task returned a result for "
                                  f"{str(row.get('policy_id'))[:200]!r} under "
                                  f"{str(row.get('protocol_id'))[:80]!r}, not {pid!r} under "
                                  f"{protocol.id!r}")
    if log is not None and not isinstance(log, bytes):
        return Outcome(pid, None, "ValueError: the task's audit log is not bytes")
    return Outcome(pid, row, None, log, node if isinstance(node, str) else None)


def _reason(exc: BaseException) -> str:
    """``Type: message`` of the original exception inside a Ray task error."""
    cause = getattr(exc, "cause", None)
    if isinstance(cause, BaseException):
        exc = cause
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[-1] if text else ''}"[:2000]


def ray_outcomes(zoo: str, todo: list[str], protocol: Protocol, *, want_log: bool,
                 address: str | None = None, num_cpus: int | None = None,
                 cpus_per_task: float = 1.0, gpus_per_task: float = 0.0,
                 max_retries: int = 3, window: int | None = None) -> Iterator[Outcome]:
    """Evaluate ``todo`` as Ray tasks; yield each policy's outcome as it arrives (any order).

    Args:
        zoo: the local zoo (read here, by the driver, only).
        todo: policy ids to evaluate.
        protocol: the protocol.
        want_log: return each policy's MCAP audit log.
        address: the cluster (None: a local Ray of ``num_cpus`` CPUs for this batch).
        num_cpus: CPUs of that local Ray.
        cpus_per_task: CPUs each task declares.
        gpus_per_task: GPUs each task declares (> 0: it evaluates on ``cuda:0``).
        max_retries: reruns of a task whose worker or node died.
        window: tasks in flight (default: max(:data:`MIN_WINDOW`, 2 × cluster CPUs)).

    Yields:
        One :class:`Outcome` per id in ``todo``.
    """
    import ray

    import jumpstart_zoo as jz
    from jumpstart_zoo.ray_cluster import connected

    if not todo:
        return
    references = _warm_references(zoo, todo, protocol)
    registry = jz.Registry(zoo)
    device = "cuda:0" if gpus_per_task > 0 else "cpu"
    doc = protocol.to_dict()
    hashes: dict[str, str] = {}
    with connected(address, num_cpus=num_cpus):
        remote = ray.remote(_task).options(
            num_cpus=cpus_per_task, num_gpus=gpus_per_task, max_retries=max_retries,
            retry_exceptions=False, scheduling_strategy="SPREAD")
        refs_ref = ray.put(references)
        width = window or max(MIN_WINDOW, 2 * int(ray.cluster_resources().get("CPU", 1)))
        queue = list(todo)
        pending: dict[Any, str] = {}
        while queue or pending:
            while queue and len(pending) < width:
                pid = queue.pop(0)
                try:
                    payload = task_payload(registry, pid, hashes)
                except Exception as exc:  # this policy fails; the batch goes on
                    yield Outcome(pid, None, f"{type(exc).__name__}: {exc}")
                    continue
                pending[remote.remote(payload, doc, refs_ref, want_log, device)] = pid
            if not pending:
                continue
            [done], _ = ray.wait(list(pending), num_returns=1)
            pid = pending.pop(done)
            try:
                value = ray.get(done)
            except Exception as exc:  # the evaluation raised, or retries ran out
                yield Outcome(pid, None, _reason(exc))
                continue
            yield _accepted(pid, protocol, value)

"""The sandboxed child of a verification job: rebuild the submitted policy, run the harness, write the result.

``python -m jumpstart_site.worker.child <job folder>`` reads ``job.json`` (written by the worker:
policy id to give it, dataset, protocol document) and ``run/`` (the three submitted files, copied
from verified blobs), then:

1. validates ``config.json`` / ``provenance.json`` again and checks the weights' header binds this
   config (:func:`~jumpstart_zoo.artifacts.files.read_tensors`);
2. builds the module from the config and loads the tensors strictly: every name and shape must be
   the config's (a mismatch fails the job with the backend's message, before any episode);
3. evaluates it with :func:`eval_harness.evaluate` under the site's protocol, logging every
   rollout to ``log.mcap``;
4. writes ``result.json`` atomically (the worker validates it before use).

Exit status 0 with a result, 3 with ``error.json`` (a typed error: the reason the job shows).
"""

from __future__ import annotations

import json
import os
import sys
import traceback
from pathlib import Path
from typing import Any

__all__ = ["main", "preload", "PRELOAD", "RESULT_FILE", "ERROR_FILE", "JOB_FILE", "LOG_FILE"]

JOB_FILE = "job.json"
RESULT_FILE = "result.json"
ERROR_FILE = "error.json"
LOG_FILE = "log.mcap"
EXIT_REFUSED = 3


def _write(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, sort_keys=True))
    os.replace(tmp, path)


#: What a job imports, imported once by the fork server's template (:func:`preload`).
PRELOAD = (
    "numpy", "torch", "torch._dynamo", "torch._decomp.decompositions", "torch._refs", "torch._prims",
    "d3rlpy", "gymnasium", "minari", "mujoco", "safetensors.torch", "mcap", "mcap_protobuf",
    "zstandard", "PIL.Image",
    "gymnasium.envs.mujoco", "gymnasium.envs.classic_control", "gymnasium.wrappers",
    "eval_harness", "eval_harness.evaluate", "eval_harness.batch", "eval_harness.protocol",
    "eval_harness.envs", "eval_harness.runner", "eval_harness.scoring", "eval_harness.references",
    "eval_harness.mcap_log", "eval_harness.foxglove_channels", "eval_harness.video",
    "jumpstart_zoo.artifacts.files", "jumpstart_zoo.backends", "jumpstart_zoo.backends.d3rlpy_backend",
    "jumpstart_zoo.chunked.backend", "jumpstart_zoo.hashing", "jumpstart_zoo.train.schedules",
    "jumpstart_zoo.datasets.minari_io", "jumpstart_zoo.preprocessing", "jumpstart_zoo.policy",
    "jumpstart_zoo.versions", "jumpstart_zoo.devices", "jumpstart_zoo.backends.d3rlpy_policy",
    "filelock", "google.protobuf.descriptor_pb2", "mcap.writer", "mcap_protobuf.schema",
    "minari.dataset._storages.hdf5_storage",
)


def preload() -> None:
    """Import what a job needs and fill the process-wide caches that hold no job data.

    Run once by the fork server's template before it forks any child: module imports, the
    backends, the d3rlpy factories, the env registrations (ALE, Gymnasium-Robotics) and the
    installed library versions. No torch operation runs (its thread pools stay unstarted) and
    nothing is read from a job folder, a dataset or the store.
    """
    import importlib

    for name in PRELOAD:
        importlib.import_module(name)
    import torch

    from jumpstart_zoo.backends import backend_names, get_backend
    from jumpstart_zoo.env_packages import register_env_packages
    from jumpstart_zoo.train.schedules import register_d3rlpy_factories
    from jumpstart_zoo.versions import library_versions

    torch.set_num_threads(1)
    register_d3rlpy_factories()
    register_env_packages()
    for name in backend_names():
        get_backend(name)
    library_versions()
    _import_env_modules()


def _import_env_modules() -> None:
    """Import the module of every catalog env's entry point (``gymnasium.make`` would, per job)."""
    import importlib

    import gymnasium as gym

    from jumpstart_zoo import catalog

    modules = set()
    for env_id in {e.env_id for e in catalog.entries()}:
        try:
            point = gym.spec(env_id).entry_point
        except gym.error.Error:
            continue
        if isinstance(point, str) and ":" in point:
            modules.add(point.split(":", 1)[0])
    for name in sorted(modules):
        try:
            importlib.import_module(name)
        except ImportError:  # an optional env package: its jobs import it themselves
            pass


def run(folder: Path) -> dict[str, Any]:
    """Steps 1–3 for the job in ``folder``; the result document."""
    from eval_harness import evaluate
    from eval_harness.batch import result_row
    from eval_harness.protocol import Protocol
    from jumpstart_zoo.artifacts.files import (
        CONFIG_FILE,
        MODEL_FILE,
        parse_json,
        read_tensors,
        validate_config,
        validate_provenance,
    )
    from jumpstart_zoo.backends import get_backend
    from jumpstart_zoo.hashing import sha256_bytes
    from jumpstart_zoo.train.schedules import register_d3rlpy_factories

    job = json.loads((folder / JOB_FILE).read_text())
    run_dir = folder / "run"
    config_bytes = (run_dir / CONFIG_FILE).read_bytes()
    model_bytes = (run_dir / MODEL_FILE).read_bytes()
    config = validate_config(parse_json(config_bytes, CONFIG_FILE), CONFIG_FILE)
    provenance = validate_provenance(parse_json((run_dir / "provenance.json").read_bytes(),
                                                "provenance.json"), "provenance.json")
    tensors = read_tensors(model_bytes, config_bytes, MODEL_FILE)
    register_d3rlpy_factories()
    backend = get_backend(config["backend"])
    module = backend.build(config, tensors)
    files = {CONFIG_FILE: sha256_bytes(config_bytes), MODEL_FILE: sha256_bytes(model_bytes)}
    policy = backend.policy(module, config, policy_id=job["policy_id"], files=files)
    protocol = Protocol.from_dict(job["protocol"], "the site's protocol")
    result = evaluate(policy, protocol, dataset=provenance["dataset"]["name"],
                      mcap_path=folder / LOG_FILE, progress=False)
    row = result_row(result)
    row["policy_id"] = job["policy_id"]
    return {"row": row, "evaluation": result.evaluation_doc(), "dataset": result.dataset}


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    args = sys.argv[1:] if argv is None else argv
    folder = Path(args[0])
    from jumpstart_zoo.errors import JumpStartZooError

    try:
        doc = run(folder)
    except JumpStartZooError as exc:  # the submission's fault: its reason is shown
        _write(folder / ERROR_FILE, {"type": type(exc).__name__, "message": " ".join(str(exc).split())})
        return EXIT_REFUSED
    except Exception as exc:  # noqa: BLE001 - anything else: recorded, the job fails with it
        traceback.print_exc()
        _write(folder / ERROR_FILE, {"type": type(exc).__name__,
                                     "message": " ".join(str(exc).split())[:1000]})
        return EXIT_REFUSED
    _write(folder / RESULT_FILE, doc)
    return 0


if __name__ == "__main__":
    sys.stdout.flush()
    code = main()
    sys.stderr.flush()
    os._exit(code)  # skip interpreter teardown (native thread pools can abort there)

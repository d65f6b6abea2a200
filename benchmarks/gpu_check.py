"""GPU check: train on CUDA, publish, reload on the CPU, compare actions; steps/s GPU vs CPU.

For each algorithm (default ``iql,dt,act``: two d3rlpy families, an MLP actor-critic and a
transformer, and one native chunked policy at the ``small`` preset) on the demo
InvertedPendulum expert data (``jumpstart_zoo.datasets.demo.generate``):

1. train ``--steps`` gradient steps on ``cuda:0`` and the same steps, seed and settings on the
   CPU (``torch.set_num_threads(os.cpu_count())``), each timed by the trainer's own wall clock
   (``wall_time_s``, seconds; the GPU figure includes CUDA's warm-up in the first steps);
2. export and publish the GPU-trained run into a temporary zoo, then ``jz.load`` it twice:
   ``device="cpu"`` and ``device="cuda:0"``;
3. act deterministically on the same batch of ``--batch`` dataset observations (fresh policy
   state, one step) with both and compare: ``np.allclose(cpu, gpu, rtol, atol)``, default
   ``rtol = atol = 1e-4`` in action units (float32 kernels sum in different orders on the two
   devices; TF32 is switched off for the check so matmuls stay IEEE float32).

Prints one JSON document: per algorithm ``gpu_steps_per_s``, ``cpu_steps_per_s``,
``speedup`` (GPU / CPU), ``max_abs_diff`` (action units), ``allclose`` and the provenance's
recorded ``device``; exits 1 when any comparison fails. Without CUDA it prints
``{"skipped": true, "reason": ...}`` and exits 0, training nothing.

Usage: python benchmarks/gpu_check.py [--steps 300] [--batch 256] [--algorithms iql,dt,act]
       [--rtol 1e-4] [--atol 1e-4]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

DATASET = "demo-invertedpendulum-expert"
#: Fixed settings per algorithm (everything else: the study's defaults).
FIXED: dict[str, dict[str, Any]] = {"act": {"model": "small"}}


def _observations(n: int) -> np.ndarray:
    """The first ``n`` observations of the demo dataset, ``(n, obs_dim)`` float32."""
    from jumpstart_zoo.datasets.minari_io import load_dataset

    rows = []
    for episode in load_dataset(DATASET).iterate_episodes():
        rows.append(np.asarray(episode.observations[:-1], dtype=np.float32))
        if sum(len(r) for r in rows) >= n:
            break
    return np.concatenate(rows)[:n]


def check(algorithm: str, steps: int, obs: np.ndarray, zoo: Path, runs: Path,
          rtol: float, atol: float) -> dict[str, Any]:
    """Train ``algorithm`` on GPU and CPU, publish the GPU run, compare its actions on both."""
    import jumpstart_zoo as jz
    from jumpstart_zoo.train.d3rlpy_run import export_run
    from jumpstart_zoo.train.pipeline import train_run

    kw = dict(n_steps=steps, seed=0, d3rlpy_kwargs=dict(FIXED.get(algorithm, {})) or None,
              hyperparameters=None, show_progress=False)
    gpu_run = train_run(algorithm, DATASET, device="cuda:0", **kw)
    cpu_run = train_run(algorithm, DATASET, device="cpu", **kw)
    run_dir = export_run(gpu_run, runs / algorithm)
    [pid] = jz.publish(run_dir, zoo=zoo)
    acts = {}
    for device in ("cpu", "cuda:0"):
        policy = jz.load(pid, zoo=zoo, device=device)
        policy.reset()
        acts[device] = np.asarray(policy.act(obs, deterministic=True), dtype=np.float64)
    diff = float(np.max(np.abs(acts["cpu"] - acts["cuda:0"])))
    return {
        "policy_id": pid,
        "steps": steps,
        "gpu_steps_per_s": steps / gpu_run.wall_time_s,
        "cpu_steps_per_s": steps / cpu_run.wall_time_s,
        "speedup": cpu_run.wall_time_s / gpu_run.wall_time_s,
        "max_abs_diff": diff,
        "allclose": bool(np.allclose(acts["cpu"], acts["cuda:0"], rtol=rtol, atol=atol)),
        "provenance_device": jz.info(pid, zoo=zoo).provenance.get("device"),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="gradient steps per run")
    parser.add_argument("--batch", type=int, default=256, help="observations compared")
    parser.add_argument("--algorithms", default="iql,dt,act")
    parser.add_argument("--rtol", type=float, default=1e-4)
    parser.add_argument("--atol", type=float, default=1e-4, help="action units")
    args = parser.parse_args()
    if args.steps < 1 or args.batch < 1:
        parser.error("--steps and --batch must be >= 1")
    import torch

    if not torch.cuda.is_available():
        print(json.dumps({"skipped": True, "reason": "CUDA is not available "
                          f"(torch {torch.__version__}, CUDA build {torch.version.cuda})"}))
        return 0
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    algorithms = [a for a in args.algorithms.split(",") if a]
    with tempfile.TemporaryDirectory(prefix="gpu-check-") as tmp:
        os.environ["JUMPSTART_ZOO_HOME"] = str(Path(tmp) / "home")
        os.environ["MINARI_DATASETS_PATH"] = str(Path(tmp) / "minari")
        from jumpstart_zoo.datasets import demo
        from jumpstart_zoo.train.d3rlpy_run import quiet_d3rlpy

        quiet_d3rlpy()
        demo.generate(DATASET)
        obs = _observations(args.batch)
        results = {a: check(a, args.steps, obs, Path(tmp) / "zoo", Path(tmp) / "runs",
                            args.rtol, args.atol) for a in algorithms}
    doc = {"skipped": False, "device": torch.cuda.get_device_name(0), "torch": torch.__version__,
           "dataset": DATASET, "observations": int(obs.shape[0]), "rtol": args.rtol,
           "atol": args.atol, "results": results}
    print(json.dumps(doc, indent=1))
    return 0 if all(r["allclose"] for r in results.values()) else 1


if __name__ == "__main__":
    sys.exit(main())

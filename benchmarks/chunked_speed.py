"""Chunked policies on CPU: training gradient steps/s and harness inference cost, beside BC.

1. Training: gradient steps/s of ACT, VQ-BeT and Diffusion Policy at the model presets given
   by ``--sizes`` (default ``study,small``: the study's sizes from ``manifests/study/*.json``
   and the demo's), on the demo InvertedPendulum expert data (batch 64, chunk 8), measured over
   ``--steps`` steps after 3 warm-up steps: one over the median step time (each step timed by
   the trainer's ``elapsed_s`` metric, so a step slowed by another process on a shared machine
   moves the median little; the min / median / max step times are printed too). BC's rate:
   ``benchmarks/train_overhead.py``. ``--steps`` is at most 17, so that every step is logged.
   VQ-BeT's figure mixes its three stages as a run does (``vqvae_step_ratio`` 0.25).
2. Inference: milliseconds per environment step of ``policy.act`` at batch 100 (the harness's
   vectorized batch) for ``action_horizon`` 1 and 4, averaged over ``--act-steps`` steps from
   fresh queues, one torch thread (as in the harness), at the presets given by
   ``--inference-sizes`` (default ``study,small``; Diffusion: 20 DDIM steps), with BC's cost in
   the same run. With horizon 4 a chunked policy re-plans every fourth step, so its per-step
   cost is about a quarter of horizon 1's.

Usage: python benchmarks/chunked_speed.py [--steps 17] [--act-steps 40]
       [--sizes study,small] [--inference-sizes study,small]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=17)
    parser.add_argument("--act-steps", type=int, default=40)
    parser.add_argument("--sizes", default="study,small", help="presets whose training rate to measure")
    parser.add_argument("--inference-sizes", default="study,small", help="presets whose act() cost to measure")
    args = parser.parse_args()
    if not 1 <= args.steps <= 17:
        parser.error("--steps must be in [1, 17]: the trainer logs every step of runs of <= 20 steps")
    import torch

    torch.set_num_threads(max(1, os.cpu_count() or 1))
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("JUMPSTART_ZOO_HOME", str(Path(tmp) / "home"))
        import jumpstart_zoo as jz
        from jumpstart_zoo.chunked.base_models import resolve_model
        from jumpstart_zoo.chunked.train import train_chunked
        from jumpstart_zoo.datasets import demo
        from jumpstart_zoo.train.d3rlpy_run import export_run, quiet_d3rlpy, train
        from jumpstart_zoo.train.pipeline import train_and_publish

        quiet_d3rlpy()
        name = "demo-invertedpendulum-expert"
        demo.generate(name)
        sizes = [s for s in args.sizes.split(",") if s]
        inference_sizes = [s for s in args.inference_sizes.split(",") if s]
        rows = []
        # BC's training rate is measured by benchmarks/train_overhead.py (a warm/full difference
        # of d3rlpy's fit times is below timer resolution at these step counts).
        hps = {"act": {"chunk_size": 8}, "vqbet": {"chunk_size": 8},
               "diffusion": {"chunk_size": 8, "diffusion_steps": 100, "inference_steps": 20}}
        for algo, hp in hps.items():
            for size in sizes:
                resolve_model(algo, size)  # a typo fails here, not after the first runs
                fixed = {"batch_size": 64, "model": size}
                run = train_chunked(algo, name, n_steps=3 + args.steps, hyperparameters=hp, fixed=fixed)
                times = [m["elapsed_s"] for _, m in run.fit_metrics]  # after each step (all logged)
                durations = np.diff(times)[2:]  # the steps after the 3 warm-up steps
                params = sum(p.numel() for p in run.algo.module.parameters())
                rows.append({"algorithm": algo, "size": size, "parameters": params,
                             "steps_per_s": 1.0 / float(np.median(durations)),
                             "step_ms_min_median_max": [round(1000 * float(f(durations)), 1)
                                                        for f in (np.min, np.median, np.max)]})
        print(json.dumps({"training": rows}, indent=1), flush=True)

        torch.set_num_threads(1)  # as in the harness
        obs = np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32)
        zoo = Path(tmp) / "zoo"
        bc_run = train("bc", name, n_steps=3, seed=0, d3rlpy_kwargs={"batch_size": 64})
        jz.publish(export_run(bc_run, Path(tmp) / "bc-run"), zoo=zoo)
        timing = [{"algorithm": "bc", "action_horizon": None,
                   "ms_per_step": _act_ms(jz.load(f"bc/{name}/seed-0", zoo=zoo), obs, args.act_steps)}]
        trial = 0
        for algo, hp in hps.items():
            for size in inference_sizes:
                for horizon in (1, 4):
                    trial += 1
                    pid, _ = train_and_publish(algo, name, hyperparameters={**hp, "action_horizon": horizon},
                                               d3rlpy_kwargs={"batch_size": 64, "model": size},
                                               steps=2, evaluate=False, zoo=zoo, trial=trial,
                                               show_progress=False)
                    timing.append({"algorithm": algo, "action_horizon": horizon, "model": size,
                                   "ms_per_step": _act_ms(jz.load(pid, zoo=zoo), obs, args.act_steps)})
        base = timing[0]["ms_per_step"]
        for t in timing:
            t["vs_bc"] = t["ms_per_step"] / base
        print(json.dumps({"inference_batch_100": timing}, indent=1))


def _act_ms(policy, obs: np.ndarray, steps: int) -> float:
    policy.reset()
    policy.act(obs)  # warm-up (and first plan)
    policy.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        policy.act(obs)
    return (time.perf_counter() - t0) / steps * 1000


if __name__ == "__main__":
    main()

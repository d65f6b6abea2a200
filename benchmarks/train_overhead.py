"""Training overhead: gradient steps/s of our entry point vs. calling d3rlpy directly.

Same algorithm, same d3rlpy config, same data (the demo InvertedPendulum expert set), run
alternately in one process; medians of ``--repeats`` runs. Ours = ``jumpstart_zoo.train
.d3rlpy_run.train`` (dataset load, recipe, the study's fixed settings and hyperparameter
mapping, content hash, fit); direct = d3rlpy's ``create`` + ``fit`` called by hand with the very
config object and MDPDataset that ``train`` built in the first timed run (``TrainedRun.algo
.config``, ``TrainedRun.data.mdp``: the study's optimizer, LR schedule over ``--steps``,
encoders, scalers and preprocessing), with ``train``'s own ``fit`` arguments. Wall time covers
``create`` + ``fit`` for direct, and the whole ``train`` call for ours (so ours pays its dataset
preparation too). Beside wall time, each run's CPU seconds (``time.process_time``, all of this
process's threads) are reported: on a shared machine other jobs stretch wall time, much less the
CPU time the work itself takes (``ratio`` = direct / ours wall time, ``cpu_ratio`` the same in
CPU seconds; 1 = no overhead).

Usage: python benchmarks/train_overhead.py [--algorithms iql,bc,cql] [--steps 1000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algorithms", default="iql,bc,cql")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("JUMPSTART_ZOO_HOME", str(Path(tmp) / "home"))
        import d3rlpy
        import torch

        from jumpstart_zoo.datasets import demo
        from jumpstart_zoo.train.d3rlpy_run import quiet_d3rlpy, train

        quiet_d3rlpy()
        name = "demo-invertedpendulum-expert"
        demo.generate(name)
        for algo_name in args.algorithms.split(","):
            params = {"bc": {"learning_rate": 1e-3}, "iql": {"expectile": 0.7},
                      "cql": {"conservative_weight": 5.0}}.get(algo_name, {})
            kwargs = {"batch_size": 256}
            ours, direct, ours_cpu, direct_cpu, built = [], [], [], [], {}

            def run_ours() -> None:
                t0, c0 = time.perf_counter(), time.process_time()
                run = train(algo_name, name, n_steps=args.steps, seed=0, hyperparameters=params,
                            d3rlpy_kwargs=kwargs)
                ours.append(time.perf_counter() - t0)
                ours_cpu.append(time.process_time() - c0)
                built.setdefault("config", run.algo.config)  # what train built, used as is
                built.setdefault("mdp", run.data.mdp)

            def run_direct() -> None:
                t0, c0 = time.perf_counter(), time.process_time()
                d3rlpy.seed(0)
                algo = built["config"].create(device="cpu:0")
                algo.fit(built["mdp"], n_steps=args.steps, n_steps_per_epoch=args.steps,
                         show_progress=False, save_interval=args.steps + 1,
                         logger_adapter=d3rlpy.logging.NoopAdapterFactory())
                direct.append(time.perf_counter() - t0)
                direct_cpu.append(time.process_time() - c0)

            for i in range(args.repeats):  # alternate the order to cancel drift on a busy machine
                for fn in ((run_ours, run_direct) if i % 2 == 0 else (run_direct, run_ours)):
                    fn()
            o, d = statistics.median(ours), statistics.median(direct)
            oc, dc = statistics.median(ours_cpu), statistics.median(direct_cpu)
            config = built["config"]
            print(json.dumps({"algorithm": algo_name, "steps": args.steps, "repeats": args.repeats,
                              "config": type(config).__name__, "batch_size": config.batch_size,
                              "observation_scaler": type(config.observation_scaler).__name__,
                              "ours_steps_per_s": round(args.steps / o, 1),
                              "direct_steps_per_s": round(args.steps / d, 1),
                              "ratio": round(d / o, 3),
                              "ours_cpu_s": round(oc, 2), "direct_cpu_s": round(dc, 2),
                              "cpu_ratio": round(dc / oc, 3), "torch_threads": torch.get_num_threads()}),
                  flush=True)


if __name__ == "__main__":
    main()

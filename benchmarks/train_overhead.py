"""Training overhead: gradient steps/s of our entry point vs. calling d3rlpy directly.

Same algorithm, same d3rlpy config, same data (the demo InvertedPendulum expert set), run
alternately in one process; medians of ``--repeats`` runs. Ours = ``jumpstart_zoo.train
.d3rlpy_run.train`` (dataset load, recipe, hyperparameter mapping, fit); direct = ``algo.fit``
on the MDPDataset built once, outside the timing. Wall time covers the fit call only for
direct, and the whole ``train`` call for ours (so ours pays its dataset preparation too).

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

        from jumpstart_zoo.datasets import demo
        from jumpstart_zoo.datasets.convert import to_mdp_dataset
        from jumpstart_zoo.datasets.minari_io import load_dataset
        from jumpstart_zoo.train.d3rlpy_run import make_d3rlpy_config, quiet_d3rlpy, train
        from jumpstart_zoo.train.hyperparameters import to_d3rlpy

        quiet_d3rlpy()
        name = "demo-invertedpendulum-expert"
        demo.generate(name)
        mdp = to_mdp_dataset(load_dataset(name)).mdp
        for algo_name in args.algorithms.split(","):
            params = {"bc": {"learning_rate": 1e-3}, "iql": {"expectile": 0.7},
                      "cql": {"conservative_weight": 5.0}}.get(algo_name, {})
            kwargs = {"batch_size": 256}
            ours, direct = [], []
            def run_ours() -> None:
                t0 = time.perf_counter()
                train(algo_name, name, n_steps=args.steps, seed=0, hyperparameters=params,
                      d3rlpy_kwargs=kwargs)
                ours.append(time.perf_counter() - t0)

            def run_direct() -> None:
                mapped = to_d3rlpy(algo_name, "continuous", params)
                d3rlpy.seed(0)
                algo = make_d3rlpy_config(algo_name, "continuous", {**mapped.kwargs, **kwargs}).create(device="cpu:0")
                t0 = time.perf_counter()
                algo.fit(mdp, n_steps=args.steps, n_steps_per_epoch=args.steps, show_progress=False,
                         logger_adapter=d3rlpy.logging.NoopAdapterFactory())
                direct.append(time.perf_counter() - t0)

            for i in range(args.repeats):  # alternate the order to cancel drift on a busy machine
                for fn in ((run_ours, run_direct) if i % 2 == 0 else (run_direct, run_ours)):
                    fn()
            o, d = statistics.median(ours), statistics.median(direct)
            print(json.dumps({"algorithm": algo_name, "steps": args.steps, "repeats": args.repeats,
                              "ours_steps_per_s": round(args.steps / o, 1),
                              "direct_steps_per_s": round(args.steps / d, 1),
                              "ratio": round(d / o, 3)}), flush=True)


if __name__ == "__main__":
    main()

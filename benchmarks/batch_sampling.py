"""Mini-batch sampling: d3rlpy's ``MDPDataset`` sampler vs. our vectorized ``ArrayReplayBuffer``.

Same arrays (the demo InvertedPendulum expert set, converted by ``to_mdp_dataset``), same seeds,
run alternately in one process. Two figures: ``sample`` times ``--batches`` calls of
``sample_transition_batch(256)`` alone; ``fit`` times a whole d3rlpy BC fit of ``--steps``
gradient steps at batch 256 on each buffer (d3rlpy's own loop, its own seeding), in wall and CPU
seconds, medians of ``--repeats``. ``speedup`` = d3rlpy's time / ours. The two fits also end on
the same weights (printed: ``same_weights``), since the batches are the same.

Usage: python benchmarks/batch_sampling.py [--batches 2000] [--steps 2000] [--repeats 3]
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
    parser.add_argument("--batches", type=int, default=2000)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("JUMPSTART_ZOO_HOME", str(Path(tmp) / "home"))
        import d3rlpy
        import numpy as np
        import torch
        from d3rlpy.dataset import MDPDataset

        from jumpstart_zoo import catalog
        from jumpstart_zoo.datasets import demo
        from jumpstart_zoo.datasets.convert import to_mdp_dataset
        from jumpstart_zoo.datasets.minari_io import load_dataset
        from jumpstart_zoo.preprocessing import default_recipe
        from jumpstart_zoo.train.d3rlpy_run import quiet_d3rlpy

        quiet_d3rlpy()
        torch.set_num_threads(1)
        name = "demo-invertedpendulum-expert"
        demo.generate(name)
        ds = load_dataset(name)
        ours = to_mdp_dataset(ds, recipe=default_recipe(catalog.get(name).domain,
                                                        ds.observation_space)).mdp
        episodes = ours.episodes
        theirs = MDPDataset(
            observations=np.concatenate([e.observations for e in episodes]),
            actions=np.concatenate([e.actions for e in episodes]),
            rewards=np.concatenate([e.rewards for e in episodes]),
            terminals=np.concatenate([np.eye(1, e.size(), e.size() - 1)[0] * e.terminated
                                      for e in episodes]).astype(np.float32),
            timeouts=np.concatenate([np.eye(1, e.size(), e.size() - 1)[0] * (not e.terminated)
                                     for e in episodes]).astype(np.float32))
        figures: dict[str, dict[str, list[float]]] = {k: {"d3rlpy": [], "ours": []}
                                                       for k in ("sample", "fit", "fit_cpu")}
        weights: dict[str, list] = {}
        for _ in range(args.repeats):
            for label, buffer in (("d3rlpy", theirs), ("ours", ours)):
                np.random.seed(0)
                t0 = time.perf_counter()
                for _ in range(args.batches):
                    buffer.sample_transition_batch(256)
                figures["sample"][label].append(time.perf_counter() - t0)
                algo = d3rlpy.algos.BCConfig(batch_size=256).create(device="cpu:0")
                d3rlpy.seed(0)
                t0, c0 = time.perf_counter(), time.process_time()
                algo.fit(buffer, n_steps=args.steps, n_steps_per_epoch=args.steps,
                         show_progress=False, save_interval=10**9, experiment_name="bench",
                         logger_adapter=d3rlpy.logging.NoopAdapterFactory())
                figures["fit"][label].append(time.perf_counter() - t0)
                figures["fit_cpu"][label].append(time.process_time() - c0)
                weights[label] = [p.detach().clone() for p in algo.impl.modules.imitator.parameters()]
        same = all(torch.equal(a, b) for a, b in zip(weights["d3rlpy"], weights["ours"], strict=True))
        out: dict[str, object] = {"dataset": name, "transitions": ours.transition_count,
                                  "batches": args.batches, "steps": args.steps,
                                  "repeats": args.repeats, "same_weights": same}
        for key, pair in figures.items():
            d, o = statistics.median(pair["d3rlpy"]), statistics.median(pair["ours"])
            out[key] = {"d3rlpy_s": round(d, 3), "ours_s": round(o, 3), "speedup": round(d / o, 2)}
        print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()

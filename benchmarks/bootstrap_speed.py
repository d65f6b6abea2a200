"""Stratified bootstrap: one draw per replicate (the old loop) against the batched draw, side by side.

Prints, per metric and score shape, the milliseconds of each and their ratio, and checks the two
give the same interval (same indices, same order).

    .venv/bin/python benchmarks/bootstrap_speed.py [--reps 1000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from jumpstart_zoo.analysis import metrics as m


def _loop(x: np.ndarray, metric, rng: np.random.Generator, reps: int) -> tuple[float, float, float]:
    x = np.atleast_2d(x)
    runs, tasks = x.shape
    stats = np.empty(reps)
    for b in range(reps):
        if runs == 1:
            stats[b] = metric(x[0, rng.integers(0, tasks, size=tasks)])
        else:
            idx = rng.integers(0, runs, size=(runs, tasks))
            stats[b] = metric(np.take_along_axis(x, idx, axis=0))
    low, high = np.quantile(stats, [0.025, 0.975])
    return metric(x), float(low), float(high)


def main() -> None:
    """Time both bootstraps for IQM, optimality gap, mean and median."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=1000)
    args = ap.parse_args()
    data = {"(37,)": np.random.default_rng(1).normal(size=37),
            "(5, 23)": np.random.default_rng(2).normal(size=(5, 23))}
    print(f"{'metric':16s} {'shape':8s} {'loop ms':>9s} {'batched ms':>11s} {'ratio':>7s}")
    for metric in (m.iqm, m.optimality_gap, m.mean, m.median):
        for shape, x in data.items():
            t = time.perf_counter()
            want = _loop(x, metric, np.random.default_rng(7), args.reps)
            loop = time.perf_counter() - t
            t = time.perf_counter()
            got = m.stratified_bootstrap_ci(x, metric, np.random.default_rng(7), reps=args.reps)
            batched = time.perf_counter() - t
            assert np.allclose(got, want, rtol=0, atol=1e-12), (metric.__name__, got, want)
            print(f"{metric.__name__:16s} {shape:8s} {loop * 1e3:9.1f} {batched * 1e3:11.1f} "
                  f"{loop / batched:6.0f}x")


if __name__ == "__main__":
    main()

"""The README's main job: build the embedded demo zoo from datasets the project generates.

1. Generate the offline demo suite with Minari's ``DataCollector`` (seeded, deterministic).
2. Train short d3rlpy runs: BC, BCP, BCQ, CQL, DT, IQL, ReBRAC on the continuous
   InvertedPendulum expert data; BC on the PointMaze U-maze planner data; the discrete BC, BCP,
   BCQ, CQL, DT on CartPole.
3. Publish them into the default zoo (``$JUMPSTART_ZOO_HOME/zoo``) in one atomic commit.
4. List the zoo, load one policy by id (weights verified) and act with it in the real env.

``make demo`` then evaluates that policy with the harness (``jumpstart-eval run ... --mcap``) and
audits the log (``jumpstart-eval audit``); this package never imports the harness.

Run with ``make demo`` or ``jumpstart-zoo demo``.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from .paths import default_zoo, zoo_home

__all__ = ["DEMO_RUNS", "run_demo"]

#: (algorithm, dataset, gradient steps, d3rlpy config kwargs, extra train kwargs)
DEMO_RUNS: list[tuple[str, str, int, dict, dict]] = [
    ("bc", "demo-invertedpendulum-expert", 1000, {"batch_size": 256}, {}),
    ("bcp", "demo-invertedpendulum-expert", 1000, {"batch_size": 256}, {"train_percentile": 50.0}),
    ("bcq", "demo-invertedpendulum-expert", 200, {"batch_size": 100, "n_action_samples": 10}, {}),
    ("cql", "demo-invertedpendulum-expert", 300, {"batch_size": 256, "n_action_samples": 4}, {}),
    ("dt", "demo-invertedpendulum-expert", 100, {"batch_size": 16, "context_size": 10,
                                                 "num_layers": 1}, {}),
    ("iql", "demo-invertedpendulum-expert", 500, {"batch_size": 256}, {}),
    ("rebrac", "demo-invertedpendulum-expert", 500, {"batch_size": 256}, {}),
    ("bc", "demo-pointmaze-umaze", 2000, {"batch_size": 256}, {}),
    ("bc", "demo-cartpole-scripted", 1000, {"batch_size": 256}, {}),
    ("bcp", "demo-cartpole-scripted", 1000, {"batch_size": 256}, {"train_percentile": 50.0}),
    ("bcq", "demo-cartpole-scripted", 500, {"batch_size": 256}, {}),
    ("cql", "demo-cartpole-scripted", 500, {"batch_size": 256}, {}),
    ("dt", "demo-cartpole-scripted", 100, {"batch_size": 16, "context_size": 10, "num_layers": 1}, {}),
]


def _rollout(policy, env_id: str, seed: int) -> tuple[float, int]:
    """One episode in the real env with batch-of-one ``act`` calls."""
    import gymnasium as gym

    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    policy.reset()
    total, steps, reward, done = 0.0, 0, 0.0, False
    while not done:
        action = policy.act(obs[None], rewards=np.array([reward]))[0]
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        steps += 1
        done = terminated or truncated
    env.close()
    return total, steps


def run_demo(out: Path | None = None) -> None:
    """Run the demo end to end (see module docstring); prints progress and a summary."""
    import os

    from . import api, catalog
    from .datasets import demo as demo_data
    from .datasets.minari_io import content_sha256
    from .train.d3rlpy_run import export_run, train

    if out is not None:
        os.environ["JUMPSTART_ZOO_HOME"] = str(Path(out).resolve())
    console = Console()
    t0 = time.perf_counter()
    console.rule(f"JumpStart Zoo demo — home {zoo_home()}")
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console) as prog:
        needed = sorted({dataset for _, dataset, *_ in DEMO_RUNS})
        task = prog.add_task("generating demo datasets", total=len(needed))
        hashes = {}
        for name in needed:
            hashes[name] = content_sha256(demo_data.generate(name, seed=0))
            prog.advance(task)
        task = prog.add_task("training d3rlpy policies", total=len(DEMO_RUNS))
        with tempfile.TemporaryDirectory(prefix="jumpstart-demo-") as tmp:
            run_dirs = []
            for i, (algo, dataset, steps, kwargs, extra) in enumerate(DEMO_RUNS):
                prog.update(task, description=f"training {algo} on {dataset}")
                run = train(algo, dataset, n_steps=steps, seed=0, d3rlpy_kwargs=kwargs, **extra)
                run_dirs.append(export_run(run, Path(tmp) / f"run-{i}"))
                prog.advance(task)
            ids = api.publish(run_dirs, zoo=default_zoo(), overwrite=True)
    for name, digest in hashes.items():
        console.print(f"dataset {name}: content sha256 {digest[:16]}…")
    console.print(f"published {len(ids)} policies into {default_zoo()}")

    listing = api.list_policies(sort="id", ascending=True,
                                columns=["policy_id", "collection", "expert_source",
                                                    "gradient_steps"])
    table = Table(title="jumpstart-zoo list")
    for col in listing.columns:
        table.add_column(col)
    for r in listing.itertuples(index=False):
        table.add_row(*(str(v) for v in r))
    console.print(table)

    pid = "bc/demo-invertedpendulum-expert/seed-0"
    policy = api.load(pid)
    entry = catalog.get("demo-invertedpendulum-expert")
    ret, steps = _rollout(policy, entry.env_id, seed=12345)
    console.print(f"loaded {policy!r}; one {entry.env_id} episode: return {ret:.1f} in {steps} steps")
    console.print(f"demo finished in {time.perf_counter() - t0:.1f} s")


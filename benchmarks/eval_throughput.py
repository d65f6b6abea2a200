"""Evaluation throughput, measured side by side in one process (torch at 1 thread):

(a) raw env stepping with random actions, one env — the limit;
(b) the sequential per-step ``predict`` loop of d3rlpy's evaluator / the study's code;
(c) our runner (``eval_harness.runner.run_episodes``, batched ``act`` over ``num_envs``),
    without and with the MCAP audit log: the default log (``/steps`` chunks + the per-step
    Foxglove channels) and the ``--mcap-lite`` log (``/steps`` chunks only); the three take
    turns, repeat by repeat, so a drift in the machine's speed falls on all of them.

All three are timed from the first reset to the last step; building the envs is not timed
(PointMaze compiles its maze XML: about 0.1 s per env).

Envs: InvertedPendulum-v5 (BC trained on the demo expert data: 1000-step episodes), Hopper-v5
and PointMaze_UMaze-v3 (BC trained on a short random-action rollout: the policy's quality does
not matter here, its cost per step does). 100 episodes each, seeds 0..99.

Usage: python benchmarks/eval_throughput.py [--episodes 100] [--envs InvertedPendulum-v5,...]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def _make(env_id: str):
    import gymnasium as gym

    from jumpstart_zoo.env_packages import register_env_packages

    register_env_packages()
    return gym.make(env_id)


def _recipe(env_id: str):
    from jumpstart_zoo.preprocessing import FlattenDict, Identity

    return FlattenDict(["observation", "desired_goal", "achieved_goal"]) if env_id.startswith("PointMaze") else Identity()


def _random_data(env_id: str, steps: int = 2000):
    from d3rlpy.dataset import MDPDataset

    env = _make(env_id)
    recipe = _recipe(env_id)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    O, A, R, T, TO = [], [], [], [], []
    for _ in range(steps):
        a = env.action_space.sample()
        nxt, r, term, trunc, _ = env.step(a)
        O.append(recipe.one(obs))
        A.append(a)
        R.append(r)
        T.append(term)
        TO.append(trunc)
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
    TO[-1] = True
    return MDPDataset(np.array(O, np.float32), np.array(A, np.float32), np.array(R, np.float32),
                      np.array(T, np.float32), np.array(TO, np.float32))


def _policy(env_id: str):
    """A trained BC policy wrapped exactly as the zoo loads one."""
    import d3rlpy

    from jumpstart_zoo.artifacts.provenance import make_config
    from jumpstart_zoo.backends import backend_for
    from jumpstart_zoo.datasets.convert import action_space_doc
    from jumpstart_zoo.train.d3rlpy_run import quiet_d3rlpy

    quiet_d3rlpy()
    if env_id == "InvertedPendulum-v5":
        from jumpstart_zoo.datasets import demo
        from jumpstart_zoo.train.d3rlpy_run import train

        demo.generate("demo-invertedpendulum-expert", n_episodes=5)
        algo = train("bc", "demo-invertedpendulum-expert", n_steps=1500,
                     d3rlpy_kwargs={"batch_size": 256}).algo
    else:
        d3rlpy.seed(0)
        algo = d3rlpy.algos.BCConfig(batch_size=256).create(device="cpu:0")
        algo.fit(_random_data(env_id), n_steps=200, n_steps_per_epoch=200, show_progress=False,
                 logger_adapter=d3rlpy.logging.NoopAdapterFactory())
    backend = backend_for("bc")
    space = action_space_doc(_make(env_id).action_space)
    exported = backend.export(algo, algorithm="bc", action_space=space)
    config = make_config("bc", "d3rlpy", exported, {}, preprocessing=_recipe(env_id).to_config())
    return algo, backend.policy(algo, config, policy_id=f"bc/{env_id}")


def _raw(env_id: str, episodes: int) -> tuple[float, int]:
    env = _make(env_id)
    env.action_space.seed(0)
    steps = 0
    t0 = time.perf_counter()
    for k in range(episodes):
        env.reset(seed=k)
        done = False
        while not done:
            _, _, term, trunc, _ = env.step(env.action_space.sample())
            steps += 1
            done = term or trunc
    return time.perf_counter() - t0, steps


def _sequential(env_id: str, algo, episodes: int) -> tuple[float, int]:
    env = _make(env_id)
    recipe = _recipe(env_id)
    steps = 0
    t0 = time.perf_counter()
    for k in range(episodes):
        obs, _ = env.reset(seed=k)
        done = False
        while not done:
            action = algo.predict(np.expand_dims(recipe.one(obs), axis=0))[0]
            obs, _, term, trunc, _ = env.step(action)
            steps += 1
            done = term or trunc
    return time.perf_counter() - t0, steps


def _ours(env_id: str, policy, episodes: int, num_envs: int, mcap: Path | None,
          lite: bool = False) -> tuple[float, int]:
    from eval_harness.mcap_log import McapLogger
    from eval_harness.runner import run_episodes

    sink = McapLogger(mcap, {"policy_id": policy.policy_id}, {}, lite=lite) if mcap else None
    stats = run_episodes(lambda b, r: policy.act(b, rewards=r), policy.reset, lambda: _make(env_id),
                         _recipe(env_id), episodes=episodes, seed=0, num_envs=num_envs, sink=sink)
    t0 = time.perf_counter()
    if sink:
        sink.finish({"returns": json.dumps([e.episode_return for e in stats.episodes])})
    # the runner's own clock starts after building its envs (the baselines build theirs
    # untimed too); closing the MCAP file counts
    return stats.wall_time_s + (time.perf_counter() - t0), stats.env_steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--envs", default="InvertedPendulum-v5,Hopper-v5,PointMaze_UMaze-v3")
    parser.add_argument("--num-envs", default="10,50")
    parser.add_argument("--repeats", type=int, default=3, help="median of this many runs")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("JUMPSTART_ZOO_HOME", str(Path(tmp) / "home"))
        for env_id in args.envs.split(","):
            algo, policy = _policy(env_id)
            row = {"env": env_id, "episodes": args.episodes, "repeats": args.repeats}

            def median(fn):
                runs = [fn() for _ in range(args.repeats)]
                return statistics.median(w for w, _ in runs), runs[0][1]

            wall, steps = median(lambda: _raw(env_id, args.episodes))
            row["raw_steps_per_s"] = steps / wall
            wall, steps = median(lambda: _sequential(env_id, algo, args.episodes))
            row["sequential_steps_per_s"] = steps / wall
            row["policy_steps"] = steps
            for n in (int(x) for x in args.num_envs.split(",")):
                # the three runs take turns (none, default log, lite log) so that a change in
                # the machine's speed during the benchmark falls on all three alike
                walls: dict[str, list[float]] = {"none": [], "": [], "-lite": []}
                counts: dict[str, int] = {}
                for _ in range(args.repeats):
                    for kind in walls:
                        log = None if kind == "none" else Path(tmp) / f"{env_id}-{n}{kind}.mcap"
                        w, s = _ours(env_id, policy, args.episodes, n, log, lite=kind == "-lite")
                        walls[kind].append(w)
                        counts[kind] = s
                (w0, s0), (w1, s1), (w2, s2) = ((statistics.median(walls[k]), counts[k])
                                                for k in ("none", "", "-lite"))
                assert s0 == s1 == s2 == steps, (s0, s1, s2, steps)
                row[f"ours_{n}_mcap_lite_steps_per_s"] = s2 / w2
                row[f"mcap_lite_{n}_overhead"] = w2 / w0 - 1
                for kind in ("", "-lite"):
                    row[f"mcap{kind}_{n}_bytes_per_step"] = (
                        (Path(tmp) / f"{env_id}-{n}{kind}.mcap").stat().st_size / steps)
                row[f"ours_{n}_steps_per_s"] = s0 / w0
                row[f"ours_{n}_mcap_steps_per_s"] = s1 / w1
                row[f"ours_{n}_vs_raw"] = (s0 / w0) / row["raw_steps_per_s"]
                row[f"ours_{n}_vs_sequential"] = (s0 / w0) / row["sequential_steps_per_s"]
                row[f"mcap_{n}_overhead"] = w1 / w0 - 1
            results.append({k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()})
            print(json.dumps(results[-1]), flush=True)


if __name__ == "__main__":
    main()

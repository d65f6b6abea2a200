"""Batch re-evaluation throughput: the local executor vs the Ray executor, side by side.

One run measures, on the same zoo and protocol:

(a) Ray start-up: ``ray.init`` of a local Ray with ``--ray-cpus`` CPUs, the first round trip
    of an empty task (a worker process started), and ``ray.shutdown``;
(b) the local executor (``workers=1``: one process, policies one after another) — each policy
    loaded from the zoo, evaluated, recorded;
(c) the Ray executor on a local Ray of ``--ray-cpus`` CPUs started by the batch itself (its
    start-up and shutdown included), one task per policy, results recorded by the driver.

Both batches start from a copy of the zoo with no evaluations, so each evaluates every policy;
each batch's reference returns are warm (computed once before timing, as after any earlier
batch). Policies/minute = policies / wall seconds × 60.

Without ``--zoo`` the script builds the zoo: the demo InvertedPendulum-expert and CartPole
datasets (``jumpstart_zoo.datasets.demo``), BC, BCQ, CQL and IQL (continuous) / BC, BCQ, CQL
(discrete) trained ``--steps`` gradient steps per seed, published as ``seed-0..seed-k``.

Usage: python benchmarks/ray_batch.py [--zoo ZOO] [--policies 24] [--episodes 10]
       [--ray-cpus 2] [--steps 50]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path


def _build_zoo(dest: Path, n: int, steps: int) -> Path:
    """A zoo of ``n`` tiny policies on the demo pendulum and cart-pole data."""
    import jumpstart_zoo as jz
    from jumpstart_zoo.datasets import demo
    from jumpstart_zoo.train.d3rlpy_run import export_run, train

    cases = [("bc", "demo-invertedpendulum-expert"), ("bcq", "demo-invertedpendulum-expert"),
             ("cql", "demo-invertedpendulum-expert"), ("iql", "demo-invertedpendulum-expert"),
             ("bc", "demo-cartpole-scripted"), ("bcq", "demo-cartpole-scripted"),
             ("cql", "demo-cartpole-scripted")]
    for name in sorted({d for _, d in cases}):
        demo.generate(name, n_episodes=4, max_episode_steps=200, seed=0)
    runs = Path(tempfile.mkdtemp(prefix="bench-runs-"))
    for i in range(n):
        algo, ds = cases[i % len(cases)]
        seed = i // len(cases)
        run = train(algo, ds, n_steps=steps, seed=seed, d3rlpy_kwargs={"batch_size": 32})
        jz.publish(export_run(run, runs / f"{i}"), zoo=dest)
    shutil.rmtree(runs)
    return dest


def _ray_startup(cpus: int) -> dict[str, float]:
    """Seconds for ``ray.init``, the first empty task's round trip, and ``ray.shutdown``."""
    import ray

    t0 = time.perf_counter()
    ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    t1 = time.perf_counter()
    ray.get(ray.remote(lambda: None).remote())
    t2 = time.perf_counter()
    ray.shutdown()
    t3 = time.perf_counter()
    return {"init_s": t1 - t0, "first_task_s": t2 - t1, "shutdown_s": t3 - t2, "total_s": t3 - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--zoo", type=Path, help="an existing zoo (default: build one)")
    ap.add_argument("--policies", type=int, default=24, help="policies of the built zoo")
    ap.add_argument("--steps", type=int, default=50, help="training steps of the built zoo")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per policy")
    ap.add_argument("--max-steps", type=int, default=200, help="episode step limit")
    ap.add_argument("--ray-cpus", type=int, default=2, help="CPUs of the local Ray")
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="bench-ray-batch-"))
    os.environ.setdefault("JUMPSTART_ZOO_HOME", str(work / "home"))
    os.environ.setdefault("MINARI_DATASETS_PATH", str(work / "minari"))
    import jumpstart_zoo as jz
    from eval_harness import Protocol
    from eval_harness.batch import batch_evaluate
    from eval_harness.ray_batch import _warm_references
    from jumpstart_zoo.manifest.evaluations import EVALUATIONS_RELPATH

    built = args.zoo is None
    source = _build_zoo(work / "zoo", args.policies, args.steps) if built else args.zoo
    protocol = Protocol(episodes=args.episodes, num_envs=min(10, args.episodes), seed=0,
                        max_episode_steps=args.max_steps, name="bench")
    ids = jz.list_policies(zoo=source)["policy_id"].tolist()

    def fresh(name: str) -> Path:
        dest = work / name
        shutil.copytree(source, dest)
        (dest / EVALUATIONS_RELPATH).unlink(missing_ok=True)
        return dest

    _warm_references(str(source), ids, protocol)  # both executors then find them cached
    startup = _ray_startup(args.ray_cpus)
    local_zoo, ray_zoo = fresh("local"), fresh("ray")
    t0 = time.perf_counter()
    local = batch_evaluate(local_zoo, protocol, progress=False)
    local_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    remote = batch_evaluate(ray_zoo, protocol, progress=False, executor="ray",
                            ray_num_cpus=args.ray_cpus)
    ray_s = time.perf_counter() - t0
    assert not local.failed and not remote.failed, (local.failed, remote.failed)
    assert sorted(local.evaluated) == sorted(remote.evaluated) == sorted(ids)
    out = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "zoo": "built: " + f"{len(ids)} tiny policies ({args.steps} steps)" if built else str(source),
        "policies": len(ids), "protocol": protocol.fields(),
        "ray_startup": {k: round(v, 2) for k, v in startup.items()},
        "local": {"wall_s": round(local_s, 1), "policies_per_min": round(len(ids) / local_s * 60, 1)},
        "ray": {"cpus": args.ray_cpus, "wall_s": round(ray_s, 1),
                "policies_per_min": round(len(ids) / ray_s * 60, 1)},
    }
    print(json.dumps(out, indent=1))
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

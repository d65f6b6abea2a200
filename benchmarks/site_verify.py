"""Submissions verified per worker-minute, forked from a template or spawned, beside a direct evaluation.

Generates the demo pendulum and CartPole datasets, trains one small BC policy on each, and makes
``2 × --submissions`` distinct submissions of them (weights rescaled so each has new bytes), half
for each start method. Then, in one process and one run:

- accept: latency of ``POST /api/submissions`` through the app's TestClient (stream, header parse,
  schema and meta-device shape checks, blobs, insert);
- direct: each policy evaluated in this process with :func:`eval_harness.evaluate` under the
  site's protocol (default ``jumpstart-study``: 100 seeded episodes on 10 envs; warm imports, no
  sandbox, no publish); a first, untimed evaluation per dataset fills the references cache that
  every job then shares;
- spawn: a :class:`~jumpstart_site.worker.Worker` with ``start_method="spawn"`` runs a job: a
  fresh sandboxed interpreter (imports, rebuild, harness, MCAP log), then publishing into the zoo
  and recording the result;
- fork: a worker with ``start_method="fork"`` runs a job the same way in a fresh sandboxed child
  forked from its template process, which imported torch, d3rlpy, gymnasium, Minari and the
  harness once (the template's start-up is timed apart, and included in a second rate).

The three run round by round (one submission each, the order rotating), so other load on the
machine falls on all of them alike. Verified per worker-minute = 60 / mean seconds per job (a
worker runs its jobs back to back). The load average is printed before and after.

Usage: python benchmarks/site_verify.py [--submissions 12] [--protocol jumpstart-study]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

DATASETS = ("demo-invertedpendulum-expert", "demo-cartpole-scripted")
METHODS = ("spawn", "fork")


def _variants(run_dir: Path, out: Path, n: int) -> list[Path]:
    from safetensors.torch import load_file

    from jumpstart_zoo.artifacts.files import write_run

    config = json.loads((run_dir / "config.json").read_text())
    provenance = json.loads((run_dir / "provenance.json").read_text())
    tensors = load_file(str(run_dir / "model.safetensors"))
    runs = []
    for i in range(n):
        scale = 1.0 + i / 1000
        runs.append(write_run(out / f"v{i}", {k: v * scale if v.is_floating_point() else v
                                               for k, v in tensors.items()}, config, provenance))
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--submissions", type=int, default=12,
                        help="per start method, split over the two datasets")
    parser.add_argument("--protocol", default="jumpstart-study")
    parser.add_argument("--steps", type=int, default=200, help="BC gradient steps per policy")
    args = parser.parse_args()

    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        os.environ["JUMPSTART_ZOO_HOME"] = str(root / "home")
        os.environ["MINARI_DATASETS_PATH"] = str(root / "minari")
        from fastapi.testclient import TestClient

        from eval_harness import evaluate
        from eval_harness.protocol import load_protocol
        from jumpstart_site import create_app
        from jumpstart_site.auth import create_token
        from jumpstart_site.worker import Worker, WorkerConfig
        from jumpstart_zoo.artifacts.files import read_tensors
        from jumpstart_zoo.backends import get_backend
        from jumpstart_zoo.datasets.demo import generate
        from jumpstart_zoo.train.d3rlpy_run import export_run, train

        per = max(1, args.submissions // len(DATASETS))
        halves: dict[str, list[Path]] = {"spawn": [], "fork": []}
        for ds in DATASETS:
            generate(ds)
            trained = train("bc", ds, n_steps=args.steps, seed=0)
            runs = _variants(export_run(trained, root / f"run-{ds}", trial=0), root / f"v-{ds}", 2 * per)
            halves["spawn"] += runs[:per]
            halves["fork"] += runs[per:]
        (root / "zoo").mkdir()
        db = f"sqlite:///{root / 'site.db'}"
        protocol = load_protocol(args.protocol)
        client = TestClient(create_app(root / "zoo", db, data_dir=root / "data", protocol=protocol,
                                       bootstrap_reps=100))
        token = create_token(client.app.state.site.engine, "bench", rate_per_hour=10_000)

        def direct(run: Path) -> float:
            config = json.loads((run / "config.json").read_text())
            backend = get_backend(config["backend"])
            tensors = read_tensors((run / "model.safetensors").read_bytes(), (run / "config.json").read_bytes(),
                                   "model.safetensors")
            policy = backend.policy(backend.build(config, tensors), config)
            ds = json.loads((run / "provenance.json").read_text())["dataset"]["name"]
            t0 = time.perf_counter()
            evaluate(policy, protocol, dataset=ds, progress=False, mcap_path=root / "direct.mcap")
            return time.perf_counter() - t0

        for ds in DATASETS:  # untimed: the references cache every phase shares
            direct(next(r for r in halves["fork"]
                        if json.loads((r / "provenance.json").read_text())["dataset"]["name"] == catalog_name(ds)))

        workers, start_s = {}, {}
        for method in METHODS:
            workers[method] = Worker(WorkerConfig(zoo=root / "zoo", db_url=db, data_dir=root / "data",
                                                  protocol=protocol, start_method=method))
            t0 = time.perf_counter()
            workers[method].start()
            start_s[method] = time.perf_counter() - t0
            assert workers[method].start_method == method, f"the {method} worker runs {workers[method].start_method}"
        accept_ms: list[float] = []
        job_s: dict[str, list[float]] = {m: [] for m in METHODS}
        direct_s: list[float] = []
        for i in range(len(halves["fork"])):  # round by round, the order rotating: the same load for all
            order = [*METHODS, "direct"]
            order = order[i % 3:] + order[:i % 3]
            for what in order:
                if what == "direct":
                    direct_s.append(direct(halves["fork"][i]))
                    continue
                run = halves[what][i]
                files = {n: (n, (run / n).read_bytes(), "application/octet-stream")
                         for n in ("model.safetensors", "config.json", "provenance.json")}
                t0 = time.perf_counter()
                r = client.post("/api/submissions", files=files, headers={"Authorization": f"Bearer {token}"})
                accept_ms.append((time.perf_counter() - t0) * 1000)
                assert r.status_code == 201, r.text
                t0 = time.perf_counter()
                assert workers[what].run_once() == r.json()["job_id"]
                job_s[what].append(time.perf_counter() - t0)
        for w in workers.values():
            w.close()
        phases = {m: {"jobs": len(job_s[m]), "worker_start_s": round(start_s[m], 2),
                      "job_s": {"p50": round(statistics.median(job_s[m]), 2), "mean": round(statistics.mean(job_s[m]), 2),
                                "max": round(max(job_s[m]), 2)},
                      "verified_per_worker_minute": round(60 / statistics.mean(job_s[m]), 2),
                      "verified_per_worker_minute_with_start": round(
                          60 * len(job_s[m]) / (sum(job_s[m]) + start_s[m]), 2)} for m in METHODS}
        from sqlalchemy import select
        from sqlalchemy.orm import Session

        from jumpstart_site.store.models import Job

        with Session(client.app.state.site.engine) as s:
            states = [(j.state, j.reason) for j in s.scalars(select(Job))]
        assert [st for st, _ in states].count("FINISHED") == len(halves["spawn"]) + len(halves["fork"]), states
        client.close()

    direct_p50 = statistics.median(direct_s)
    result = {
        "submissions_per_method": per * len(DATASETS), "datasets": list(DATASETS),
        "protocol": f"{protocol.name} ({protocol.id})", "episodes_per_job": protocol.episodes,
        "accept_ms": {"p50": round(statistics.median(accept_ms), 1), "max": round(max(accept_ms), 1)},
        "direct_evaluate_s": {"p50": round(direct_p50, 2), "mean": round(statistics.mean(direct_s), 2),
                              "per_minute": round(60 / statistics.mean(direct_s), 2)},
        "spawn": phases["spawn"], "fork": phases["fork"],
        "ratio_job_over_direct": {m: round(phases[m]["job_s"]["p50"] / direct_p50, 2) for m in phases},
        "fork_over_spawn_throughput": round(phases["fork"]["verified_per_worker_minute"]
                                            / phases["spawn"]["verified_per_worker_minute"], 2),
        "load_average_1_5_15": {"before": [round(x, 2) for x in load_before],
                                "after": [round(x, 2) for x in os.getloadavg()]},
        "cpus": os.cpu_count(),
        "measured_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    print(json.dumps(result, indent=1))


def catalog_name(dataset: str) -> str:
    """The catalog's short name of a dataset (provenance records it)."""
    from jumpstart_zoo import catalog

    return catalog.get(dataset).dataset


if __name__ == "__main__":
    main()

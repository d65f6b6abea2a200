"""Submissions verified per minute by one worker, on the demo datasets, beside a direct evaluation.

Generates the demo pendulum and CartPole datasets, trains one small BC policy on each, and makes
``--submissions`` distinct submissions of them (weights rescaled so each has new bytes). Then, in
one process:

- accept: latency of ``POST /api/submissions`` through the app's TestClient (stream, header parse,
  schema and meta-device shape checks, blobs, insert);
- worker: one :class:`~jumpstart_site.worker.Worker` drains the queue under the site's protocol
  (default ``jumpstart-study``: 100 seeded episodes on 10 envs): per job, the sandboxed child
  (fresh interpreter: imports, rebuild, harness, MCAP log) plus publishing into the zoo;
- direct: the same policies evaluated in this process with :func:`eval_harness.evaluate` under
  the same protocol (warm imports, no sandbox, no publish) — the ratio worker/direct is the price
  of verifying in a fresh sandboxed process.

Usage: python benchmarks/site_verify.py [--submissions 6] [--protocol jumpstart-study]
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
    parser.add_argument("--submissions", type=int, default=6, help="total, split over the two datasets")
    parser.add_argument("--protocol", default="jumpstart-study")
    parser.add_argument("--steps", type=int, default=200, help="BC gradient steps per policy")
    args = parser.parse_args()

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
        from jumpstart_zoo.datasets.demo import generate
        from jumpstart_zoo.train.d3rlpy_run import export_run, train

        runs: list[Path] = []
        per = max(1, args.submissions // len(DATASETS))
        for ds in DATASETS:
            generate(ds)
            trained = train("bc", ds, n_steps=args.steps, seed=0)
            runs += _variants(export_run(trained, root / f"run-{ds}", trial=0), root / f"v-{ds}", per)
        (root / "zoo").mkdir()
        db = f"sqlite:///{root / 'site.db'}"
        protocol = load_protocol(args.protocol)
        client = TestClient(create_app(root / "zoo", db, data_dir=root / "data", protocol=protocol,
                                       bootstrap_reps=100))
        token = create_token(client.app.state.site.engine, "bench", rate_per_hour=10_000)
        accept_ms = []
        for run in runs:
            files = {n: (n, (run / n).read_bytes(), "application/octet-stream")
                     for n in ("model.safetensors", "config.json", "provenance.json")}
            t0 = time.perf_counter()
            r = client.post("/api/submissions", files=files, headers={"Authorization": f"Bearer {token}"})
            accept_ms.append((time.perf_counter() - t0) * 1000)
            assert r.status_code == 201, r.text
        worker = Worker(WorkerConfig(zoo=root / "zoo", db_url=db, data_dir=root / "data", protocol=protocol))
        job_s = []
        t_all = time.perf_counter()
        while True:
            t0 = time.perf_counter()
            if worker.run_once() is None:
                break
            job_s.append(time.perf_counter() - t0)
        worker_total = time.perf_counter() - t_all
        states = [s["state"] for s in client.get("/api/submissions?limit=500").json()["submissions"]]
        assert states.count("FINISHED") == len(runs), states

        from jumpstart_zoo.artifacts.files import read_tensors
        from jumpstart_zoo.backends import get_backend

        direct_s = []
        for run in runs:
            config = json.loads((run / "config.json").read_text())
            backend = get_backend(config["backend"])
            tensors = read_tensors((run / "model.safetensors").read_bytes(), (run / "config.json").read_bytes(),
                                   "model.safetensors")
            policy = backend.policy(backend.build(config, tensors), config)
            ds = json.loads((run / "provenance.json").read_text())["dataset"]["name"]
            t0 = time.perf_counter()
            evaluate(policy, protocol, dataset=ds, progress=False, mcap_path=root / "direct.mcap")
            direct_s.append(time.perf_counter() - t0)
        client.close()

    result = {
        "submissions": len(runs), "datasets": list(DATASETS), "protocol": f"{protocol.name} ({protocol.id})",
        "episodes_per_job": protocol.episodes,
        "accept_ms": {"p50": round(statistics.median(accept_ms), 1), "max": round(max(accept_ms), 1)},
        "worker_job_s": {"p50": round(statistics.median(job_s), 2), "max": round(max(job_s), 2)},
        "verified_per_minute_one_worker": round(len(job_s) / worker_total * 60, 2),
        "direct_evaluate_s": {"p50": round(statistics.median(direct_s), 2)},
        "ratio_worker_job_over_direct": round(statistics.median(job_s) / statistics.median(direct_s), 2),
        "measured_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

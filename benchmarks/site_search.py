"""Site search at the study's scale: 162,864 manifest rows, queried through the app's TestClient.

The manifest is synthesized as ``benchmarks/manifest_scale.py`` does (10 algorithms x 114
datasets, the study's hyperparameter columns, one real published IQL policy as the template).
Measures, in one process:

- index: the first search after start (the registry reads and validates the manifest, the site
  builds its index);
- search API and search page: latency of a mix of queries (filters by algorithm, dataset,
  collection, expert source, score range; every sort; deep pages), median and p95;
- home: the first home page (dataset-level scores, bootstrap leaderboards, counts) and a cached one;
- dataset page (1,430 policies of 10 algorithms) and policy page (verified config, provenance, card).

The client is created without entering its lifespan, so the start-up warm-up does not run and
the first search and home page are measured cold.

Usage: python benchmarks/site_search.py [--rows 162864] [--repeats 20]
"""

from __future__ import annotations

import argparse
import datetime as dt
import importlib.util
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

QUERIES = [
    "",
    "algorithm=iql",
    "algorithm=iql&collection=AntMaze&sort=score",
    "dataset=antmaze-large-play&sort=score",
    "algorithm=cql&algorithm=iql&expert_source=human&min_score=0.3&max_score=0.8",
    "collection=MuJoCo&sort=return&order=asc",
    "sort=id&order=asc&page=500",
    "sort=created&per_page=200",
    "min_score=0.9&sort=trial",
    "status=any&sort=seed&page=100",
]


def _manifest_scale():
    spec = importlib.util.spec_from_file_location("manifest_scale", Path(__file__).with_name("manifest_scale.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _ms(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1000


def _stats(times: list[float]) -> dict:
    return {"p50_ms": round(statistics.median(times), 2),
            "p95_ms": round(float(np.percentile(times, 95)), 2), "n": len(times)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=162_864)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        scale = _manifest_scale()
        zoo, real_id, template, _ = scale.seed_zoo(Path(tmp))
        from fastapi.testclient import TestClient

        from jumpstart_site import create_app
        from jumpstart_zoo.manifest.schema import rows_to_table

        rows = scale._synthetic_rows(template, args.rows - 1, np.random.default_rng(0))
        scale.fill_zoo(zoo, rows_to_table(rows))  # beside the real policy seed_zoo published

        client = TestClient(create_app(zoo, f"sqlite:///{Path(tmp) / 'site.db'}"))
        first_ms = _ms(lambda: client.get("/api/search").raise_for_status())
        for q in QUERIES:  # the first use of each sort builds its permutation once
            client.get("/api/search?" + q).raise_for_status()
        api, page = [], []
        totals = {}
        for _ in range(args.repeats):
            for q in QUERIES:
                r = None

                def get(url):
                    nonlocal r
                    r = client.get(url)
                    r.raise_for_status()

                api.append(_ms(lambda: get("/api/search?" + q)))
                totals[q] = r.json()["total"]
                page.append(_ms(lambda: get("/search?" + q)))
        home_first = _ms(lambda: client.get("/").raise_for_status())
        home_cached = statistics.median(_ms(lambda: client.get("/").raise_for_status()) for _ in range(5))
        dataset_ms = [_ms(lambda: client.get("/datasets/antmaze-large-play").raise_for_status())
                      for _ in range(5)]
        policy_ms = [_ms(lambda: client.get("/policies/" + real_id).raise_for_status()) for _ in range(5)]
        client.close()

    result = {
        "rows": len(rows) + 1, "queries": len(QUERIES), "repeats": args.repeats,
        "first_search_ms": round(first_ms, 1),
        "search_api": _stats(api), "search_page": _stats(page),
        "home_first_ms": round(home_first, 1), "home_cached_ms": round(home_cached, 2),
        "dataset_page_ms": round(statistics.median(dataset_ms), 1),
        "policy_page_ms": round(statistics.median(policy_ms), 1),
        "totals": totals, "goal": {"search_p95_ms": 100},
        "measured_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

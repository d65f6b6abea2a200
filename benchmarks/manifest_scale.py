"""Manifest at the study's scale: 162,864 rows (10 algorithms x 114 datasets, realistic
hyperparameter columns), the Delta manifest beside the one-file design it replaced, in one run.
Medians of repeated runs in one process:

- open: a fresh Registry reading the Delta manifest (bounded parse and validation of every row;
  the one-file design: the same for its Parquet file);
- query: ``list_policies(algorithm="iql", collection="AntMaze", sort="score", top=10)``;
- info: ``info(<id>)`` (resolve + read and verify config.json and provenance.json);
- load: ``load(<id>)`` of a policy whose files are on local disk (d3rlpy already imported);
- publish: one more policy into the full zoo with ``jz.publish`` (validation, rebuild, staging,
  one Delta commit); the one-file design's manifest step: the file re-read, validated and
  rewritten under the lock, as its publish did;
- concurrent: N publisher processes (8 by default) publishing M policies each at once; reports
  publishes/s and counts lost rows (an expected id missing from the manifest) and duplicated
  ones (an id appended more than once, counted in the raw Delta commits, not in the
  deduplicated manifest, where a duplicate could never show).

One row is a real published IQL policy (the probe of info/load, which read, verify and rebuild
its files; the registry also checks the files agree with the row); the others are synthetic.

Usage: python benchmarks/manifest_scale.py [--rows 162864] [--repeats 7] [--publishers 8]
       [--per-publisher 10]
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
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute)


def committed_rows_per_id(zoo: Path, since: int = -1) -> tuple[dict[str, int], int]:
    """How many rows each policy id was appended with in the zoo's Delta commits after version
    ``since``, counted in the data files those commits added (the raw log, not the manifest,
    which keeps one row per id whatever was committed).

    Commits that rewrite the table (a compaction's overwrite: it has ``remove`` actions) copy
    rows already counted and are skipped. Returns ``(counts, rewrites skipped)``.
    """
    import collections

    import pyarrow.parquet as pq

    from jumpstart_zoo.manifest.delta import DELTA_RELPATH

    table = Path(zoo) / DELTA_RELPATH
    counts: collections.Counter[str] = collections.Counter()
    rewrites = 0
    for path in sorted((table / "_delta_log").glob("*.json")):
        if int(path.stem) <= since:
            continue
        actions = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        if any("remove" in a for a in actions):
            rewrites += 1
            continue
        for action in actions:
            if "add" in action:
                ids = pq.read_table(table / action["add"]["path"], columns=["policy_id"])
                counts.update(ids.column("policy_id").to_pylist())
    return dict(counts), rewrites


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return statistics.median(times)


def _synthetic_rows(template: dict, n: int, rng: np.random.Generator) -> list[dict]:
    from jumpstart_zoo import catalog, search_spaces
    from jumpstart_zoo.artifacts.layout import artifact_digest
    from jumpstart_zoo.ids import ALGORITHMS

    # every row lists the template's files, so each row's canonical folder ends in one digest
    digest = artifact_digest({s: template[f"{s}_sha256"] for s in ("model", "config", "provenance", "card")})

    entries = [e for e in catalog.entries() if e.in_study]
    rows = []
    per_pair = -(-n // (len(ALGORITHMS) * len(entries)))
    for algo in ALGORITHMS:
        for e in entries:
            space = "discrete" if e.action_space == "discrete" else "continuous"
            try:
                params = search_spaces.params(algo, space)
            except Exception:
                params = search_spaces.params(algo, "continuous")
            for trial in range(per_pair):
                if len(rows) == n:
                    return rows
                hps = {}
                for p in params:
                    if p["dist"] == "categorical":
                        hps[p["name"]] = p["choices"][int(rng.integers(len(p["choices"])))]
                    elif p["dist"] == "int":
                        hps[p["name"]] = int(rng.integers(p["low"], p["high"] + 1))
                    elif p["dist"] == "loguniform":
                        hps[p["name"]] = float(np.exp(rng.uniform(np.log(p["low"]), np.log(p["high"]))))
                    else:
                        hps[p["name"]] = float(rng.uniform(p["low"], p["high"]))
                row = dict(template)
                row.update({
                    "policy_id": f"{algo}/{e.dataset}/trial-{trial}", "algorithm": algo,
                    "dataset": e.dataset, "minari_id": e.minari_id, "collection": e.collection,
                    "expert_source": e.expert_source, "action_space": e.action_space,
                    "selector": f"trial-{trial}", "selector_kind": "trial", "trial": trial,
                    "seed": int(rng.integers(1000)), "aliases": [], "hyperparameters": hps,
                    "normalized_score": float(rng.beta(2, 3)), "return_mean": float(rng.normal(500, 100)),
                    "return_std": float(abs(rng.normal(50, 10))), "n_episodes": 100,
                    "protocol_id": "jumpstart-study-v1", "search": "tpe",
                    "artifact_path": f"policies/{algo}/{e.dataset}/trial-{trial}/{digest}",
                })
                rows.append(row)
    return rows


def seed_zoo(tmp: Path) -> tuple[Path, str, dict, Any]:
    """A zoo under ``tmp`` holding one real (tiny) IQL policy.

    Returns ``(zoo, its id, its manifest row, the trained run)``.

    Points ``JUMPSTART_ZOO_HOME`` and ``MINARI_DATASETS_PATH`` into ``tmp``; the row is the
    template the synthetic rows copy.
    """
    os.environ["JUMPSTART_ZOO_HOME"] = str(tmp / "home")
    os.environ["MINARI_DATASETS_PATH"] = str(tmp / "minari")
    import jumpstart_zoo as jz
    from jumpstart_zoo.datasets import demo
    from jumpstart_zoo.train.d3rlpy_run import export_run, train

    zoo = tmp / "zoo"
    demo.generate("demo-invertedpendulum-expert", n_episodes=2, max_episode_steps=50)
    run = train("iql", "demo-invertedpendulum-expert", n_steps=2, d3rlpy_kwargs={"batch_size": 8})
    [real_id] = jz.publish(export_run(run, tmp / "run"), zoo=zoo)
    return zoo, real_id, jz.info(real_id, zoo=zoo).row, run


def fill_zoo(zoo: Path, table: Any) -> Any:
    """Commit synthetic manifest rows into a zoo in one Delta commit, then compact to one file.

    Returns the zoo's :class:`~jumpstart_zoo.manifest.delta.ManifestLog`.
    """
    from jumpstart_zoo.manifest import delta
    from jumpstart_zoo.manifest.store import zoo_lock

    log = delta.log_for(zoo)
    with zoo_lock(zoo):
        log.append(table)
        log.compact()
    return log


_PUBLISHER = r"""
import sys, time, os
import jumpstart_zoo as jz
from jumpstart_zoo.manifest.delta import log_for
zoo, run, k, n, go = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
verify = sys.argv[6] == "verify"
from jumpstart_zoo.registry.publish import prepare_run
log_for(zoo).rows_for([f"iql/demo-invertedpendulum-expert/seed-{50000 + k * n}"], set())  # warm, as a long-lived worker
prepare_run(run)  # and import the backend publish rebuilds the policy with
print("ready", flush=True)
while not os.path.exists(go):
    time.sleep(0.005)
c0 = time.process_time()
for i in range(n):
    jz.publish(run, zoo=zoo, policy_id=f"iql/demo-invertedpendulum-expert/seed-{50000 + k * n + i}",
               verify=verify)
print(time.process_time() - c0, flush=True)  # CPU seconds of all its threads, publishing
"""


def _concurrent(zoo: Path, run: Path, publishers: int, per: int, verify: bool,
                offset: int = 0) -> dict[str, Any]:
    """``publishers`` processes publishing ``per`` policies each at once into the full zoo
    (``verify``: each rebuilds its policy through the backend first, as ``jz.publish`` does by
    default)."""
    import subprocess
    import sys

    import jumpstart_zoo as jz
    from jumpstart_zoo.manifest.delta import log_for

    go = zoo.parent / f"go-{offset}"
    before = jz.Registry(zoo).manifest().num_rows
    version_before = log_for(zoo).latest_version()
    procs = [subprocess.Popen([sys.executable, "-c", _PUBLISHER, str(zoo), str(run), str(offset + k),
                               str(per), str(go), "verify" if verify else "no"], stdout=subprocess.PIPE, text=True)
             for k in range(publishers)]
    for p in procs:
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
    t0 = time.perf_counter()
    go.touch()
    cpu_s = 0.0
    for p in procs:
        p.wait(timeout=3600)
        assert p.returncode == 0 and p.stdout is not None
        cpu_s += float(p.stdout.read().split()[-1])
    wall = time.perf_counter() - t0
    cpu_per = cpu_s / (publishers * per)
    ids = jz.Registry(zoo).manifest().column("policy_id").to_pylist()
    expected = {f"iql/demo-invertedpendulum-expert/seed-{50000 + k * per + i}"
                for k in range(offset, offset + publishers) for i in range(per)}
    committed, rewrites = committed_rows_per_id(zoo, since=version_before)
    lost = len(expected - set(ids))
    duplicated = (sum(c - 1 for i, c in committed.items() if i in expected and c > 1)
                  + sum(c for i, c in committed.items() if i not in expected))
    return {"publishers": publishers, "verify": verify, "publishes": publishers * per,
            "wall_s": round(wall, 2),
            "publishes_per_s": round(publishers * per / wall, 1),
            # the rate if every core did nothing but publish and nothing waited on the lock
            "cpu_ms_per_publish": round(cpu_per * 1000, 1),
            "cpu_bound_publishes_per_s": round((os.cpu_count() or 1) / cpu_per, 1),
            "rows_added": len(ids) - before, "rows_committed": sum(committed.values()),
            "compactions_meanwhile": rewrites, "lost": lost, "duplicated": duplicated,
            "lost_or_duplicated": lost + duplicated}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=162_864)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--publishers", type=int, default=8)
    parser.add_argument("--per-publisher", type=int, default=10)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        import jumpstart_zoo as jz
        from jumpstart_zoo.manifest import delta
        from jumpstart_zoo.manifest.schema import rows_to_table
        from jumpstart_zoo.manifest.store import read_manifest, write_manifest_atomic, zoo_lock

        zoo, real_id, template, run = seed_zoo(Path(tmp))
        from jumpstart_zoo.train.d3rlpy_run import export_run

        t0 = time.perf_counter()
        rows = _synthetic_rows(template, args.rows - 1, np.random.default_rng(0))
        table = rows_to_table(rows)
        build_s = time.perf_counter() - t0
        log = fill_zoo(zoo, table)
        size_mb = sum(p.stat().st_size for p in (zoo / delta.DELTA_RELPATH).glob("*.parquet")
                      if p.name in log._refresh().paths) / 1e6
        probe = real_id

        def fresh_open():
            delta._LOGS.clear()
            return jz.Registry(zoo).manifest()

        open_ms = _median_ms(fresh_open, args.repeats)
        reg = jz.Registry(zoo)
        reg.manifest()
        query_ms = _median_ms(lambda: reg.list(algorithm="iql", collection="AntMaze", sort="score",
                                               top=10), args.repeats)
        top = reg.list(algorithm="iql", collection="AntMaze", sort="score", top=10)
        info_ms = _median_ms(lambda: reg.info(probe), args.repeats)
        reg.load(probe)  # first load imports d3rlpy/torch; "cached" = warm process, files local
        load_ms = _median_ms(lambda: reg.load(probe), args.repeats)
        api_load_ms = _median_ms(lambda: jz.load(probe, zoo=zoo), args.repeats)
        runs = [export_run(run, Path(tmp) / f"pub{i}", trial=10_000 + i) for i in range(args.repeats)]
        it = iter(runs)
        publish_ms = _median_ms(lambda: jz.publish(next(it), zoo=zoo), args.repeats)
        more = [export_run(run, Path(tmp) / f"nv{i}", trial=20_000 + i) for i in range(args.repeats)]
        it = iter(more)
        publish_nv_ms = _median_ms(lambda: jz.publish(next(it), zoo=zoo, verify=False), args.repeats)
        from jumpstart_zoo.manifest.store import zoo_lock as _lock

        one_row = reg.manifest().slice(0, 1)

        def commit_only():
            with _lock(zoo):
                delta.log_for(zoo).rows_for([one_row.column("policy_id")[0].as_py()], set())
                delta.log_for(zoo).append(one_row)

        commit_ms = _median_ms(commit_only, args.repeats)
        after_publish_open_ms = _median_ms(lambda: reg.manifest(), 1)  # re-read after commits

        # the one-file design, same rows: open, and the manifest step of one publish
        old = Path(tmp) / "one-file"
        (old / "manifests").mkdir(parents=True)
        old_path = old / "manifests" / "policies.parquet"
        write_manifest_atomic(reg.manifest(), old_path)
        old_open_ms = _median_ms(lambda: read_manifest(old_path), args.repeats)
        one = reg.manifest().slice(0, 1)

        def old_publish_step():
            with zoo_lock(old):
                current = read_manifest(old_path)
                keep = pa.compute.not_equal(current.column("policy_id"), one.column("policy_id")[0])
                write_manifest_atomic(pa.concat_tables([current.filter(keep), one]), old_path)

        old_publish_ms = _median_ms(old_publish_step, 3)

        concurrent = [_concurrent(zoo, runs[0], args.publishers, args.per_publisher, verify=False),
                      _concurrent(zoo, runs[0], args.publishers, args.per_publisher, verify=True,
                                  offset=args.publishers)]
        final_rows = jz.Registry(zoo).manifest().num_rows

    result = {
        "rows": final_rows, "columns": table.num_columns, "manifest_mb": round(size_mb, 1),
        "build_s": round(build_s, 1), "open_ms": round(open_ms, 1), "query_ms": round(query_ms, 2),
        "info_ms": round(info_ms, 2), "load_ms": round(load_ms, 2),
        "api_load_ms": round(api_load_ms, 2), "publish_one_ms": round(publish_ms, 1),
        "publish_one_no_verify_ms": round(publish_nv_ms, 1), "manifest_commit_ms": round(commit_ms, 1),
        "reopen_after_publishes_ms": round(after_publish_open_ms, 1),
        "one_file_open_ms": round(old_open_ms, 1),
        "one_file_publish_manifest_step_ms": round(old_publish_ms, 1),
        "concurrent": concurrent,
        "query_top1": top["policy_id"].iloc[0],
        "goals": {"open_ms": 1000, "query_ms": 50, "load_ms": 100, "publish_one_ms": 50,
                  "concurrent_publishes_per_s": 50},
        "measured_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

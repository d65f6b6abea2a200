"""Importing the study's release at its size: a synthetic release of N real d3rlpy ``.d3`` files.

The release is built the way the study's is shaped: an SQLite file with one table per algorithm
(``IQL``, ``ReBRAC``, ``BC`` on the demo InvertedPendulum dataset, ``CQL`` on the demo CartPole
dataset) with the columns ``environment`` (the Minari id), ``score``, ``file_path`` and one column
per hyperparameter of the algorithm's search space (``manifests/search_spaces.json``, values drawn
inside their ranges). The ``.d3`` files are real: one tiny model per table is trained on the demo
dataset and written with d3rlpy's own ``save``; the N files are hard links to those four (the
importer reads, scans and converts each one as it would a distinct file).

Each import runs in its own process (``python -c``, torch on one thread), so its peak RSS is its
own: ``VmHWM`` of ``/proc/self/status`` (not ``ru_maxrss``, which on Linux starts from the
parent's RSS at the fork), ``ru_maxrss`` elsewhere; the temporary folder's peak size is sampled
every 0.2 s from this process (``TMPDIR`` points the child at its own folder).

- ``batched``: the whole release at ``--batch-size`` (one manifest commit per batch);
- ``all_at_end`` (``--compare``): ``batch_size = N``, i.e. one commit at the end, as the importer
  did before batches;
- ``resume``: an import SIGKILLed after ``--kill-at`` of the rows (the child writes its progress
  to a file; this process kills it), then the same import rerun (timed), checked to list every
  row with the ids, hashes and scores of ``batched``; then once more over the complete zoo, which
  is the cost of recognising N already-imported rows (manifest fingerprint + verified
  provenance). ``all_imported_once`` is computed from the resumed zoo's raw Delta commits: every
  id of ``batched`` appended exactly once over the killed run and both reruns (none lost, none
  re-imported).

Usage: python benchmarks/import_scale.py [--files 10000] [--batch-size 256] [--kill-at 0.3]
       [--compare] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

CONTINUOUS = "demo-invertedpendulum-expert"
DISCRETE = "demo-cartpole-scripted"
#: table → (study algorithm, dataset, action kind)
TABLES = {"IQL": ("iql", CONTINUOUS, "continuous"), "ReBRAC": ("rebrac", CONTINUOUS, "continuous"),
          "BC": ("bc", CONTINUOUS, "continuous"), "CQL": ("cql", DISCRETE, "discrete")}

_CHILD = r"""
import json, resource, sys, time
import torch
torch.set_num_threads(1)
from jumpstart_zoo.importer.release import import_release
db, files, zoo, batch, progress_file = sys.argv[1:6]
out = open(progress_file, "w")
def hook(done, total):
    out.seek(0)
    out.write(f"{done:>12}")
    out.flush()
t0 = time.perf_counter()
r = import_release(db, files, zoo, batch_size=int(batch), normalize=False, progress=hook)
# VmHWM: this program's own high-water mark (ru_maxrss would carry the parent's RSS at fork)
hwm = [int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:")]
peak_kb = hwm[0] if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"seconds": time.perf_counter() - t0, "imported": len(r.imported),
                  "already_imported": len(r.already_imported), "skipped": len(r.skipped),
                  "commits": r.commits, "peak_rss_mb": peak_kb / 1024}))
"""


def _value(p: dict[str, Any], rng: np.random.Generator) -> Any:
    if p["dist"] == "categorical":
        return p["choices"][int(rng.integers(len(p["choices"])))]
    if p["dist"] == "int":
        return int(rng.integers(p["low"], p["high"] + 1))
    if p["dist"] == "loguniform":
        return float(np.exp(rng.uniform(np.log(p["low"]), np.log(p["high"]))))
    return float(rng.uniform(p["low"], p["high"]))


def build_release(work: Path, n: int, seed: int = 0) -> tuple[Path, Path]:
    """``(all_results.db, files folder)`` of ``n`` rows over :data:`TABLES`."""
    from jumpstart_zoo import catalog, search_spaces
    from jumpstart_zoo.datasets import demo
    from jumpstart_zoo.train.d3rlpy_run import train

    os.environ["MINARI_DATASETS_PATH"] = str(work / "minari")
    demo.generate(CONTINUOUS, n_episodes=4, max_episode_steps=60, seed=0)
    demo.generate(DISCRETE, n_episodes=4, max_episode_steps=60, seed=0)
    files = work / "files"
    (files / "templates").mkdir(parents=True)
    for table, (algo, dataset, _) in TABLES.items():
        run = train(algo, dataset, n_steps=3, seed=0, d3rlpy_kwargs={"batch_size": 8})
        run.algo.save(str(files / "templates" / f"{table}.d3"))  # d3rlpy's own writer
    rng = np.random.default_rng(seed)
    db = work / "all_results.db"
    con = sqlite3.connect(db)
    names = list(TABLES)
    for table, (algo, _, kind) in TABLES.items():
        params = search_spaces.params(algo, kind)
        cols = ", ".join(f'"{p["name"]}"' for p in params)
        con.execute(f'CREATE TABLE "{table}" (environment TEXT, score REAL, file_path TEXT, {cols})')
    for i in range(n):
        table = names[i % len(names)]
        algo, dataset, kind = TABLES[table]
        params = search_spaces.params(algo, kind)
        rel = f"{table}/{i // 1000:03d}/trial_{i}.d3"
        (files / rel).parent.mkdir(parents=True, exist_ok=True)
        os.link(files / "templates" / f"{table}.d3", files / rel)
        values = [catalog.get(dataset).minari_id, float(rng.uniform(0, 1000)), rel,
                  *[_value(p, rng) for p in params]]
        con.execute(f'INSERT INTO "{table}" VALUES ({", ".join("?" * len(values))})', values)
    con.commit()
    con.close()
    return db, files


def _tree_bytes(root: Path) -> int:
    total = 0
    for dirpath, _, names in os.walk(root):
        for name in names:
            try:
                total += os.lstat(os.path.join(dirpath, name)).st_size
            except OSError:
                pass  # deleted meanwhile
    return total


def run_import(db: Path, files: Path, zoo: Path, batch: int, work: Path, label: str, *,
               kill_after: int | None = None) -> dict[str, Any]:
    """One import in a child process; its report, temp-disk peak and wall time."""
    tmp = work / f"tmp-{label}"
    tmp.mkdir(exist_ok=True)
    progress = work / f"progress-{label}"
    progress.write_text("0")
    env = {**os.environ, "TMPDIR": str(tmp), "OMP_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(db), str(files), str(zoo),
                             str(batch), str(progress)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    peak = {"tmp": 0, "done_at_kill": None}
    stop = threading.Event()

    def sample() -> None:
        while not stop.wait(0.2):
            peak["tmp"] = max(peak["tmp"], _tree_bytes(tmp))
            if kill_after is not None and proc.poll() is None:
                text = progress.read_text().strip()
                if text and int(text) >= kill_after:
                    peak["done_at_kill"] = int(text)
                    proc.send_signal(signal.SIGKILL)

    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    out, err = proc.communicate()
    stop.set()
    thread.join()
    wall = time.perf_counter() - t0
    result: dict[str, Any] = {"wall_s": round(wall, 1), "tmp_peak_mb": round(peak["tmp"] / 2**20, 2),
                              "returncode": proc.returncode}
    if kill_after is not None:
        result["killed_after_rows"] = peak["done_at_kill"]
        return result
    if proc.returncode != 0:
        raise SystemExit(f"{label}: import failed ({proc.returncode}): {err[-2000:]}")
    report = json.loads(out.strip().splitlines()[-1])
    report["seconds"] = round(report["seconds"], 1)
    report["peak_rss_mb"] = round(report["peak_rss_mb"], 1)
    converted = report["imported"]
    report["policies_per_min"] = round(60 * converted / report["seconds"], 1) if converted else None
    return {**result, **report}


def _listing(zoo: Path) -> dict[str, tuple]:
    import jumpstart_zoo as jz

    table = jz.Registry(zoo).manifest()
    ids = table.column("policy_id").to_pylist()
    if len(ids) != len(set(ids)):
        raise SystemExit(f"{zoo}: a policy id is listed twice")
    cols = table.select(["config_sha256", "return_mean", "hyperparameters"]).to_pylist()
    return {pid: tuple(c.values()) for pid, c in zip(ids, cols, strict=True)}


def _commits_per_id(zoo: Path) -> dict[str, int]:
    """Rows appended per policy id over all of the zoo's Delta commits (the raw log: an id
    imported again after the kill shows as 2; the deduplicated manifest would show it once)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("manifest_scale", Path(__file__).with_name("manifest_scale.py"))
    assert spec is not None and spec.loader is not None
    scale = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(scale)
    return scale.committed_rows_per_id(zoo)[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--files", type=int, default=10_000)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--kill-at", type=float, default=0.3)
    ap.add_argument("--compare", action="store_true", help="also import with batch_size = N")
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    n = args.files
    with tempfile.TemporaryDirectory(prefix="import-scale-", dir=args.workdir) as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        db, files = build_release(work, n)
        build_s = time.perf_counter() - t0

        batched = run_import(db, files, work / "zoo-batched", args.batch_size, work, "batched")
        want = _listing(work / "zoo-batched")
        assert len(want) == n, f"batched import listed {len(want)} of {n}"
        all_at_end = None
        if args.compare:
            all_at_end = run_import(db, files, work / "zoo-all", n, work, "all")
            assert _listing(work / "zoo-all") == want

        zoo = work / "zoo-resume"
        killed = run_import(db, files, zoo, args.batch_size, work, "killed",
                            kill_after=int(args.kill_at * n))
        if killed["returncode"] != -signal.SIGKILL:
            raise SystemExit(f"the import was not killed: {killed}")
        committed = len(_listing(zoo)) if (zoo / "manifests").exists() else 0
        rerun = run_import(db, files, zoo, args.batch_size, work, "rerun")
        got = _listing(zoo)
        assert got == want, "the resumed zoo differs from the uninterrupted one"
        assert rerun["already_imported"] == committed and rerun["imported"] == n - committed
        noop = run_import(db, files, zoo, args.batch_size, work, "complete")
        assert noop["imported"] == 0 and noop["already_imported"] == n
        per_id = _commits_per_id(zoo)  # over the kill, the rerun and the no-op rerun
        imported_once = set(per_id) == set(want) and all(c == 1 for c in per_id.values())
        twice = sorted(i for i, c in per_id.items() if c > 1)

    result = {
        "files": n, "batch_size": args.batch_size, "build_release_s": round(build_s, 1),
        "batched": batched, "all_at_end": all_at_end,
        "resume": {"killed": killed, "committed_before_kill": committed, "rerun": rerun,
                   "rerun_over_complete_zoo": noop,
                   "recognise_ms_per_row": round(1000 * noop["seconds"] / n, 2),
                   "ids_committed": len(per_id), "ids_committed_twice_or_more": len(twice),
                   "all_imported_once": imported_once},
        "cpu_count": os.cpu_count(),
        "measured_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()

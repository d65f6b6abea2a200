"""Importing the release in batches (issue 14, part 4): one manifest commit per batch, temporary
run folders bounded by the batch, and a rerun after a SIGKILL that continues where the killed
import stopped, duplicating nothing; an id the zoo holds from anything but its release row is
never taken for an imported one. Real .d3 files written by d3rlpy, a real SQLite file, a real
subprocess killed with SIGKILL."""

import hashlib
import json
import os
import signal
import sqlite3
import struct
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import CONTINUOUS, DISCRETE, run_python

import jumpstart_zoo as jz
from jumpstart_zoo.errors import PolicyExists, ReleaseImportError
from jumpstart_zoo.importer.release import import_release

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))
ROWS = 8  # 4 IQL + 2 BC + 2 CQL
COMPARED = ["config_sha256", "model_size", "return_mean", "normalized_score", "protocol_id",
            "hyperparameters", "trial", "status", "artifact_path"]


def _release(tmp_path: Path, trained, name: str = "all_results.db") -> tuple[Path, Path]:
    files = tmp_path / "files"
    if not files.exists():
        files.mkdir()
        trained[("iql", CONTINUOUS)].algo.save(str(files / "iql.d3"))
        trained[("bc", CONTINUOUS)].algo.save(str(files / "bc.d3"))
        trained[("cql", DISCRETE)].algo.save(str(files / "cql.d3"))
    db = tmp_path / name
    con = sqlite3.connect(db)
    con.execute("CREATE TABLE IQL (environment TEXT, score REAL, file_path TEXT, expectile REAL)")
    con.executemany("INSERT INTO IQL VALUES (?, ?, 'iql.d3', ?)",
                    [(CONTINUOUS, 10.0 + i, 0.5 + 0.1 * i) for i in range(4)])
    con.execute("CREATE TABLE BC (environment TEXT, score REAL, file_path TEXT, learning_rate REAL)")
    con.executemany("INSERT INTO BC VALUES (?, ?, 'bc.d3', ?)", [(CONTINUOUS, 3.5, 1e-3), (CONTINUOUS, 4.5, 2e-3)])
    con.execute("CREATE TABLE CQL (environment TEXT, score REAL, file_path TEXT, alpha REAL)")
    con.executemany("INSERT INTO CQL VALUES (?, ?, 'cql.d3', ?)", [(DISCRETE, 7.0, 1.0), (DISCRETE, 8.0, 1.5)])
    con.commit()
    con.close()
    return db, files


def _weights(path: Path) -> tuple[dict, str]:
    """(header as parsed, sha256 of the tensor bytes) of a model.safetensors: safetensors writes
    its ``__metadata__`` map in hash order, which differs between processes, so the file's
    sha256 is not comparable across processes but its parsed header and its data are."""
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    return json.loads(data[8:8 + n]), hashlib.sha256(data[8 + n:]).hexdigest()


def _rows(zoo: Path) -> dict[str, dict]:
    table = jz.Registry(zoo).manifest()
    ids = table.column("policy_id").to_pylist()
    assert len(ids) == len(set(ids)), "a policy id is listed twice"
    out = {}
    for pid, row in zip(ids, table.select(COMPARED).to_pylist(), strict=True):
        row["weights"] = _weights(zoo / row.pop("artifact_path") / "model.safetensors")
        out[pid] = row
    return out


_KILLED = r"""
import os, signal, sys
from jumpstart_zoo.importer.release import import_release
db, files, zoo, kill_at = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
def hook(done, total):
    if done == kill_at:  # batch 1 (rows 1-3) is committed; row 4 sits converted in the temp folder
        os.kill(os.getpid(), signal.SIGKILL)
import_release(db, files, zoo, batch_size=3, normalize=False, progress=hook)
raise SystemExit("not killed")
"""


def test_sigkilled_import_resumes_and_equals_an_uninterrupted_one(trained, tmp_path):
    db, files = _release(tmp_path, trained)
    whole = tmp_path / "whole"
    ref = import_release(db, files, whole, batch_size=3, normalize=False)
    assert len(ref.imported) == ROWS and ref.commits == 3 and ref.already_imported == []

    zoo, tmp = tmp_path / "zoo", tmp_path / "tmp"
    tmp.mkdir()
    proc = run_python(_KILLED, [str(db), str(files), str(zoo), "4"], env={"TMPDIR": str(tmp)})
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    first = _rows(zoo)
    assert sorted(first) == sorted(ref.imported[:3])  # one batch committed, nothing more
    # what the kill left behind is bounded by the batch: one temp folder holding one run
    [left] = list(tmp.glob("jumpstart-import-*"))
    assert [p.name for p in left.iterdir()] == ["4"]

    again = import_release(db, files, zoo, batch_size=3, normalize=False)
    assert again.already_imported == ref.imported[:3]
    assert again.imported == ref.imported[3:] and again.commits == 2 and again.skipped == []
    resumed, uninterrupted = _rows(zoo), _rows(whole)
    assert sorted(resumed) == sorted(uninterrupted) and len(resumed) == ROWS
    for pid, row in uninterrupted.items():
        assert resumed[pid] == row, pid  # same weights, config, scores, hyperparameters
    # the rows of the first run were kept, not rewritten
    for pid, row in first.items():
        assert resumed[pid] == row

    # a third run imports nothing and needs no .d3 file: the files may even be gone
    for d3 in files.iterdir():
        d3.rename(d3.with_suffix(".gone"))
    third = import_release(db, files, zoo, batch_size=3, normalize=False)
    assert third.imported == [] and third.commits == 0 and third.skipped == []
    assert sorted(third.already_imported) == sorted(ref.imported)
    assert _rows(zoo) == resumed


def test_temp_run_folders_are_bounded_by_the_batch(trained, tmp_path, monkeypatch):
    import tempfile

    db, files = _release(tmp_path, trained)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    held, listed = [], []

    def hook(done, total):
        [folder] = list(tmp.glob("jumpstart-import-*"))
        held.append(len(list(folder.iterdir())))
        listed.append(len(jz.Registry(tmp_path / "zoo").manifest()))
        assert total == ROWS

    report = import_release(db, files, tmp_path / "zoo", batch_size=2, normalize=False,
                            progress=hook)
    assert report.commits == 4 and len(report.imported) == ROWS
    assert held == [1, 0, 1, 0, 1, 0, 1, 0]   # never more than a batch waiting
    assert listed == [0, 2, 2, 4, 4, 6, 6, 8]  # each batch visible once committed
    assert list(tmp.iterdir()) == []
    one = import_release(db, files, tmp_path / "one", batch_size=ROWS, normalize=False)
    assert one.commits == 1 and one.imported == report.imported  # the all-at-the-end import


def test_an_id_from_elsewhere_is_not_taken_for_an_imported_one(trained, run_dirs, tmp_path):
    db, files = _release(tmp_path, trained)
    zoo = tmp_path / "zoo"
    pid = f"iql/{CONTINUOUS}/trial-2"
    jz.publish(run_dirs[("iql", CONTINUOUS)], zoo=zoo, policy_id=pid, verify=False)
    before = _rows(zoo)
    with pytest.raises(PolicyExists, match=f"{pid}.*not imported from all_results.db, table IQL, "
                                           "rowid 3"):
        import_release(db, files, zoo, batch_size=3, normalize=False)
    assert _rows(zoo) == before  # refused before any batch was published
    with pytest.raises(PolicyExists):
        import_release(db, files, zoo, batch_size=3, normalize=False, skip_bad=True)
    assert _rows(zoo) == before

    # the same rows under another release file: the manifest agrees (score, hyperparameters,
    # protocol) but the provenance names another database, so they are not "already imported"
    done = tmp_path / "done"
    import_release(db, files, done, normalize=False)
    other, _ = _release(tmp_path, trained, name="all_results_v2.db")
    with pytest.raises(PolicyExists, match="not imported from all_results_v2.db, table BC, rowid 1"):
        import_release(other, files, done, normalize=False)
    # a changed score in the same release file is not the same row either
    con = sqlite3.connect(db)
    con.execute("UPDATE CQL SET score = 9.5 WHERE rowid = 2")
    con.commit()
    con.close()
    with pytest.raises(PolicyExists, match=f"cql/{DISCRETE}/trial-1"):
        import_release(db, files, done, normalize=False)

    with pytest.raises(PolicyExists, match="resume is off"):
        import_release(db, files, done, normalize=False, resume=False)
    report = import_release(db, files, zoo, batch_size=3, normalize=False, overwrite=True)
    assert len(report.imported) == ROWS and report.already_imported == []
    assert _rows(zoo)[pid]["protocol_id"] == "jumpstart-release-db"
    with pytest.raises(ReleaseImportError, match="batch_size"):
        import_release(db, files, zoo, batch_size=0)


def test_cli_resumes_and_reports_skipped_rows(trained, tmp_path):
    db, files = _release(tmp_path, trained)
    (files / "iql.d3").rename(files / "iql.keep")  # the IQL rows are bad for now
    zoo = tmp_path / "zoo"
    env = {**os.environ, "JUMPSTART_ZOO_HOME": str(tmp_path / "home")}
    cmd = [EXE, "import-jumpstart", "--db", str(db), "--files", str(files), "--zoo", str(zoo),
           "--skip-bad", "--batch-size", "3", "--json"]
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert len(out["imported"]) == 4 and out["commits"] == 2 and out["already_imported"] == []
    assert [row[:2] for row in out["skipped"]] == [["IQL", i] for i in (1, 2, 3, 4)]
    (files / "iql.keep").rename(files / "iql.d3")
    r = subprocess.run(cmd[:-1], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "imported 4 policies in 2 commits; 4 already imported (skipped)" in r.stdout
    assert len(_rows(zoo)) == ROWS
    bad = subprocess.run([*cmd[:-3], "--batch-size", "0"], capture_output=True, text=True,
                         env=env, timeout=600)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr

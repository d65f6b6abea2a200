"""Importing the study's release: real .d3 files written by d3rlpy, a real SQLite file, and
pickles that try to run code."""

import io
import os
import pickle
import sqlite3

import numpy as np
import pytest
import torch
from conftest import CONTINUOUS, DISCRETE, tree_snapshot

import jumpstart_zoo as jz
from eval_harness.envs import env_info
from eval_harness.protocol import STUDY_PROTOCOL
from eval_harness.references import get_references
from jumpstart_zoo.datasets.minari_io import content_sha256, episode_returns, load_dataset
from jumpstart_zoo.errors import ReleaseImportError, UnsafePickleError
from jumpstart_zoo.importer.release import RELEASE_PROTOCOL_ID, import_release, table_algorithm
from jumpstart_zoo.importer.safe_d3 import load_d3_algo


def _release(tmp_path, trained, extra_rows=()):
    files = tmp_path / "files"
    (files / "iql").mkdir(parents=True)
    (files / "cql").mkdir()
    trained[("iql", CONTINUOUS)].algo.save(str(files / "iql" / "a.d3"))
    trained[("iql", CONTINUOUS)].algo.save(str(files / "iql" / "b.d3"))
    trained[("cql", DISCRETE)].algo.save(str(files / "cql" / "c.d3"))
    trained[("dt", CONTINUOUS)].algo.save(str(files / "dt.d3"))
    db = tmp_path / "all_results.db"
    con = sqlite3.connect(db)
    con.execute("CREATE TABLE IQL (environment TEXT, score REAL, file_path TEXT, expectile REAL, n_critics INTEGER)")
    con.execute("INSERT INTO IQL VALUES ('jumpstart-demo/invertedpendulum/expert-v0', 0.61, 'iql/a.d3', 0.7, 2)")
    con.execute("INSERT INTO IQL VALUES ('demo-invertedpendulum-expert', 0.42, 'iql/b.d3', 0.9, 1)")
    con.execute("CREATE TABLE CQL (environment TEXT, score REAL, file_path TEXT, alpha REAL)")
    con.execute("INSERT INTO CQL VALUES ('jumpstart-demo/cartpole/scripted-v0', 0.3, 'cql/c.d3', 1.5)")
    con.execute("CREATE TABLE DT (environment TEXT, score REAL, file_path TEXT, target_return REAL)")
    con.execute("INSERT INTO DT VALUES ('demo-invertedpendulum-expert', 0.5, 'dt.d3', 60.0)")
    con.execute("CREATE TABLE runs_meta (k TEXT)")
    for sql in extra_rows:
        con.execute(sql)
    con.commit()
    con.close()
    return db, files


def test_import_release(trained, tmp_path):
    db, files = _release(tmp_path, trained)
    zoo = tmp_path / "zoo"
    report = import_release(db, files, zoo)
    assert sorted(report.imported) == [
        "cql/demo-cartpole-scripted/trial-0", "dt/demo-invertedpendulum-expert/trial-0",
        "iql/demo-invertedpendulum-expert/trial-0", "iql/demo-invertedpendulum-expert/trial-1"]
    assert report.ignored_tables == ["runs_meta"]
    info = jz.info("iql/demo-invertedpendulum-expert/trial-1", zoo=zoo)
    row = info.row
    # the release's score is a raw mean return: kept as such, normalized with our references
    refs = get_references(env_info(CONTINUOUS, STUDY_PROTOCOL), load_dataset(CONTINUOUS),
                          content_sha256(load_dataset(CONTINUOUS)))
    assert refs.r_expert == pytest.approx(float(np.mean(episode_returns(load_dataset(CONTINUOUS)))))
    assert row["return_mean"] == 0.42 and row["protocol_id"] == RELEASE_PROTOCOL_ID
    assert row["normalized_score"] == pytest.approx((0.42 - refs.r_random) / (refs.r_expert - refs.r_random))
    assert row["normalized_score"] != 0.42 and row["n_episodes"] == 100
    ev = info.provenance["evaluation"]
    assert ev["reported_return"] == 0.42 and ev["r_random"] == refs.r_random
    assert ev["references"]["protocol_id"] == STUDY_PROTOCOL.id
    assert sorted(report.normalized) == sorted([CONTINUOUS, DISCRETE]) and report.unnormalized == {}
    assert info.config["preprocessing"] == {"recipe": "study", "params": {"domain": "MuJoCo"}}
    assert row["hp.iql.expectile"] == 0.9 and row["hp.iql.n_critics"] == 1
    best = jz.Registry(zoo).resolve("iql/demo-invertedpendulum-expert/best")
    assert best["policy_id"].endswith("trial-0")
    obs = np.random.default_rng(0).normal(size=(4, 4)).astype(np.float32)
    torch.manual_seed(0)
    want = trained[("iql", CONTINUOUS)].algo.predict(obs)
    assert np.array_equal(jz.load("iql/demo-invertedpendulum-expert/trial-0", zoo=zoo).act(obs), want)
    cobs = np.random.default_rng(1).normal(size=(4, 4)).astype(np.float32)
    assert np.array_equal(jz.load("cql/demo-cartpole-scripted/trial-0", zoo=zoo).act(cobs),
                          trained[("cql", DISCRETE)].algo.predict(cobs))
    dt = jz.info("dt/demo-invertedpendulum-expert/trial-0", zoo=zoo)
    assert dt.config["inference"]["target_return"] == 60.0
    assert dt.provenance["extra"]["imported_from"]["table"] == "DT"


def test_table_names():
    assert table_algorithm("ReBRAC") == "rebrac"
    assert table_algorithm("VQ-BeT") == "vqbet"
    assert table_algorithm("Diffusion") == "diffusion"
    assert table_algorithm("decision_transformer") == "dt"
    assert table_algorithm("sqlite_sequence") is None


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /tmp/jumpstart_pwned",))


def test_malicious_outer_pickle_is_refused(tmp_path):
    path = tmp_path / "evil.d3"
    path.write_bytes(pickle.dumps({"torch": b"", "config": "{}", "version": "2.8.1", "x": _Evil()}))
    with pytest.raises(UnsafePickleError, match="posix.system|os.system") as ei:
        load_d3_algo(path)
    assert ei.value.path == str(path)
    assert not os.path.exists("/tmp/jumpstart_pwned")


def test_malicious_torch_payload_is_refused(tmp_path):
    buf = io.BytesIO()
    torch.save({"policy": _Evil()}, buf)
    path = tmp_path / "evil2.d3"
    path.write_bytes(pickle.dumps({"torch": buf.getvalue(), "config": "{}", "version": "2.8.1"}))
    with pytest.raises(UnsafePickleError, match="torch payload"):
        load_d3_algo(path)
    assert not os.path.exists("/tmp/jumpstart_pwned")


def test_one_bad_row_aborts_and_publishes_nothing(trained, tmp_path):
    evil = tmp_path / "files" / "evil.d3"
    db, files = _release(tmp_path, trained, extra_rows=[
        "INSERT INTO IQL VALUES ('demo-invertedpendulum-expert', 0.1, 'evil.d3', 0.5, 1)"])
    evil.write_bytes(pickle.dumps({"torch": b"", "config": "{}", "x": _Evil()}))
    zoo = tmp_path / "zoo"
    with pytest.raises(UnsafePickleError):
        import_release(db, files, zoo)
    assert not zoo.exists() or tree_snapshot(zoo) == {}
    report = import_release(db, files, zoo, skip_bad=True)
    assert len(report.imported) == 4
    assert report.skipped and report.skipped[0][0] == "IQL" and "evil.d3" in report.skipped[0][2]


@pytest.mark.parametrize("sql, match", [
    ("INSERT INTO IQL VALUES ('antmaze-larg-play', 0.1, 'iql/a.d3', 0.5, 1)", "antmaze-large-play"),
    ("INSERT INTO IQL VALUES ('demo-invertedpendulum-expert', 0.1, 'nope.d3', 0.5, 1)", "does not exist"),
    ("INSERT INTO IQL VALUES ('demo-invertedpendulum-expert', 0.1, '../../etc/passwd', 0.5, 1)", "leaves"),
    ("INSERT INTO IQL VALUES ('demo-cartpole-scripted', 0.1, 'iql/a.d3', 0.5, 1)", "discrete"),
])
def test_bad_rows_are_named(trained, tmp_path, sql, match):
    db, files = _release(tmp_path, trained, extra_rows=[sql])
    with pytest.raises(ReleaseImportError, match=match) as ei:
        import_release(db, files, tmp_path / "zoo")
    assert "table IQL, rowid 3" in str(ei.value)
    assert not (tmp_path / "zoo" / "manifests").exists()


def test_bad_release_files(tmp_path):
    (tmp_path / "notdb").write_text("hello")
    with pytest.raises(ReleaseImportError, match="not an SQLite"):
        import_release(tmp_path / "notdb", tmp_path, tmp_path / "zoo")
    db = tmp_path / "x.db"
    con = sqlite3.connect(db)
    con.execute("CREATE TABLE BC (environment TEXT, score REAL)")
    con.commit()
    con.close()
    with pytest.raises(ReleaseImportError, match=r"table BC lacks column\(s\) \['file_path'\]"):
        import_release(db, tmp_path, tmp_path / "zoo")

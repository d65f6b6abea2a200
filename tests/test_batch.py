"""Batch re-evaluation: resumable, results keyed by (policy id, protocol id), visible in
list_policies, and the jumpstart-eval command line."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import CONTINUOUS, DISCRETE, artifact_folder

import jumpstart_zoo as jz
from eval_harness import Protocol
from eval_harness.batch import batch_evaluate
from jumpstart_zoo.manifest.evaluations import EVALUATIONS_RELPATH, read_evaluations

EVAL = str(Path(sys.executable).with_name("jumpstart-eval"))


@pytest.fixture
def zoo(run_dirs, tmp_path):
    z = tmp_path / "zoo"
    jz.publish([run_dirs[(a, d)] for a, d in [("bc", DISCRETE), ("bcq", DISCRETE), ("cql", DISCRETE),
                                              ("bc", CONTINUOUS), ("iql", CONTINUOUS)]], zoo=z)
    return z


def test_batch_records_results_visible_in_list_policies(zoo, tmp_path):
    p = Protocol(episodes=3, num_envs=3)
    report = batch_evaluate(zoo, p, filters={"dataset": DISCRETE}, mcap_dir=tmp_path / "logs",
                            progress=False)
    assert sorted(report.evaluated) == [f"{a}/{DISCRETE}/seed-0" for a in ("bc", "bcq", "cql")]
    assert len(list((tmp_path / "logs").glob("*.mcap"))) == 3
    ev = read_evaluations(zoo)
    assert ev.num_rows == 3 and set(ev.column("protocol_id").to_pylist()) == {p.id}
    df = jz.list_policies(zoo=zoo, protocol=p.id, sort="id", ascending=True)
    scored = df[df["dataset"] == DISCRETE]
    assert scored["normalized_score"].notna().all() and (scored["protocol_id"] == p.id).all()
    assert df[df["dataset"] == CONTINUOUS]["normalized_score"].isna().all()
    counts = jz.list_policies(zoo=zoo, protocol=p.id, columns=["policy_id", "n_episodes"])
    assert sorted(counts["n_episodes"].dropna().tolist()) == [3, 3, 3]
    again = batch_evaluate(zoo, p, filters={"dataset": DISCRETE}, progress=False)
    assert again.evaluated == [] and len(again.skipped) == 3
    assert read_evaluations(zoo).num_rows == 3


def test_killed_batch_resumes_without_duplicates_or_losses(zoo):
    p = Protocol(episodes=40, num_envs=4)
    code = ("import sys; from eval_harness import Protocol; from eval_harness.batch import batch_evaluate; "
            "batch_evaluate(sys.argv[1], Protocol(episodes=40, num_envs=4), progress=False)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(zoo)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    path = zoo / EVALUATIONS_RELPATH
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if path.exists() and read_evaluations(zoo).num_rows >= 1:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = read_evaluations(zoo).num_rows
    assert 1 <= partial < 5, "kill landed after the batch finished; make the batch longer"
    report = batch_evaluate(zoo, p, progress=False)
    assert len(report.skipped) == partial and len(report.evaluated) == 5 - partial
    ev = read_evaluations(zoo)
    assert ev.num_rows == 5 and len(set(ev.column("policy_id").to_pylist())) == 5


def test_failed_policy_is_reported_not_recorded(zoo):
    weights = artifact_folder(zoo, "bc/demo-cartpole-scripted/seed-0") / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-1] + b"\x00")
    report = batch_evaluate(zoo, Protocol(episodes=2), filters={"dataset": DISCRETE}, progress=False)
    assert [pid for pid, _ in report.failed] == [f"bc/{DISCRETE}/seed-0"]
    assert "IntegrityError" in report.failed[0][1]
    assert f"bc/{DISCRETE}/seed-0" not in read_evaluations(zoo).column("policy_id").to_pylist()


def _cli(*args):
    return subprocess.run([EVAL, *map(str, args)], capture_output=True, text=True, timeout=600)


def test_jumpstart_eval_cli(zoo, tmp_path):
    mcap = tmp_path / "run.mcap"
    r = _cli("run", f"bc/{DISCRETE}/seed-0", "--zoo", zoo, "--episodes", 4, "--num-envs", 2,
             "--mcap", mcap, "--record", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert len(out["returns"]) == 4 and out["protocol"]["episodes"] == 4
    assert read_evaluations(zoo).column("protocol_id").to_pylist() == [out["protocol_id"]]
    r = _cli("audit", mcap, "--replay", "--zoo", zoo)
    assert r.returncode == 0 and "audit passed" in r.stdout, r.stderr[-2000:]
    r = _cli("batch", "--zoo", zoo, "--filter", "algorithm=iql", "--protocol", "jumpstart-study", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["evaluated"] == [f"iql/{CONTINUOUS}/seed-0"]
    r = _cli("run", f"bc/{DISCRETE}/seed-7", "--zoo", zoo)
    assert r.returncode == 2 and "did you mean" in r.stderr
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"schema_version": 1, "episodes": "ten"}))
    r = _cli("run", f"bc/{DISCRETE}/seed-0", "--zoo", zoo, "--protocol", bad)
    assert r.returncode == 2 and "episodes" in r.stderr
    r = _cli("batch", "--zoo", zoo, "--filter", "algo=iql")
    assert r.returncode == 2 and "key=value" in r.stderr
    r = _cli("protocols")
    assert r.returncode == 0 and "jumpstart-study" in r.stdout

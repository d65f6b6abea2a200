"""The jumpstart-zoo console script, run as a user runs it."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import CONTINUOUS, DISCRETE

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))


def _cli(*args, env=None):
    return subprocess.run([EXE, *map(str, args)], capture_output=True, text=True, timeout=300, env=env)


@pytest.fixture
def zoo(run_dirs, tmp_path):
    z = tmp_path / "zoo"
    r = _cli("publish", run_dirs[("iql", CONTINUOUS)], run_dirs[("bc", DISCRETE)], "--zoo", z, "--json")
    assert r.returncode == 0, r.stderr
    assert sorted(json.loads(r.stdout)) == ["bc/demo-cartpole-scripted/seed-0",
                                            "iql/demo-invertedpendulum-expert/seed-0"]
    return z


def test_list_and_info(zoo):
    r = _cli("list", "--zoo", zoo, "--json", "--algorithm", "iql")
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)
    assert [x["policy_id"] for x in rows] == ["iql/demo-invertedpendulum-expert/seed-0"]
    r = _cli("list", "--zoo", zoo, "--dataset", "demo-*")
    assert r.returncode == 0 and "2 policies" in r.stdout
    r = _cli("info", "iql/demo-invertedpendulum-expert/seed-0", "--zoo", zoo, "--json")
    info = json.loads(r.stdout)
    assert info["config"]["algorithm"] == "iql" and len(info["files"]) == 4
    r = _cli("info", "iql/demo-invertedpendulum-expert/seed-0", "--zoo", zoo)
    assert r.returncode == 0 and "model.safetensors" in r.stdout


def test_errors_are_one_line_with_exit_code_2(zoo, run_dirs):
    r = _cli("info", "iql/demo-invertedpendulum-expertt/seed-0", "--zoo", zoo)
    assert r.returncode == 2
    assert "unknown dataset" in r.stderr and "demo-invertedpendulum-expert" in r.stderr
    assert "Traceback" not in r.stderr
    r = _cli("info", "iql/demo-invertedpendulum-expert/seed-5", "--zoo", zoo)
    assert r.returncode == 2 and "did you mean" in r.stderr
    r = _cli("publish", run_dirs[("iql", CONTINUOUS)], "--zoo", zoo)
    assert r.returncode == 2 and "already published" in r.stderr
    r = _cli("list", "--zoo", zoo, "--sort", "bogus")
    assert r.returncode == 2 and "unknown sort key" in r.stderr


def test_help_has_examples():
    r = _cli("list", "--help")
    assert r.returncode == 0 and "Example:" in r.stdout
    r = _cli("--help")
    assert r.returncode == 0 and "import-jumpstart" in r.stdout

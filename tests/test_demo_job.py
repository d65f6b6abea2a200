"""The README's main job, end to end (slow: trains 12 short d3rlpy runs)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

import jumpstart_zoo as jz

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))


@pytest.mark.slow
def test_demo_builds_a_zoo_and_acts(tmp_path, monkeypatch):
    home = tmp_path / "demo_home"
    monkeypatch.setenv("JUMPSTART_ZOO_HOME", str(home))
    r = subprocess.run([EXE, "demo"], capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    assert "published 13 policies" in r.stdout
    assert "demo finished" in r.stdout
    df = jz.list_policies(zoo=home / "zoo")
    assert len(df) == 13
    assert set(df["algorithm"]) == {"bc", "bcp", "bcq", "cql", "dt", "iql", "rebrac"}
    # the expert-data BC policy really balances the pendulum for the whole episode
    assert "return 1000.0 in 1000 steps" in r.stdout
    # the Makefile's evaluation steps: run with an MCAP log, record, audit with replay
    log = home / "audit" / "demo-bc.mcap"
    ev = str(Path(sys.executable).with_name("jumpstart-eval"))
    pid = "bc/demo-invertedpendulum-expert/seed-0"
    r = subprocess.run([ev, "run", pid, "--episodes", "20", "--mcap", str(log), "--record", "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    result = json.loads(r.stdout)
    assert result["normalized_score"] > 0.5  # BC copies the near-deterministic expert
    r = subprocess.run([ev, "audit", str(log), "--replay"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "audit passed" in r.stdout, r.stderr[-3000:]
    # the pipeline's correctness bar on the planner-driven PointMaze data (dict observations,
    # flatten recipe, continuing task with the recipe's time limit)
    r = subprocess.run([ev, "run", "bc/demo-pointmaze-umaze/seed-0", "--episodes", "20", "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["normalized_score"] > 0.5
    # running it again is idempotent (datasets reused, policies overwritten)
    r2 = subprocess.run([EXE, "demo"], capture_output=True, text=True, timeout=1200)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert len(jz.list_policies(zoo=home / "zoo")) == 13

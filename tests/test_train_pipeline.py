"""jumpstart-zoo train: validated before training, evaluated by the harness plugin, published."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import CONTINUOUS, DISCRETE

import jumpstart_zoo as jz
from jumpstart_zoo.train.pipeline import TrainingDiverged, budget_for, train_and_publish

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))


def test_budgets_are_the_studys():
    assert budget_for("iql", "continuous", 10_000, 256).gradient_steps == 500_000
    assert budget_for("cql", "discrete", 10_000, 256).gradient_steps == 250_000
    b = budget_for("bc", "continuous", 10_000, 256)
    assert b.epochs == 50 and b.gradient_steps == 50 * math.ceil(10_000 / 256)
    assert budget_for("bc", "continuous", 10_000, 256, steps=7).gradient_steps == 7
    assert budget_for("iql", "continuous", 1000, 100, epochs=2).gradient_steps == 20
    with pytest.raises(ValueError, match="not both"):
        budget_for("bc", "continuous", 10, 2, steps=1, epochs=1)


def test_train_evaluates_and_publishes_a_trial(minari_dir, tmp_path):
    zoo = tmp_path / "zoo"
    pid, ev = train_and_publish("iql", CONTINUOUS, hyperparameters={"expectile": 0.8}, steps=3,
                                d3rlpy_kwargs={"batch_size": 8}, trial=4, search="random",
                                zoo=zoo, show_progress=False)
    assert pid == f"iql/{CONTINUOUS}/trial-4"
    assert ev is not None and len(ev["returns"]) == 100 and ev["protocol"]["name"] == "jumpstart-study"
    row = jz.info(pid, zoo=zoo).row
    assert row["normalized_score"] == ev["normalized_score"] and row["n_episodes"] == 100
    assert row["gradient_steps"] == 3 and row["hp.iql.expectile"] == 0.8 and row["search"] == "random"


def test_diverged_run_is_not_published(minari_dir, tmp_path, monkeypatch):
    import d3rlpy

    real = d3rlpy.algos.BC.fit
    monkeypatch.setattr(d3rlpy.algos.BC, "fit", lambda self, *a, **k: (real(self, *a, **k), [(1, {"loss": float("nan")})])[1])
    with pytest.raises(TrainingDiverged, match="diverged"):
        train_and_publish("bc", CONTINUOUS, steps=2, d3rlpy_kwargs={"batch_size": 4},
                          zoo=tmp_path / "zoo", evaluate=False, show_progress=False)
    assert not (tmp_path / "zoo").exists()


def _cli(*args):
    return subprocess.run([EXE, *map(str, args)], capture_output=True, text=True, timeout=600)


def test_train_cli(minari_dir, tmp_path):
    zoo = tmp_path / "zoo"
    r = _cli("train", "--algorithm", "cql", "--dataset", DISCRETE, "--trial-params",
             json.dumps({"alpha": 1.0, "n_critics": 2}), "--steps", 3, "--batch-size", 8,
             "--trial", 0, "--zoo", zoo, "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["policy_id"] == f"cql/{DISCRETE}/trial-0" and out["normalized_score"] is not None
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"algorithm": "bc", "hyperparameters": {"hidden_units": 128}}))
    r = _cli("train", "-a", "bc", "-d", CONTINUOUS, "--config", cfg, "--steps", 2, "--no-eval",
             "--zoo", zoo, "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    for args, message in [
        (("-a", "iql", "-d", DISCRETE), "discrete-action search space"),
        (("-a", "iqll", "-d", CONTINUOUS), "did you mean 'iql'"),
        (("-a", "iql", "-d", "hoper-expert"), "hopper-expert"),
        (("-a", "iql", "-d", CONTINUOUS, "--trial-params", '{"expectile": 3}'), "outside the study's range"),
        (("-a", "iql", "-d", CONTINUOUS, "--trial-params", '{"expectile": "x"}'), "must be a number"),
        (("-a", "iql", "-d", CONTINUOUS, "--trial-params", "{oops"), "not JSON"),
    ]:
        r = _cli("train", *args, "--steps", 2, "--zoo", zoo)
        assert r.returncode == 2 and message in r.stderr, (args, r.stderr[-1500:])
    assert len(jz.list_policies(zoo=zoo)) == 2

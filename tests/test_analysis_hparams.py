"""Hyperparameter sensitivity and median-transfer defaults on sweeps with a known answer."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jumpstart_zoo import search_spaces
from jumpstart_zoo.analysis.defaults import defaults_cv, median_defaults, write_config
from jumpstart_zoo.analysis.scores import ScoresError
from jumpstart_zoo.analysis.sensitivity import encode, hyperparameter_sensitivity
from jumpstart_zoo.train.hyperparameters import validate

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))
DATASETS = ["hopper-medium", "hopper-expert", "walker2d-medium", "halfcheetah-medium"]


def _sample(rng, p):
    if p["dist"] == "categorical":
        return p["choices"][rng.integers(len(p["choices"]))]
    if p["dist"] == "int":
        return int(rng.integers(int(p["low"]), int(p["high"]) + 1))
    if p["dist"] == "loguniform":
        return float(np.exp(rng.uniform(np.log(p["low"]), np.log(p["high"]))))
    return float(rng.uniform(p["low"], p["high"]))


def _sweeps(n=40, seed=0):
    """IQL sweeps whose score is driven by expectile (strongly) and n_critics (weakly)."""
    rng = np.random.default_rng(seed)
    space = search_spaces.params("iql", "continuous")
    rows = []
    for ds in DATASETS:
        for _ in range(n):
            hp = {p["name"]: _sample(rng, p) for p in space}
            score = 2.0 * hp["expectile"] + 0.05 * hp["n_critics"] + rng.normal(0, 0.05)
            rows.append({"algorithm": "iql", "dataset": ds, "normalized_score": score,
                         "hyperparameters": json.dumps(hp)})
    return pd.DataFrame(rows)


def test_sensitivity_finds_the_parameter_that_drives_the_score():
    out = hyperparameter_sensitivity(_sweeps(), min_trials=10, top_k=2)
    per = pd.DataFrame(out["per_dataset"])
    assert set(per["dataset"]) == set(DATASETS) and (per["n_trials"] == 40).all()
    assert per.groupby("dataset")["share"].sum().round(9).eq(1.0).all()
    summary = out["summary"]["iql"]
    assert summary[0]["param"] == "expectile" and summary[0]["median_abs_rho"] > 0.8
    assert summary[1]["param"] == "n_critics"
    assert 0 < out["top_k_share"]["iql"] <= 1 and out["top_k"] == 2
    assert out["top_k_share"]["iql"] > 0.5  # two of seven parameters carry most of it


def test_sensitivity_encodings_and_skips():
    p_cat = {"name": "policy_type", "dist": "categorical", "choices": ["deterministic", "stochastic"]}
    assert encode(p_cat, "stochastic") == 1.0
    p_log = {"name": "lr", "dist": "loguniform", "low": 1e-5, "high": 1e-2}
    assert encode(p_log, 1e-3) == pytest.approx(np.log(1e-3))
    with pytest.raises(ScoresError, match="not one of"):
        encode(p_cat, "gaussian")
    few = _sweeps(n=3)
    out = hyperparameter_sensitivity(few, min_trials=5)
    assert out["per_dataset"] == [] and len(out["skipped"]) == len(DATASETS)
    with pytest.raises(ScoresError, match="missing column"):
        hyperparameter_sensitivity(few.drop(columns=["hyperparameters"]))


def test_median_defaults_use_log_space_modes_and_the_top_trials():
    rows = []
    for ds, lr, crit in (("hopper-medium", 1e-4, 2), ("hopper-expert", 1e-2, 2), ("walker2d-medium", 1e-3, 4)):
        best = {"actor_learning_rate": lr, "critic_learning_rate": lr, "expectile": 0.8, "gamma": 0.99,
                "tau": 0.005, "n_critics": crit, "weight_temp": 3.0}
        rows.append({"algorithm": "iql", "dataset": ds, "normalized_score": 1.0, "hyperparameters": best})
        for k in range(9):  # worse trials that must not enter the pool
            bad = {**best, "expectile": 0.5, "actor_learning_rate": 1e-5, "n_critics": 1}
            rows.append({"algorithm": "iql", "dataset": ds, "normalized_score": 0.1 * k / 9,
                         "hyperparameters": bad})
    trials = pd.DataFrame(rows)
    doc = median_defaults(trials, "iql")
    hp = doc["hyperparameters"]
    assert hp["actor_learning_rate"] == pytest.approx(1e-3)  # geometric, not arithmetic (3.4e-3)
    assert hp["expectile"] == 0.8 and hp["n_critics"] == 2 and isinstance(hp["n_critics"], int)
    assert doc["source"]["pooled_trials"] == 3
    assert validate("iql", "continuous", hp) == hp  # inside the study's space
    held = median_defaults(trials, "iql", exclude=("hopper-medium", "hopper-expert"))
    assert held["hyperparameters"]["actor_learning_rate"] == pytest.approx(1e-3)
    assert held["source"]["datasets"] == ["walker2d-medium"]
    with pytest.raises(ScoresError, match="no scored continuous trials of 'cql'"):
        median_defaults(trials, "cql")


def test_defaults_cv_holds_datasets_out_and_the_config_trains(tmp_path):
    trials = _sweeps(n=20)
    cv = defaults_cv(trials, "iql", np.random.default_rng(0), folds=2)
    held = [d for f in cv["folds"] for d in f["held_out"]]
    assert sorted(held) == sorted(DATASETS)
    for f in cv["folds"]:
        assert not set(f["held_out"]) & set(f["config"]["source"]["datasets"])
        for row in f["datasets"]:
            assert row["proxy_score"] <= row["best_score"]
    # defaults learned where high expectile wins beat the held-out sweeps' median trial
    assert cv["beats_median_rate"] > 0.5 and cv["mean_proxy_score"] > cv["mean_median_score"]
    with pytest.raises(ScoresError, match="5 folds need"):
        defaults_cv(trials, "iql", np.random.default_rng(0), folds=5)
    path = write_config(cv["folds"][0]["config"], tmp_path / "iql.json")
    from jumpstart_zoo.cli.training import _load_params

    params = _load_params(path, None, "iql")
    assert validate("iql", "continuous", params) == params


def test_hparams_cli(tmp_path):
    csv = tmp_path / "trials.csv"
    _sweeps(n=12).to_csv(csv, index=False)
    r = subprocess.run([EXE, "analyze", "sensitivity", "--trials", str(csv), "--min-trials", "10",
                        "-a", "iql", "--plot", str(tmp_path / "h.png")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["summary"]["iql"][0]["param"] == "expectile"
    assert (tmp_path / "h.png").stat().st_size > 1000
    out = tmp_path / "defaults.json"
    r = subprocess.run([EXE, "analyze", "defaults", "-a", "iql", "--trials", str(csv), "--folds", "2",
                        "--out", str(out), "--folds-dir", str(tmp_path / "folds")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert doc["algorithm"] == "iql" and set(doc["hyperparameters"]) == {
        p["name"] for p in search_spaces.params("iql", "continuous")}
    assert len(list((tmp_path / "folds").glob("iql-fold-*.json"))) == 2
    r = subprocess.run([EXE, "analyze", "defaults", "-a", "iql", "--trials", str(csv),
                        "--action-space", "pixels"], capture_output=True, text=True)
    assert r.returncode == 2 and "invalid --action-space 'pixels'" in r.stderr

"""retrain-p95 and baseline: the study's strong-baseline rule on a real (tiny) sweep."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import DISCRETE

import jumpstart_zoo as jz
from eval_harness import Protocol, save_protocol
from jumpstart_zoo.train.baselines import baseline, p95_trial, retrain_p95
from jumpstart_zoo.train.sweep import sweep

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))


def test_retrain_p95_and_baseline(minari_dir, tmp_path):
    proto = str(save_protocol(Protocol(episodes=3, num_envs=3, name="quick"), tmp_path / "q.json"))
    zoo = tmp_path / "zoo"
    with pytest.raises(jz.PolicyNotFound, match="run a sweep first"):
        p95_trial(zoo, "bc", DISCRETE)
    sweep("bc", DISCRETE, trials=4, search="random", storage=f"sqlite:///{tmp_path / 's.db'}",
          steps=2, d3rlpy_kwargs={"batch_size": 8}, protocol=proto, zoo=zoo, progress=False)
    trials = jz.list_policies(zoo=zoo, columns=["policy_id", "trial", "normalized_score"])
    row = p95_trial(zoo, "bc", DISCRETE)
    ranked = trials.sort_values(["normalized_score", "trial"], ascending=[True, False])["policy_id"].tolist()
    assert row["policy_id"] == ranked[3]  # ceil(0.95 * 4) = 4th of 4 by score
    ids = retrain_p95("bc", DISCRETE, seeds=2, steps=2, protocol=proto, zoo=zoo, show_progress=False)
    assert ids == [f"bc/{DISCRETE}/seed-0", f"bc/{DISCRETE}/seed-1"]
    reg = jz.Registry(zoo)
    assert reg.resolve(f"bc/{DISCRETE}/p95")["policy_id"] == ids[0]
    best = trials.sort_values(["normalized_score", "trial"], ascending=[False, True]).iloc[0]["policy_id"]
    assert reg.resolve(f"bc/{DISCRETE}/best")["policy_id"] == best
    seed_row = reg.resolve(ids[1])
    assert json.loads(seed_row["hyperparameters"]) == json.loads(row["hyperparameters"])
    doc = baseline(f"bc/{DISCRETE}", zoo=zoo)
    assert doc["policy_id"] == ids[0] and len(doc["seed_scores"]) == 2
    assert "--trial-params" in doc["retrain"] and "batch_size" not in doc["retrain"].split("--trial-params")[1].split("'")[1]
    r = subprocess.run([EXE, "baseline", f"bc/{DISCRETE}", "--zoo", str(zoo)], capture_output=True, text=True)
    assert r.returncode == 0 and "p95" in r.stdout and "retrain" in r.stdout, r.stderr[-2000:]
    r = subprocess.run([EXE, "baseline", f"iql/{DISCRETE}", "--zoo", str(zoo)], capture_output=True, text=True)
    assert r.returncode == 2

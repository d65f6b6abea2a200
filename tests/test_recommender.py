"""Dataset features and the recommender, evaluated leave-one-environment-family-out."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import CONTINUOUS

from jumpstart_zoo.analysis.features import (
    FEATURES,
    dataset_features,
    family,
    features_table,
    known_fraction,
    variant,
)
from jumpstart_zoo.analysis.recommender import (
    METRICS,
    MODELS,
    evaluate_recommenders,
    ranking_metrics,
    recommend,
)
from jumpstart_zoo.analysis.scores import read_scores

REF = Path(__file__).resolve().parents[1] / "manifests" / "reference" / "paper_continuous_scores.csv"
EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))


@pytest.fixture(scope="module")
def scores():
    return read_scores(REF)


def test_ranking_metrics_by_hand():
    algos = ["a", "b", "c", "d"]
    true = np.array([0.9, 0.5, 0.1, 0.0])
    perfect = ranking_metrics(true.copy(), true, algos)
    assert perfect == {"top3_overlap": 1.0, "winner_in_top3": 1.0, "regret": 0.0, "ndcg3": 1.0,
                       "kendall_tau": 1.0}
    worst = ranking_metrics(-true, true, algos)  # predicts d, c, b first
    assert worst["top3_overlap"] == pytest.approx(2 / 3) and worst["winner_in_top3"] == 0.0
    assert worst["regret"] == pytest.approx(0.4) and worst["kendall_tau"] == -1.0
    rel = true - true.min()
    ideal = rel[0] + rel[1] / math.log2(3) + rel[2] / 2
    assert worst["ndcg3"] == pytest.approx((rel[3] + rel[2] / math.log2(3) + rel[1] / 2) / ideal)


def test_features_from_minari_env_table_and_catalog(minari_dir):
    local = dataset_features(CONTINUOUS)  # the generated demo dataset is available here
    assert known_fraction(local) == 1.0 and local["total_episodes"] > 0 and local["obs_dim"] == 4
    remote = dataset_features("hopper-medium")  # no Minari data here: env table + catalog
    assert remote["family"] == "hopper" and remote["variant"] == "medium"
    assert remote["obs_dim"] == 11 and remote["action_dim"] == 3  # Hopper-v5, rebuilt
    assert math.isnan(remote["total_steps"])
    assert known_fraction(remote) == pytest.approx(8 / len(FEATURES))
    assert family("D4RL/antmaze/large-play-v1") == "antmaze" and variant("D4RL/antmaze/large-play-v1") == "large-play"


def test_leave_one_family_out_evaluation(scores):
    feats = features_table(sorted(scores["dataset"].unique()), use_minari=False)
    out = evaluate_recommenders(scores, np.random.default_rng(0), features=feats, reps=200,
                                n_estimators=25)
    assert out["n_datasets"] == 57 and out["n_families"] == feats["family"].nunique() >= 10
    assert set(out["models"]) == set(MODELS)
    for model in MODELS:
        for m in METRICS:
            s = out["models"][model][m]
            assert s["low"] <= s["mean"] <= s["high"]
    per = out["per_dataset"]
    assert len(per) == 57 * len(MODELS)
    # each family's datasets are predicted by models tuned without that family
    assert {t["family"] for t in out["tuned"]["random_forest"]} == set(feats["family"])
    # the global-mean baseline recommends one list for a whole held-out family
    again = evaluate_recommenders(scores, np.random.default_rng(0), features=feats, reps=200, n_estimators=25)
    assert again["models"] == out["models"]


def test_recommend_and_its_fallback(scores):
    rec = recommend(scores, "hopper-medium", n_estimators=50)
    assert rec.method == "ensemble" and len({a for a, _, _ in rec.top3}) == 3
    assert all(0 <= c <= 1 for _, _, c in rec.top3)
    assert [s for _, s, _ in rec.top3] == sorted((s for _, s, _ in rec.top3), reverse=True)
    feats = features_table(sorted(scores["dataset"].unique()), use_minari=False)
    blind = feats.copy()
    blind.loc[blind["dataset"] == "hopper-medium", ["obs_dim", "action_dim", "max_episode_steps"]] = np.nan
    rec = recommend(scores, "hopper-medium", features=blind)
    assert rec.method == "global_leaderboard" and "of the dataset's features are known" in rec.reason
    r = subprocess.run([EXE, "recommend", "--dataset", "hopper-medium", "--scores", str(REF), "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["method"] == "ensemble" and len(doc["top3"]) == 3
    r = subprocess.run([EXE, "recommend", "--dataset", "hoper-medium", "--scores", str(REF)],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "hopper-medium" in r.stderr

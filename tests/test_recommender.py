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


def _synthetic(winner_of, n_families=8, per_family=3, n_algos=6, seed=0):
    """A scores table and features where ``winner_of(family, i, rng)`` gives each dataset's
    ``(obs_dim, ranking)``; every other feature is noise or constant."""
    import pandas as pd

    from jumpstart_zoo.analysis.features import CATEGORICAL, NUMERIC

    rng = np.random.default_rng(seed)
    algos = [f"algo{k}" for k in range(n_algos)]
    scores, feats = [], []
    for f in range(n_families):
        for i in range(per_family):
            name = f"fam{f}-ds{i}"
            obs_dim, ranking = winner_of(f, i, rng)
            base = np.linspace(0.9, 0.0, n_algos)
            for rank, a in enumerate(ranking):
                scores.append({"dataset": name, "algorithm": algos[a],
                               "score": base[rank] + rng.normal(0, 0.01)})
            row = {"dataset": name, "family": f"fam{f}",
                   **{c: "x" for c in CATEGORICAL}, **{c: rng.normal() for c in NUMERIC}}
            row["obs_dim"] = float(obs_dim)
            feats.append(row)
    return pd.DataFrame(scores), pd.DataFrame(feats)


def _check_folds(out, feats):
    fam_of = dict(zip(feats["dataset"], feats["family"], strict=True))
    folds = out["folds"]
    assert [f["held_out_family"] for f in folds] == sorted(set(fam_of.values()))
    tested = []
    for fold in folds:
        held = fold["held_out_family"]
        assert fold["test_datasets"] == sorted(d for d, f in fam_of.items() if f == held)
        assert not {fam_of[d] for d in fold["train_datasets"]} & {held}
        assert set(fold["train_datasets"]) | set(fold["test_datasets"]) == set(fam_of)
        tested += fold["test_datasets"]
    assert sorted(tested) == sorted(fam_of)  # every dataset scored exactly once per model
    for row in out["per_dataset"]:
        assert row["family"] == fam_of[row["dataset"]]
    for model in ("random_forest", "extra_trees"):
        assert [t["family"] for t in out["tuned"][model]] == [f["held_out_family"] for f in folds]


def test_folds_hold_out_each_family_and_features_beat_the_global_baseline():
    # obs_dim decides the ranking: small -> algo0 > algo1 > ..., large -> the reverse. Each
    # family mixes both kinds, so the global mean (all algorithms ~0.45) cannot tell them apart.
    def by_obs_dim(f, i, rng):
        small = (f + i) % 2 == 0
        order = list(range(6)) if small else list(reversed(range(6)))
        return (rng.integers(2, 10) if small else rng.integers(100, 300)), order

    scores, feats = _synthetic(by_obs_dim)
    out = evaluate_recommenders(scores, np.random.default_rng(0), features=feats, reps=100,
                                n_estimators=10)
    assert out["n_datasets"] == 24 and out["n_families"] == 8
    _check_folds(out, feats)
    base = out["models"]["global_mean"]
    for model in ("random_forest", "extra_trees"):
        got = out["models"][model]
        assert got["winner_in_top3"]["mean"] == 1.0 > base["winner_in_top3"]["mean"]
        assert got["top3_overlap"]["mean"] == 1.0 > base["top3_overlap"]["mean"]
        assert got["regret"]["mean"] == 0.0 < base["regret"]["mean"]
        assert got["ndcg3"]["mean"] > base["ndcg3"]["mean"]


def test_a_family_cannot_be_recognized_from_its_own_datasets():
    # Each family has its own random ranking and its own obs_dim: only a model that saw the
    # held-out family could rank its datasets well; leave-one-family-out must not.
    perms = {f: list(np.random.default_rng(100 + f).permutation(6)) for f in range(8)}
    scores, feats = _synthetic(lambda f, i, rng: (10 * (f + 1), perms[f]))
    out = evaluate_recommenders(scores, np.random.default_rng(0), features=feats, reps=100,
                                n_estimators=10)
    _check_folds(out, feats)
    for model in ("random_forest", "extra_trees"):
        assert out["models"][model]["top3_overlap"]["mean"] < 0.9  # memorized would be 1.0

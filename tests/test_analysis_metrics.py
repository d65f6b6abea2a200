"""The study's metrics, checked against the paper's own collection-level aggregates."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jumpstart_zoo.analysis.metrics import (
    iqm,
    kendall_tau,
    optimality_gap,
    performance_profile,
    stratified_bootstrap_ci,
)

REF = Path(__file__).resolve().parents[1] / "manifests" / "reference"


def test_collection_iqm_and_optimality_gap_match_the_paper():
    scores = pd.read_csv(REF / "paper_continuous_scores.csv")
    agg = pd.read_csv(REF / "paper_continuous_aggregates.csv")
    checked = 0
    for row in agg.itertuples(index=False):
        x = scores[(scores.collection == row.collection) & (scores.algorithm == row.algorithm)].score.to_numpy()
        assert x.size > 0
        value = iqm(x) if row.dataset == "IQM" else optimality_gap(x)
        assert value == pytest.approx(row.score, abs=1e-3), (row.collection, row.algorithm, row.dataset)
        checked += 1
    assert checked == len(agg) == 100


def test_bootstrap_is_seeded_and_brackets_the_point():
    x = np.random.default_rng(1).beta(2, 3, size=20)
    a = stratified_bootstrap_ci(x, iqm, np.random.default_rng(7), reps=500)
    b = stratified_bootstrap_ci(x, iqm, np.random.default_rng(7), reps=500)
    c = stratified_bootstrap_ci(x, iqm, np.random.default_rng(8), reps=500)
    assert a == b and a != c
    assert a[1] <= a[0] <= a[2]
    runs = np.random.default_rng(2).normal(0.5, 0.1, size=(5, 8))
    p, lo, hi = stratified_bootstrap_ci(runs, optimality_gap, np.random.default_rng(0), reps=300)
    assert lo <= p <= hi


def test_kendall_tau_counts_ties_as_zero():
    assert kendall_tau({"a": 3, "b": 2, "c": 1}, {"a": 3, "b": 2, "c": 1}) == 1.0
    assert kendall_tau({"a": 3, "b": 2, "c": 1}, {"a": 1, "b": 2, "c": 3}) == -1.0
    # one tie in the second board: pairs (a,b) concordant, (a,c) concordant, (b,c) tied → 2/3
    assert kendall_tau({"a": 3, "b": 2, "c": 1}, {"a": 3, "b": 1, "c": 1}) == pytest.approx(2 / 3)
    with pytest.raises(ValueError):
        kendall_tau({"a": 1}, {"a": 2})


def test_bad_scores_and_profiles():
    with pytest.raises(ValueError, match="NaN"):
        iqm(np.array([0.1, np.nan]))
    with pytest.raises(ValueError, match="no scores"):
        optimality_gap(np.array([]))
    assert performance_profile(np.array([0.1, 0.5, 0.9]), np.array([0.0, 0.5, 1.0])).tolist() == [1.0, 1 / 3, 0.0]


def test_scores_file_validation_names_rows_and_columns(tmp_path):
    from jumpstart_zoo.analysis.scores import ScoresError, read_scores

    df = read_scores(REF / "paper_continuous_scores.csv")
    assert set(df.algorithm) == {"bc", "bcp", "bcq", "cql", "dt", "iql", "rebrac", "act", "vqbet", "diffusion"}
    assert set(df.expert_source) <= {"human", "cloned", "RL", "RL+planner", "scripted"}
    cases = {
        "dataset,algorithm\nhopper-expert,IQL\n": "missing column",
        "dataset,algorithm,score\nhoper-expert,IQL,0.5\n": "row 2: unknown dataset 'hoper-expert'",
        "dataset,algorithm,score\nhopper-expert,IQLL,0.5\n": "unknown algorithm 'IQLL'",
        "dataset,algorithm,score\nhopper-expert,IQL,high\n": "row 2: score 'high' is not a number",
        "dataset,algorithm,score\nhopper-expert,IQL,0.5\nhopper-expert,iql,0.6\n": "duplicate rows",
        "dataset,algorithm,score\nhopper-expert,IQL,nan\n": "not finite",
    }
    for text, message in cases.items():
        path = tmp_path / "s.csv"
        path.write_text(text)
        with pytest.raises(ScoresError, match=message):
            read_scores(path)


def test_leaderboard_by_collection_reproduces_the_paper_and_is_seeded():
    from jumpstart_zoo.analysis.leaderboard import LEADERBOARD_COLUMNS, leaderboard
    from jumpstart_zoo.analysis.scores import read_scores

    df = read_scores(REF / "paper_continuous_scores.csv")
    board = leaderboard(df, np.random.default_rng(0), by="collection", reps=200)
    assert list(board.columns) == LEADERBOARD_COLUMNS and len(board) == 50
    agg = pd.read_csv(REF / "paper_continuous_aggregates.csv")
    names = {"BC": "bc", "BCP": "bcp", "BCQ": "bcq", "CQL": "cql", "DT": "dt", "IQL": "iql",
             "ReBRAC": "rebrac", "ACT": "act", "VQ-BeT": "vqbet", "Diffusion": "diffusion"}
    for r in agg.itertuples(index=False):
        got = board[(board.group == r.collection) & (board.algorithm == names[r.algorithm])].iloc[0]
        assert got["iqm" if r.dataset == "IQM" else "optimality_gap"] == pytest.approx(r.score, abs=1e-3)
    assert (board.iqm_low <= board.iqm).all() and (board.iqm <= board.iqm_high).all()
    again = leaderboard(df, np.random.default_rng(0), by="collection", reps=200)
    pd.testing.assert_frame_equal(board, again)
    overall = leaderboard(df, np.random.default_rng(0), by=None, reps=100)
    assert set(overall.group) == {"all"} and overall.iloc[0]["algorithm"] == "act"  # the study's best


def test_dataset_score_is_the_mean_of_the_top_quarter_of_trials():
    from jumpstart_zoo.analysis.scores import ScoresError, dataset_scores

    trials = pd.DataFrame({
        "algorithm": ["iql"] * 8 + ["bc"] * 3,
        "dataset": ["hopper-expert"] * 8 + ["hopper-expert"] * 3,
        "normalized_score": [0.1, 0.9, 0.5, 0.3, 0.8, None, 0.2, 0.4, 0.6, 0.1, 0.2],
    })
    out = dataset_scores(trials).set_index("algorithm")
    assert out.loc["iql", "score"] == pytest.approx((0.9 + 0.8) / 2)  # top 25% of 7 scored → 2
    assert out.loc["bc", "score"] == pytest.approx(0.6) and out.loc["iql", "n_trials"] == 7
    assert out.loc["iql", "collection"] == "MuJoCo"
    with pytest.raises(ScoresError, match="no evaluated trials"):
        dataset_scores(trials.assign(normalized_score=None))


def test_batched_bootstrap_equals_one_draw_per_replicate():
    """The vectorized bootstrap draws the same indices as a per-replicate loop: same interval."""
    from jumpstart_zoo.analysis import metrics as m

    def loop(x, metric, rng, reps):
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        runs, tasks = x.shape
        stats = []
        for _ in range(reps):
            if runs == 1:
                stats.append(metric(x[0, rng.integers(0, tasks, size=tasks)]))
            else:
                idx = rng.integers(0, runs, size=(runs, tasks))
                stats.append(metric(np.take_along_axis(x, idx, axis=0)))
        return (metric(x), *np.quantile(stats, [0.025, 0.975]))

    data = (np.random.default_rng(1).normal(size=37), np.random.default_rng(2).normal(size=(5, 23)))
    for metric in (m.iqm, m.optimality_gap, m.mean, m.median, lambda v: float(np.max(v))):
        for x in data:
            want = loop(x, metric, np.random.default_rng(7), 300)
            got = m.stratified_bootstrap_ci(x, metric, np.random.default_rng(7), reps=300)
            assert np.allclose(got, want, rtol=0, atol=1e-12)

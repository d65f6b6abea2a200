"""Subset sensitivity on the paper's 57 continuous-control datasets."""

from pathlib import Path

import numpy as np
import pytest

from jumpstart_zoo.analysis.scores import ScoresError, read_scores
from jumpstart_zoo.analysis.subsets import best_subset_for, subset_sensitivity

REF = Path(__file__).resolve().parents[1] / "manifests" / "reference" / "paper_continuous_scores.csv"


@pytest.fixture(scope="module")
def scores():
    return read_scores(REF)


def test_subset_sensitivity_shape_and_trends(scores):
    out = subset_sensitivity(scores, [10, 25], samples=300, rng=np.random.default_rng(0))
    assert out["full_winner"] == "act" and out["n_datasets"] == 57
    small, large = out["sizes"]
    assert set(small) == {"n", "mean_tau_iqm", "std_tau_iqm", "tau_iqm_low", "tau_iqm_high",
                          "mean_tau_og", "std_tau_og", "tau_og_low", "tau_og_high",
                          "conflicting_winner_rate", "p_different_winner_iqm", "p_different_winner_og"}
    assert small["tau_iqm_low"] <= small["mean_tau_iqm"] <= small["tau_iqm_high"]
    # and two random subsets pick different winners less often as they grow
    assert small["p_different_winner_iqm"] >= large["p_different_winner_iqm"]
    assert -1 <= small["mean_tau_iqm"] <= 1 and 0 <= small["conflicting_winner_rate"] <= 1
    # bigger subsets agree more with the full suite, and crown another winner less often
    assert large["mean_tau_iqm"] > small["mean_tau_iqm"] and large["std_tau_iqm"] < small["std_tau_iqm"]
    assert large["conflicting_winner_rate"] <= small["conflicting_winner_rate"]
    again = subset_sensitivity(scores, [10, 25], samples=300, rng=np.random.default_rng(0))
    assert again == out


def test_a_subset_can_crown_another_algorithm(scores):
    found = best_subset_for(scores, "iql", 10, np.random.default_rng(0), restarts=5, steps=150)
    assert found["first_under_both"] and len(found["datasets"]) == 10
    sub = scores[scores.dataset.isin(found["datasets"])]
    from scipy.stats import trim_mean

    iqms = sub.groupby("algorithm").score.apply(lambda s: trim_mean(s, 0.25))
    assert iqms.idxmax() == "iql"


def test_bad_sizes_and_algorithms(scores):
    with pytest.raises(ScoresError, match="subset size 60"):
        subset_sensitivity(scores, [60], samples=10, rng=np.random.default_rng(0))
    with pytest.raises(ScoresError, match="unknown algorithm 'sac'"):
        best_subset_for(scores, "sac", 10, np.random.default_rng(0))
    partial = scores[~((scores.dataset == "hopper-expert") & (scores.algorithm == "iql"))]
    with pytest.raises(ScoresError, match="'iql' has no score on dataset 'hopper-expert'"):
        subset_sensitivity(partial, [10], samples=10, rng=np.random.default_rng(0))


def test_analyze_cli(tmp_path):
    import json
    import subprocess
    import sys

    exe = str(Path(sys.executable).with_name("jumpstart-zoo"))
    r = subprocess.run([exe, "analyze", "leaderboard", "--scores", str(REF), "--format", "csv",
                        "--reps", "100"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    header = r.stdout.splitlines()[0].split(",")
    assert header == ["group", "algorithm", "n_datasets", "iqm", "iqm_low", "iqm_high",
                      "optimality_gap", "og_low", "og_high"]
    png = tmp_path / "board.png"
    r = subprocess.run([exe, "analyze", "leaderboard", "--scores", str(REF), "--by", "expert_source",
                        "--format", "md", "--reps", "50", "--plot", str(png)], capture_output=True, text=True)
    assert r.returncode == 0 and "**" in r.stdout and "RL+planner" in r.stdout, r.stderr[-2000:]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    r = subprocess.run([exe, "analyze", "subsets", "--scores", str(REF), "--sizes", "10,20",
                        "--samples", "100", "--seed", "0"], capture_output=True, text=True)
    out = json.loads(r.stdout)
    assert out["full_winner"] == "act" and [s["n"] for s in out["sizes"]] == [10, 20]
    bad = tmp_path / "bad.csv"
    bad.write_text("dataset,algorithm,score\nhopper-expert,IQL,x\n")
    r = subprocess.run([exe, "analyze", "leaderboard", "--scores", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2 and "row 2" in r.stderr


def test_scores_paper_is_the_shipped_table(tmp_path, monkeypatch, scores):
    import subprocess
    import sys

    import pandas as pd

    from jumpstart_zoo.analysis.scores import PAPER, paper_scores_path

    assert PAPER == "paper" and paper_scores_path() == REF
    paper = read_scores("paper")
    pd.testing.assert_frame_equal(paper, scores)
    assert len(paper) == 570 and paper.dataset.nunique() == 57 and paper.algorithm.nunique() == 10
    # only the plain string is the shorthand: a file named `paper` is still read as a file
    monkeypatch.chdir(tmp_path)
    (tmp_path / "paper").write_text("dataset,algorithm,score\nhopper-expert,IQL,0.5\n")
    assert len(read_scores(Path("paper"))) == 1 and len(read_scores("./paper")) == 1
    assert len(read_scores("paper")) == 570

    exe = str(Path(sys.executable).with_name("jumpstart-zoo"))

    def run(*args):
        r = subprocess.run([exe, *args], capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-2000:]
        return r.stdout

    by_name = run("analyze", "leaderboard", "--scores", "paper", "--format", "csv", "--reps", "50")
    assert by_name == run("analyze", "leaderboard", "--scores", str(REF), "--format", "csv", "--reps", "50")
    assert len(by_name.splitlines()) == 1 + 5 * 10  # header + 5 collections x 10 algorithms
    local = run("analyze", "leaderboard", "--scores", "./paper", "--format", "csv", "--by", "none",
                "--reps", "10").splitlines()
    assert len(local) == 2 and local[1].startswith("all,iql,1,")
    rec = run("recommend", "--dataset", "hopper-medium", "--scores", "paper", "--json")
    assert '"method": "ensemble"' in rec

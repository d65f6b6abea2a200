"""Transfer of rankings across groups of datasets, against a size-matched random baseline."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jumpstart_zoo.analysis.scores import ScoresError, read_scores, validate_scores
from jumpstart_zoo.analysis.transfer import group_transfer

REF = Path(__file__).resolve().parents[1] / "manifests" / "reference" / "paper_continuous_scores.csv"


def test_transfer_on_the_paper_scores_by_expert_source():
    scores = read_scores(REF)
    out = group_transfer(scores, "expert_source", np.random.default_rng(0), reps=200)
    names = [g["group"] for g in out["groups"]]
    assert names == sorted(scores["expert_source"].unique())
    assert sum(g["n_datasets"] for g in out["groups"]) == 57
    for key in ("tau_iqm", "tau_og"):
        m = np.array(out[key])
        assert m.shape == (len(names), len(names)) and np.allclose(m, m.T)
        assert np.allclose(np.diag(m), 1.0) and (np.abs(m) <= 1).all()
    off = np.array(out["tau_iqm"])[~np.eye(len(names), dtype=bool)].mean()
    assert out["mean_offdiag_tau_iqm"] == pytest.approx(off)
    base = out["random_baseline"]
    assert base["reps"] == 200 and base["std_tau_iqm"] > 0
    # each group's leaderboard is its own IQM ranking
    first = out["groups"][0]
    sub = scores[scores["expert_source"] == first["group"]]
    from scipy.stats import trim_mean

    iqm = sub.groupby("algorithm")["score"].apply(lambda s: trim_mean(s, 0.25))
    assert first["leaderboard"][0]["algorithm"] == iqm.idxmax()
    assert group_transfer(scores, "expert_source", np.random.default_rng(0), reps=200) == out


def _synthetic(orders):
    """Datasets in groups; within group g algorithms are ranked by orders[g]."""
    rows = []
    names = ["hopper-medium", "hopper-expert", "walker2d-medium", "walker2d-expert", "pen-human",
             "pen-expert"]
    for k, ds in enumerate(names):
        group = k // 2
        for rank, algo in enumerate(orders[group]):
            rows.append({"dataset": ds, "algorithm": algo, "score": 1.0 - 0.2 * rank - 0.01 * k,
                         "collection": f"g{group}"})
    return validate_scores(pd.DataFrame(rows))


def test_identical_rankings_transfer_perfectly_and_reversed_ones_do_not():
    same = _synthetic([["iql", "cql", "bc"]] * 3)
    out = group_transfer(same, "collection", np.random.default_rng(1), reps=50)
    assert out["mean_offdiag_tau_iqm"] == 1.0 and out["mean_offdiag_tau_og"] == 1.0
    # shuffling datasets between groups cannot break a ranking every dataset shares
    assert out["random_baseline"]["mean_tau_iqm"] == 1.0
    flipped = _synthetic([["iql", "cql", "bc"], ["iql", "cql", "bc"], ["bc", "cql", "iql"]])
    out = group_transfer(flipped, "collection", np.random.default_rng(1), reps=50)
    m = np.array(out["tau_iqm"])
    assert m[0, 1] == 1.0 and m[0, 2] == -1.0 and m[1, 2] == -1.0
    assert out["mean_offdiag_tau_iqm"] == pytest.approx(-1 / 3)
    assert out["random_baseline"]["mean_tau_iqm"] > out["mean_offdiag_tau_iqm"]


def test_transfer_bad_input():
    scores = read_scores(REF)
    with pytest.raises(ScoresError, match="cannot group by 'nope'"):
        group_transfer(scores, "nope", np.random.default_rng(0))
    one = _synthetic([["iql", "cql", "bc"]] * 3).assign(collection="same")
    with pytest.raises(ScoresError, match="at least 2 groups"):
        group_transfer(one, "collection", np.random.default_rng(0))


def test_transfer_and_subsets_cli_with_plots(tmp_path):
    import json
    import subprocess
    import sys

    exe = str(Path(sys.executable).with_name("jumpstart-zoo"))
    r = subprocess.run([exe, "analyze", "transfer", "--scores", str(REF), "--groups", "expert_source",
                        "--reps", "20", "--format", "json", "--plot", str(tmp_path / "t.png")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"by", "groups", "tau_iqm", "tau_og", "mean_offdiag_tau_iqm", "mean_offdiag_tau_og",
                        "random_baseline"}
    assert (tmp_path / "t.png").stat().st_size > 1000
    r = subprocess.run([exe, "analyze", "subsets", "--scores", str(REF), "--sizes", "10,20", "--samples", "50",
                        "--plot", str(tmp_path / "s.png")], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "s.png").stat().st_size > 1000
    r = subprocess.run([exe, "analyze", "transfer", "--scores", str(REF), "--groups", "colour"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "invalid --groups 'colour'" in r.stderr

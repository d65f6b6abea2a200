"""The study's figures (profiles, subset τ, conflicting winners, sensitivity bars) as PNG + SVG,
their output paths, and the progress that long analysis commands report."""

import io
import json
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from jumpstart_zoo.analysis import figures
from jumpstart_zoo.analysis.figures import (
    figure_paths,
    plot_profiles,
    plot_sensitivity_bars,
    plot_subset_tau,
    plot_winner_disagreement,
)
from jumpstart_zoo.analysis.leaderboard import performance_profiles
from jumpstart_zoo.analysis.metrics import kendall_tau
from jumpstart_zoo.analysis.scores import read_scores, select_algorithms
from jumpstart_zoo.analysis.sensitivity import encode, hyperparameter_sensitivity
from jumpstart_zoo.analysis.subsets import (
    _tau_rows,
    subset_draws,
    summarize_draws,
    winner_disagreement,
)
from jumpstart_zoo.errors import InvalidOutputPath, UnknownAlgorithm

REF = Path(__file__).resolve().parents[1] / "manifests" / "reference" / "paper_continuous_scores.csv"
EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))
ALGOS = ["act", "bc", "bcp", "bcq", "cql", "diffusion", "dt", "iql", "rebrac", "vqbet"]
SVG = "{http://www.w3.org/2000/svg}"


@pytest.fixture(scope="module")
def paper():
    return read_scores(REF)


def _not_blank(png: Path, min_colors: int = 200, min_ink: float = 0.04) -> None:
    """The PNG has many colors (lines, bands, antialiased text) and enough non-white pixels."""
    img = np.asarray(Image.open(png).convert("RGB"))
    assert img.shape[0] > 300 and img.shape[1] > 400
    colors = np.unique(img.reshape(-1, 3), axis=0)
    ink = (img < 245).any(axis=2).mean()
    assert len(colors) >= min_colors and ink >= min_ink, (png, len(colors), ink)


def _svg(path: Path) -> tuple[dict[str, int], set[str]]:
    """Counts of element ids by prefix (``profile-iql`` → ``profile``) and every text in it."""
    root = ET.parse(path).getroot()
    ids: dict[str, int] = {}
    for el in root.iter():
        gid = el.get("id", "")
        m = re.match(r"(profile|band|tau|winners|bar)-", gid)
        if m:
            ids[gid] = ids.get(gid, 0) + 1
    texts = {"".join(t.itertext()).strip() for t in root.iter(f"{SVG}text")}
    return ids, texts


def _pair(tmp_path, name):
    png, svg = tmp_path / f"{name}.png", tmp_path / f"{name}.svg"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and svg.read_text().lstrip().startswith("<?xml")
    return png, svg


def test_performance_profiles_from_the_paper_table(paper, tmp_path):
    out = performance_profiles(paper, np.random.default_rng(0), reps=300)
    assert sorted(out["algorithms"]) == ALGOS and out["taus"][0] == 0.0 and out["taus"][-1] == 2.5
    taus = np.asarray(out["taus"])
    for algo, a in out["algorithms"].items():
        x = paper[paper.algorithm == algo].score.to_numpy()
        assert a["n_datasets"] == 57
        assert np.allclose(a["profile"], [(x > t).mean() for t in taus])  # the definition
        assert np.all(np.diff(a["profile"]) <= 0)  # a survival curve
        assert np.all(np.asarray(a["low"]) <= np.asarray(a["profile"]) + 1e-12)
        assert np.all(np.asarray(a["profile"]) <= np.asarray(a["high"]) + 1e-12)
    assert out == performance_profiles(paper, np.random.default_rng(0), reps=300)  # seeded
    png, svg = plot_profiles(out, tmp_path / "profiles")
    assert (png, svg) == _pair(tmp_path, "profiles")
    _not_blank(png)
    ids, texts = _svg(svg)
    assert {i for i in ids if i.startswith("profile-")} == {f"profile-{a}" for a in ALGOS}
    assert {i for i in ids if i.startswith("band-")} == {f"band-{a}" for a in ALGOS}
    assert {f"{a} (57)" for a in ALGOS} <= texts  # legend labels stay text
    first = svg.read_bytes()
    plot_profiles(out, tmp_path / "profiles.svg")  # either suffix: the same pair, same bytes
    assert svg.read_bytes() == first


def test_subset_tau_and_conflicting_winner_figures(paper, tmp_path):
    draws = subset_draws(paper, [5, 10, 20], 200, np.random.default_rng(0))
    # the vectorized τ is the study's Kendall τ (ties 0) subset by subset
    rows = np.round(np.random.default_rng(1).random((30, 10)), 1)  # many ties
    ref = np.arange(10.0)
    assert np.allclose(_tau_rows(ref, rows), [kendall_tau(dict(zip(ALGOS, ref, strict=True)),
                                                          dict(zip(ALGOS, r, strict=True))) for r in rows])
    summary = summarize_draws(draws)
    five, ten, twenty = summary["sizes"]
    assert five["tau_iqm_low"] < five["mean_tau_iqm"] < five["tau_iqm_high"] <= 1
    assert twenty["mean_tau_iqm"] > five["mean_tau_iqm"]
    png, svg = plot_subset_tau(summary, tmp_path / "tau.png")
    _pair(tmp_path, "tau")
    _not_blank(png, min_colors=100)
    ids, texts = _svg(svg)
    assert {"tau-iqm", "tau-og", "tau-iqm-band", "tau-og-band"} <= set(ids)
    assert {"5", "10", "20"} <= texts and "datasets in the subset (n)" in texts

    rows = winner_disagreement(draws, reps=300, seed=0)
    assert [r["n"] for r in rows] == [5, 10, 20]
    for r, k in zip(rows, range(3), strict=True):
        w = draws.winner_iqm[k]  # brute force over all pairs of distinct subsets
        same = sum(int(w[i] == w[j] and w[i] >= 0) for i in range(w.size) for j in range(w.size) if i != j)
        assert r["p_iqm"] == pytest.approx(1 - same / (w.size * (w.size - 1)))
        assert 0 <= r["p_iqm_low"] <= r["p_iqm"] <= r["p_iqm_high"] <= 1
    assert rows[2]["p_iqm"] < rows[0]["p_iqm"]  # larger subsets agree on their winner more often
    assert rows == winner_disagreement(draws, reps=300, seed=0)
    png, svg = plot_winner_disagreement(rows, tmp_path / "winners", n_datasets=57, samples=200)
    _not_blank(png, min_colors=100)
    ids, texts = _svg(svg)
    assert {"winners-iqm", "winners-og", "winners-iqm-band", "winners-og-band"} <= set(ids)
    assert "IQM winner" in texts and "optimality-gap winner" in texts


def _sweeps(algos=("iql", "cql"), n=15):
    """Sweeps whose score is driven by one parameter per algorithm (the paper has no trials)."""
    from jumpstart_zoo import search_spaces

    rng = np.random.default_rng(0)
    rows = []
    for algo in algos:
        space = search_spaces.params(algo, "continuous")
        driver = space[0]["name"]  # log/rank-encoded, so Spearman ρ is ~1 for it
        for ds in ("hopper-medium", "walker2d-medium", "halfcheetah-medium"):
            for _ in range(n):
                hp = {p["name"]: (p["choices"][rng.integers(len(p["choices"]))]
                                  if p["dist"] == "categorical" else
                                  float(np.exp(rng.uniform(np.log(p["low"]), np.log(p["high"]))))
                                  if p["dist"] == "loguniform" else
                                  int(rng.integers(int(p["low"]), int(p["high"]) + 1))
                                  if p["dist"] == "int" else float(rng.uniform(p["low"], p["high"])))
                      for p in space}
                score = encode(space[0], hp[driver])
                rows.append({"algorithm": algo, "dataset": ds, "normalized_score":
                             score + rng.normal(0, 0.01), "hyperparameters": json.dumps(hp)})
    return pd.DataFrame(rows)


def test_sensitivity_bars(tmp_path):
    result = hyperparameter_sensitivity(_sweeps(), min_trials=5)
    png, svg = plot_sensitivity_bars(result, tmp_path / "bars")
    _not_blank(png, min_colors=60, min_ink=0.03)
    ids, texts = _svg(svg)
    for algo in ("iql", "cql"):
        params = {r["param"] for r in result["summary"][algo]}
        assert {i for i in ids if i.startswith(f"bar-{algo}-")} == {f"bar-{algo}-{p}" for p in params}
        assert params <= texts
    with pytest.raises(UnknownAlgorithm, match=r"'bcq'.*'cql', 'iql'"):
        plot_sensitivity_bars(result, tmp_path / "x", algorithms=["bcq"])
    assert not list(tmp_path.glob("x*"))


def test_bad_figure_paths_and_filters_name_the_value(paper, tmp_path):
    cases = {"fig.pdf": "unknown suffix '.pdf'", "fig.PNG.v2": "unknown suffix '.v2'",
             "": "not a file name", str(tmp_path) + "/": "not a file name"}
    for value, message in cases.items():
        with pytest.raises(InvalidOutputPath, match=re.escape(message)) as err:
            figure_paths(value)
        assert "OUT.png" in str(err.value) and err.value.path == value
    (tmp_path / "dir.png").mkdir()
    with pytest.raises(InvalidOutputPath, match="is a folder"):
        figure_paths(tmp_path / "dir")
    (tmp_path / "file").write_text("x")
    with pytest.raises(InvalidOutputPath, match="is not a folder"):
        figure_paths(tmp_path / "file" / "sub" / "fig")
    assert figure_paths(tmp_path / "a" / "fig.SVG") == (tmp_path / "a" / "fig.png", tmp_path / "a" / "fig.svg")
    with pytest.raises(UnknownAlgorithm, match=r"unknown algorithm 'iqll'; did you mean 'iql'"):
        select_algorithms(paper, ["act", "iqll"])
    with pytest.raises(UnknownAlgorithm, match="no scores in this table for algorithm 'cql'"):
        select_algorithms(select_algorithms(paper, ["iql", "act"]), ["cql"])
    assert sorted(select_algorithms(paper, ["IQL", "VQ-BeT"]).algorithm.unique()) == ["iql", "vqbet"]


def test_a_failed_write_leaves_nothing_behind(tmp_path, monkeypatch):
    plt = figures.pyplot()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    real = type(fig).savefig

    def svg_fails(self, fh, format=None, **kw):  # the PNG renders, then the disk is full
        if format == "svg":
            raise OSError(28, "No space left on device")
        return real(self, fh, format=format, **kw)

    monkeypatch.setattr(type(fig), "savefig", svg_fails)
    target = tmp_path / "new" / "deeper" / "fig"
    with pytest.raises(InvalidOutputPath, match="No space left on device"):
        figures.save_figure(fig, target)
    assert list(tmp_path.iterdir()) == []  # no file, no temp file, no folder it created


def test_progress_on_a_terminal_and_off_it():
    from rich.console import Console

    from jumpstart_zoo.cli.progress import progress

    tty = Console(file=io.StringIO(), force_terminal=True, width=80)
    with progress("analyze subsets", console=tty) as report:
        for k in range(1, 6):
            report(k, 5)
    assert "analyze subsets" in tty.file.getvalue()
    plain = Console(file=io.StringIO(), force_terminal=False, width=200)
    with progress("analyze subsets", console=plain, min_interval=0) as report:
        for k in range(1, 101):
            report(k, 100)
    lines = plain.file.getvalue().splitlines()
    assert lines[0] == "analyze subsets: started" and lines[1].startswith("analyze subsets: 1/100 (1%)")
    assert len(lines) == 12  # started, the first step, then each further tenth
    assert lines[-1].startswith("analyze subsets: 100/100 (100%)")


def test_library_progress_callbacks(paper):
    from jumpstart_zoo.analysis.features import features_table
    from jumpstart_zoo.analysis.recommender import MODELS, evaluate_recommenders

    calls = []
    subset_draws(paper, [5, 10], 100, np.random.default_rng(0), progress=lambda d, t: calls.append((d, t)))
    assert calls[-1] == (200, 200) and [d for d, _ in calls] == sorted(d for d, _ in calls)
    small = paper[paper.dataset.str.match(r"^(ant|hopper|walker2d|pen)-")]
    feats = features_table(sorted(small.dataset.unique()), use_minari=False)
    calls = []
    evaluate_recommenders(small, np.random.default_rng(0), features=feats, reps=20, n_estimators=5,
                          progress=lambda d, t: calls.append((d, t)))
    assert calls == [(k, 4 + len(MODELS)) for k in range(1, 4 + len(MODELS) + 1)]


def test_figure_and_progress_cli(paper, tmp_path):
    def run(*args):
        return subprocess.run([EXE, *args], capture_output=True, text=True, cwd=tmp_path)

    r = run("analyze", "profiles", "--scores", "paper", "--reps", "100", "--algorithms", "iql,act,cql",
            "--plot", "figs/profiles")
    assert r.returncode == 0, r.stderr
    assert sorted(json.loads(r.stdout)["algorithms"]) == ["act", "cql", "iql"]
    assert "analyze profiles: started" in r.stderr and "(100%)" in r.stderr
    _, svg = _pair(tmp_path / "figs", "profiles")
    assert {i for i in _svg(svg)[0] if i.startswith("profile-")} == {"profile-act", "profile-cql", "profile-iql"}
    r = run("analyze", "subsets", "--scores", "paper", "--sizes", "5,10", "--samples", "60",
            "--plot", "tau.svg", "--winners-plot", "winners")
    assert r.returncode == 0, r.stderr
    assert "analyze subsets: 120/120 (100%)" in r.stderr
    for name in ("tau", "winners"):
        _not_blank(_pair(tmp_path, name)[0], min_colors=100)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    bad = {("analyze", "profiles", "--scores", "paper", "--plot", "p.pdf"): "unknown suffix '.pdf'",
           ("analyze", "subsets", "--scores", "paper", "--algorithms", "iql,dqn", "--samples", "10",
            "--plot", "t"): "unknown algorithm 'dqn'",
           ("analyze", "leaderboard", "--scores", "paper", "--plot", "tau.svg/x"): "is not a folder"}
    for args, message in bad.items():
        r = run(*args)
        assert r.returncode == 2 and message in r.stderr, (args, r.stderr)
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing partial written
    small = tmp_path / "small.csv"
    paper[paper.dataset.str.match(r"^(ant|hopper|walker2d)-")][["dataset", "algorithm", "score"]].to_csv(
        small, index=False)
    r = run("recommend", "--evaluate", "--scores", str(small), "--reps", "20")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["n_families"] == 3
    assert "recommend --evaluate: started" in r.stderr and "recommend --evaluate: 6/6 (100%)" in r.stderr

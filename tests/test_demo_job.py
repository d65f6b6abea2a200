"""The README's main job, end to end, at smoke scale (slow: ~40 short trials and 5 retrains).

``jumpstart-zoo demo --quick`` runs the same code as ``make demo`` with one 5-step trial per
sweep, except BC's sweeps on the correctness-bar datasets (pendulum, PointMaze, Freeway), which
keep their real budget so the bar is checked here too.
"""

import json
import subprocess
import sys
from pathlib import Path

import pytest

import jumpstart_zoo as jz
from jumpstart_zoo.demo import BAR_DATASETS, DISCRETE_BAR, demo_sweeps

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))
EV = str(Path(sys.executable).with_name("jumpstart-eval"))


def test_demo_sweep_plan_covers_the_study_algorithms():
    full = demo_sweeps()
    cont = {s.algorithm for s in full if s.protocol == "demo"}
    assert cont == {"bc", "bcp", "bcq", "cql", "dt", "iql", "rebrac", "act", "vqbet", "diffusion"}
    chunked = {(s.algorithm, s.dataset) for s in full if s.model == "small"}
    assert {a for a, _ in chunked} == {"act", "vqbet", "diffusion"} and len(chunked) == 6
    assert {s.algorithm for s in full if s.protocol == "demo-atari"} == {"bc", "bcp", "bcq", "cql", "dt"}
    assert len({s.dataset for s in full if s.protocol == "demo"}) == 4
    assert {s.dataset for s in full if s.protocol == "demo-atari"} == set(DISCRETE_BAR)
    # --quick keeps BC's real budget on every correctness-bar dataset, Freeway's included
    quick = {(s.algorithm, s.dataset): (s.trials, s.steps) for s in demo_sweeps(quick=True)}
    real = {(s.algorithm, s.dataset): (s.trials, s.steps) for s in full}
    for ds in BAR_DATASETS + DISCRETE_BAR:
        assert quick[("bc", ds)] == real[("bc", ds)] and real[("bc", ds)][0] == 2
    assert quick[("cql", DISCRETE_BAR[0])] == (1, 5)


def test_demo_trains_bc_bcp_dt_at_a_constant_rate_and_the_rest_under_the_studys_schedule():
    fixed = {(s.algorithm, s.dataset): s.fixed for s in demo_sweeps()}
    for (algorithm, _), f in fixed.items():
        if algorithm in ("bc", "bcp", "dt"):
            assert f["schedule"] == "constant"
        else:  # the study file's schedule (value-based: constant; chunked: warmup + cosine)
            assert "schedule" not in f


def _check_watchable(mp4, log):
    """The Makefile's video step: a browser-playable MP4 (H.264, yuv420p, frames of the
    episode) and a log with Foxglove's per-step channel and the same episode's frames."""
    import av
    from mcap.reader import make_reader

    with av.open(str(mp4)) as f:
        stream = f.streams.video[0]
        assert stream.codec_context.name == "h264" and stream.codec_context.pix_fmt == "yuv420p"
        frames = sum(1 for _ in f.decode(stream))
    assert frames > 100  # the episode runs 1000 steps at the demo's quality bar
    counts: dict[str, int] = {}
    with open(log, "rb") as f:
        for _, channel, _ in make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts["/camera"] == frames and counts["/episode/reward"] >= frames - 1


@pytest.mark.slow
def test_demo_builds_a_zoo_sweeps_retrains_and_audits(tmp_path, monkeypatch):
    home = tmp_path / "demo_home"
    monkeypatch.setenv("JUMPSTART_ZOO_HOME", str(home))
    r = subprocess.run([EXE, "demo", "--quick"], capture_output=True, text=True, timeout=1500)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    sweeps = demo_sweeps(quick=True)
    n_trials = sum(s.trials for s in sweeps)
    df = jz.list_policies(zoo=home / "zoo", top=None,
                          columns=["policy_id", "algorithm", "dataset", "trial", "seed", "normalized_score"])
    assert len(df) == n_trials + 5
    assert df["normalized_score"].notna().all()  # every trial was evaluated by the harness
    assert set(df[df["dataset"] == "demo-atari-freeway"]["algorithm"]) == {"bc", "bcp", "bcq", "cql", "dt"}
    assert {"act", "vqbet", "diffusion"} <= set(df["algorithm"])
    assert "correctness bar, demo-pointmaze-umaze" in r.stdout and "FAILS" not in r.stdout
    assert "correctness bar, demo-atari-freeway" in r.stdout
    assert "leaderboard" in r.stdout and "return 1000.0 in 1000 steps" in r.stdout
    # the Makefile's steps after the demo: baseline, evaluation with an MCAP log, audit with replay
    r = subprocess.run([EXE, "baseline", "bc/demo-invertedpendulum-expert", "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    base = json.loads(r.stdout)
    assert len(base["seed_policies"]) == 5 and len(base["seed_scores"]) == 5
    log = home / "audit" / "demo-bc-best.mcap"
    pid = "bc/demo-invertedpendulum-expert/best"  # --quick retrains p95 for 5 steps only
    videos = home / "zoo" / "videos" / pid
    r = subprocess.run([EV, "run", pid, "--episodes", "20", "--mcap", str(log), "--record", "--json",
                        "--video", str(videos), "--video-episodes", "1"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert json.loads(r.stdout)["normalized_score"] > 0.5
    _check_watchable(videos / "episode-0.mp4", log)
    r = subprocess.run([EV, "audit", str(log), "--replay"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "audit passed" in r.stdout, r.stderr[-3000:]
    r = subprocess.run([EXE, "analyze", "leaderboard", "--zoo", str(home / "zoo"), "--by", "action_space",
                        "--format", "json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    board = json.loads(r.stdout)
    assert {row["group"] for row in board} == {"continuous", "discrete"}
    # rerunning resumes the finished sweeps: nothing new is trained, the zoo keeps its size
    r2 = subprocess.run([EXE, "demo", "--quick"], capture_output=True, text=True, timeout=1500)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert len(jz.list_policies(zoo=home / "zoo", top=None)) == n_trials + 5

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
from jumpstart_zoo.demo import (
    BAR_DATASETS,
    DISCRETE_BAR,
    EXPECTED_TRIAL_S,
    P95,
    demo_sweeps,
    generation_order,
    start_order,
)

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))
EV = str(Path(sys.executable).with_name("jumpstart-eval"))


def test_demo_sweep_plan_covers_the_study_algorithms():
    full = demo_sweeps()
    cont = {s.algorithm for s in full if s.protocol == "demo"}
    assert cont == {"bc", "bcp", "bcq", "cql", "dt", "iql", "rebrac", "act", "vqbet", "diffusion"}
    chunked = {(s.algorithm, s.dataset) for s in full if s.model == "small"}
    assert {a for a, _ in chunked} == {"act", "vqbet", "diffusion"} and len(chunked) == 3
    assert {s.algorithm for s in full if s.protocol == "demo-atari"} == {"bc", "cql", "dt"}
    assert len({s.dataset for s in full if s.protocol == "demo"}) == 4
    # every algorithm on the pendulum expert data; BC and the offline-RL learners on every dataset
    by_dataset: dict[str, set[str]] = {}
    for s in full:
        by_dataset.setdefault(s.dataset, set()).add(s.algorithm)
    assert by_dataset[P95[1]] == cont
    assert all({"bc", "cql", "iql", "rebrac"} <= by_dataset[d] for d in by_dataset if d not in DISCRETE_BAR)
    assert {s.dataset for s in full if s.protocol == "demo-atari"} == set(DISCRETE_BAR)
    # --quick keeps BC's real budget on every correctness-bar dataset, Freeway's included
    quick = {(s.algorithm, s.dataset): (s.trials, s.steps) for s in demo_sweeps(quick=True)}
    real = {(s.algorithm, s.dataset): (s.trials, s.steps) for s in full}
    for ds in BAR_DATASETS + DISCRETE_BAR:
        assert quick[("bc", ds)] == real[("bc", ds)]
    # one trial a sweep, but the p95 pair's two (its retrain ranks them)
    assert {k: t for k, (t, _) in real.items() if t != 1} == {P95: 2}
    assert quick[("cql", DISCRETE_BAR[0])] == (1, 5)


def test_demo_starts_the_p95_sweep_first_then_the_longest():
    order = start_order(demo_sweeps())
    assert (order[0].algorithm, order[0].dataset) == P95
    costs = [EXPECTED_TRIAL_S.get((s.algorithm, s.protocol), 30.0) * s.trials for s in order[1:]]
    assert costs == sorted(costs, reverse=True) and order[1].algorithm == "diffusion"
    assert sorted(map(repr, order)) == sorted(map(repr, demo_sweeps()))
    # the datasets are generated in the pool, the p95 pair's first, each once
    datasets = generation_order(order)
    assert datasets[0] == P95[1] and sorted(datasets) == sorted({s.dataset for s in order})


def test_demo_trains_bc_bcp_dt_at_a_constant_rate_and_the_rest_under_the_studys_schedule(minari_dir):
    """What the optimizers did, not only the plan. Each run is trained as a demo sweep's trial
    trains it: the sweep's ``fixed`` settings and a configuration sampled from the study's space
    (:func:`~jumpstart_zoo.train.sweep.suggest`), through ``train_run`` (what every trial's
    ``train_and_export`` calls), a few steps on the tiny pendulum data. A torch step pre-hook
    reads the rate of every optimizer step from the optimizer's ``param_groups``."""
    import math

    import optuna
    from torch.optim.optimizer import register_optimizer_step_pre_hook

    from jumpstart_zoo.train.pipeline import train_run
    from jumpstart_zoo.train.sweep import suggest

    sweeps = {(s.algorithm, s.dataset): s for s in demo_sweeps()}
    for (algorithm, _), s in sweeps.items():  # the plan
        if algorithm in ("bc", "bcp", "dt"):
            assert s.fixed["schedule"] == "constant"
        else:  # the study file's schedule (value-based: constant; chunked: warmup + cosine)
            assert "schedule" not in s.fixed
    dataset = "demo-invertedpendulum-expert"

    def rates(algorithm: str, steps: int, drop_schedule: bool = False):
        fixed = dict(sweeps[(algorithm, dataset)].fixed)
        if drop_schedule:
            fixed.pop("schedule")
        trial = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0)).ask()
        params = suggest(trial, algorithm, "continuous")
        seen: dict[int, list[list[float]]] = {}
        hook = register_optimizer_step_pre_hook(
            lambda opt, args, kwargs: seen.setdefault(id(opt), []).append(
                [g["lr"] for g in opt.param_groups]))
        try:
            train_run(algorithm, dataset, n_steps=steps, seed=0, d3rlpy_kwargs=fixed,
                      hyperparameters=params, show_progress=False)
        finally:
            hook.remove()
        assert seen and all(len(v) == steps for v in seen.values()), seen
        return params["learning_rate"], list(seen.values())

    def warmup_cosine(n: int, warmup: int) -> list[float]:  # the textbook multipliers
        w = min(warmup, n - 1)
        return [(t + 1) / w if t < w else 0.5 * (1 + math.cos(math.pi * (t - w) / (n - w)))
                for t in range(n)]

    for algorithm, steps in (("bc", 6), ("bcp", 4), ("dt", 3)):  # DT: ~1 s a step on 2 cores
        base, [used] = rates(algorithm, steps)
        assert used == [[base]] * steps, (algorithm, used)  # constant: every step at the sampled rate
    # without the demo's override the same BC run warms up: the override is what made it constant
    base, [used] = rates("bc", 6, drop_schedule=True)
    assert [r[0] / base for r in used] == pytest.approx(warmup_cosine(6, 1000), rel=1e-9)
    # a chunked sweep keeps the study's schedule: ACT's warmup (500 steps, clamped) + cosine
    base, [used] = rates("act", 6)
    assert [r[0] / base for r in used] == pytest.approx(warmup_cosine(6, 500), rel=1e-9)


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
    assert set(df[df["dataset"] == "demo-atari-freeway"]["algorithm"]) == {"bc", "cql", "dt"}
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
    # the Makefile's last step: PointMaze's best policy re-evaluated under the study's protocol
    r = subprocess.run([EV, "run", "bc/demo-pointmaze-umaze/best", "--protocol", "jumpstart-study",
                        "--episodes", "2", "--max-steps", "200", "--record", "--json"], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    from eval_harness.protocol import load_protocol

    study = load_protocol("jumpstart-study").to_dict()
    ran = json.loads(r.stdout)["protocol"]
    assert {k: v for k, v in ran.items() if k not in ("episodes", "max_episode_steps", "id", "name")} == \
        {k: v for k, v in study.items() if k not in ("episodes", "max_episode_steps", "id", "name")}
    r = subprocess.run([EXE, "analyze", "leaderboard", "--zoo", str(home / "zoo"), "--by", "action_space",
                        "--format", "json"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    board = json.loads(r.stdout)
    assert {row["group"] for row in board} == {"continuous", "discrete"}
    # rerunning resumes the finished sweeps: nothing new is trained, the zoo keeps its size
    r2 = subprocess.run([EXE, "demo", "--quick"], capture_output=True, text=True, timeout=1500)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert len(jz.list_policies(zoo=home / "zoo", top=None)) == n_trials + 5

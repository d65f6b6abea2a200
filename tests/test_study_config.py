"""The study's fixed settings (manifests/study/*.json) reach d3rlpy; schedules; Atari budgets."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from jumpstart_zoo import study_config
from jumpstart_zoo.errors import InvalidOption, ManifestError
from jumpstart_zoo.train.d3rlpy_run import make_d3rlpy_config
from jumpstart_zoo.train.hyperparameters import to_d3rlpy
from jumpstart_zoo.train.pipeline import budget_for
from jumpstart_zoo.train.schedules import multipliers, warmup_cosine_multiplier

D3RLPY = [("bc", "continuous"), ("bcp", "continuous"), ("bcq", "continuous"), ("cql", "continuous"),
          ("dt", "continuous"), ("iql", "continuous"), ("rebrac", "continuous"),
          ("bc", "discrete"), ("bcq", "discrete"), ("cql", "discrete"), ("dt", "discrete")]


def _built(algorithm, kind, params=None, **kw):
    args = to_d3rlpy(algorithm, kind, params or {}, n_steps=100, **kw)
    algo = make_d3rlpy_config(algorithm, kind, args.kwargs).create(device="cpu:0")
    algo.create_impl((4,), 2 if kind == "continuous" else 3)
    return args, algo


def _linears(module):
    return [m for m in module.modules() if isinstance(m, torch.nn.Linear)]


@pytest.mark.parametrize("algorithm", ["bcq", "cql", "iql", "rebrac"])
def test_value_networks_are_the_studys_256x3_and_rebrac_critic_has_layernorm(algorithm):
    args, algo = _built(algorithm, "continuous")
    assert args.batch_size == 256
    modules = algo.impl.modules
    for name in ("q_funcs", "policy", "value_func", "imitator"):
        mod = getattr(modules, name, None)
        if mod is None:
            continue
        encoders = [m for m in mod.modules() if type(m).__name__.endswith("Encoder")
                    or type(m).__name__.endswith("EncoderWithAction")]
        assert encoders, name
        for enc in encoders:
            widths = [lin.out_features for lin in _linears(enc)]
            assert widths[:3] == [256, 256, 256], (name, widths)
    norms = {name: any(isinstance(m, torch.nn.LayerNorm) for m in getattr(modules, name).modules())
             for name in ("q_funcs", "policy")}
    assert norms == {"q_funcs": algorithm == "rebrac", "policy": False}


def test_fixed_fields_scalers_and_optimizers_are_the_studys():
    returns = np.array([10.0, 20.0, 60.0])
    multiplier = 1.0 / (np.std(returns) + 1e-8)
    for algorithm, field, value in (("bcq", "action_flexibility", 0.05),
                                    ("rebrac", "update_actor_interval", 2),
                                    ("iql", "max_weight", 100.0),
                                    ("cql", "initial_temperature", 1.0)):
        args, algo = _built(algorithm, "continuous", episode_returns=returns)
        assert getattr(algo.config, field) == value
        assert algo.config.reward_scaler.multiplier == pytest.approx(multiplier)
        assert args.study["reward_scaler"]["multiplier"] == pytest.approx(multiplier)
        doc = study_config.load(algorithm)
        for name in ("actor_optim_factory", "critic_optim_factory", "imitator_optim_factory"):
            opt = getattr(algo.config, name, None)
            if opt is None:
                continue
            assert type(opt).__name__ == "AdamWFactory"
            assert opt.weight_decay == doc["optimizer"]["weight_decay"]
            assert opt.clip_grad_norm == doc["optimizer"]["grad_clip"]
        if algorithm == "cql":  # the study left temperature and alpha on d3rlpy's Adam
            assert type(algo.config.temp_optim_factory).__name__ == "AdamFactory"
    _, iql = _built("iql", "continuous")
    assert type(iql.config.observation_scaler).__name__ == "StandardObservationScaler"
    _, bc = _built("bc", "continuous", episode_returns=returns)
    assert bc.config.reward_scaler is None and bc.config.observation_scaler is None


@pytest.mark.parametrize("algorithm,kind", D3RLPY)
def test_every_algorithm_has_its_study_file_and_an_adamw_optimizer(algorithm, kind):
    args, algo = _built(algorithm, kind)
    assert args.study["source"].startswith("RAIVNLab/jumpstart")
    optimizers = [m for m in vars(algo.impl.modules).values() if type(m).__name__ == "OptimizerWrapper"]
    kinds = {type(o.optim).__name__ for o in optimizers}
    assert "AdamW" in kinds and kinds <= {"AdamW", "Adam"}


def test_warmup_cosine_really_decays_and_study_chained_stays_near_base():
    n, w = 6000, 500
    textbook = np.array(multipliers("warmup-cosine", n, w))
    chained = np.array(multipliers("study-chained", n, w))
    assert textbook[:w] == pytest.approx((np.arange(w) + 1) / w)
    assert textbook[-1] < 1e-4 and textbook.mean() == pytest.approx(0.5, abs=0.05)
    assert textbook[w + (n - w) // 2] == pytest.approx(warmup_cosine_multiplier(w + (n - w) // 2, n, w))
    # the study's ChainedScheduler(LambdaLR, CosineAnnealingLR): LambdaLR resets the rate each
    # step, so the cosine only applies one step's ratio (study_settings.md §1)
    t = n - w
    assert chained[w:t - 20] == pytest.approx(1.0, abs=0.1)
    assert chained[t] == 0.0 and chained[t + 2] == pytest.approx(4.0, rel=0.05)
    assert chained.mean() > 0.9 and chained[-1] == pytest.approx(1.0, abs=0.05)


def test_bc_trains_under_the_schedule_it_records(minari_dir):
    from jumpstart_zoo.train.d3rlpy_run import train

    run = train("bc", "demo-invertedpendulum-expert", n_steps=40,
                hyperparameters={"learning_rate": 1e-3}, d3rlpy_kwargs={"batch_size": 8})
    sched = run.extra["study_settings"]["schedule"]
    assert sched == {"kind": "warmup-cosine", "warmup_steps": 39, "total_steps": 40}
    assert run.hyperparameters["schedule"] == "warmup-cosine"
    lr = run.algo.impl.modules.optim.optim.param_groups[0]["lr"]
    assert lr == pytest.approx(1e-3 * warmup_cosine_multiplier(40, 40, 39), abs=1e-9)
    chained = train("bc", "demo-invertedpendulum-expert", n_steps=40,
                    hyperparameters={"learning_rate": 1e-3},
                    d3rlpy_kwargs={"batch_size": 8, "schedule": "study-chained"})
    assert chained.hyperparameters["schedule"] == "study-chained"
    assert chained.algo.impl.modules.optim.optim.param_groups[0]["lr"] > 5e-4
    with pytest.raises(InvalidOption, match="schedule 'cyclic'.*warmup-cosine"):
        train("bc", "demo-invertedpendulum-expert", n_steps=2, d3rlpy_kwargs={"schedule": "cyclic"})


def test_atari_bc_and_dt_budgets_are_the_studys_15000x256_over_n():
    b = budget_for("bc", "discrete", 100_000, 256, atari=True)
    assert (b.epochs, b.gradient_steps) == (38, 14_858)  # study_settings.md §7's example
    assert budget_for("dt", "discrete", 1_000_000, 256, atari=True).epochs == 3
    assert budget_for("bc", "discrete", 100_000, 256).epochs == 50  # not Atari: 50 epochs
    assert budget_for("cql", "discrete", 100_000, 256, atari=True).gradient_steps == 250_000
    assert study_config.schedule("dt", atari=True) == ("warmup-cosine", 100)


def test_a_crafted_study_file_is_refused_with_the_key_named(tmp_path, monkeypatch):
    from jumpstart_zoo._resources import manifests_dir

    shutil.copytree(manifests_dir(), tmp_path / "m")
    monkeypatch.setenv("JUMPSTART_ZOO_MANIFESTS", str(tmp_path / "m"))
    path = tmp_path / "m" / "study" / "iql.json"
    doc = json.loads(path.read_text())
    cases = [({**doc, "entry_point": "os:system"}, "unknown key.*entry_point"),
             ({**doc, "algorithm": "cql"}, "schema_version 1 study configuration of 'iql'"),
             ({**doc, "schedule": {"kind": "cyclic"}}, "schedule kind 'cyclic'"),
             ({**doc, "batch_size": -1}, "batch_size")]
    for bad, match in cases:
        path.write_text(json.dumps(bad))
        study_config.load.cache_clear()
        with pytest.raises(ManifestError, match=match):
            study_config.load("iql")
    path.write_bytes(b"{" * 2_000_000)
    study_config.load.cache_clear()
    with pytest.raises(ManifestError, match="cap"):
        study_config.load("iql")
    study_config.load.cache_clear()


@pytest.mark.parametrize("option,value,valid", [("--model", "huge", "'study', 'lerobot', 'small'"),
                                                ("--schedule", "cyclic", "'warmup-cosine'")])
def test_cli_refuses_an_unknown_model_preset_or_schedule_in_one_line(option, value, valid, tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).with_name("jumpstart-zoo"))
    for cmd in ("train", "sweep"):
        r = subprocess.run([exe, cmd, "-a", "act", "-d", "demo-pointmaze-umaze", option, value,
                            "--zoo", str(tmp_path / "zoo")], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 2, r.stderr
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and value in lines[0] and valid in lines[0], r.stderr
        assert not (tmp_path / "zoo").exists()


def test_a_policy_trained_under_a_schedule_loads_in_a_fresh_process(minari_dir, tmp_path):
    import subprocess
    import sys

    from jumpstart_zoo.train.pipeline import train_and_publish

    zoo = tmp_path / "zoo"
    pid, _ = train_and_publish("bc", "demo-invertedpendulum-expert", steps=3, evaluate=False,
                               d3rlpy_kwargs={"batch_size": 8}, zoo=zoo, show_progress=False)
    code = ("import json, numpy as np, jumpstart_zoo as jz; "
            f"p = jz.load({pid!r}, zoo={str(zoo)!r}); "
            "print(json.dumps(p.config['backend_config']['config']['params']['optim_factory']))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    optim = json.loads(r.stdout.strip().splitlines()[-1])
    assert optim["type"] == "adam_w"
    assert optim["params"]["lr_scheduler_factory"]["type"] == "jz_warmup_cosine"


def test_dt_max_timestep_is_the_longest_training_episode(minari_dir):
    from jumpstart_zoo.datasets.minari_io import load_dataset
    from jumpstart_zoo.train.d3rlpy_run import train

    longest = max(len(e.actions) for e in load_dataset("demo-invertedpendulum-expert").iterate_episodes())
    run = train("dt", "demo-invertedpendulum-expert", n_steps=2, d3rlpy_kwargs={"batch_size": 4})
    assert run.algo.config.max_timestep == longest == run.extra["study_settings"]["max_timestep"]
    explicit = train("dt", "demo-invertedpendulum-expert", n_steps=2,
                     d3rlpy_kwargs={"batch_size": 4, "max_timestep": 5000})
    assert explicit.algo.config.max_timestep == 5000

"""Every parameter of the study's search spaces reaches the d3rlpy model it configures."""

import pytest
import torch

from jumpstart_zoo import search_spaces
from jumpstart_zoo.backends import ALGORITHM_BACKENDS
from jumpstart_zoo.train.d3rlpy_run import make_d3rlpy_config
from jumpstart_zoo.train.hyperparameters import HyperparameterError, to_d3rlpy, validate

CASES = [(a, k) for k in ("continuous", "discrete") for a in search_spaces.algorithms(k)
         if ALGORITHM_BACKENDS.get(a) == "d3rlpy"]


def _pick(p):
    """A value in range that differs from d3rlpy's defaults (upper-ish end)."""
    if p["dist"] == "categorical":
        return p["choices"][-1]
    if p["dist"] == "int":
        return int(p["high"]) if p["high"] - p["low"] < 3 else int(p["low"] + 2)
    return float(p["low"] + 0.77 * (p["high"] - p["low"]))


def _modules(algo):
    return {k: v for k, v in algo.impl.modules.create_checkpointer("cpu:0").modules.items()
            if isinstance(v, torch.nn.Module)}


@pytest.mark.parametrize("algorithm, kind", CASES)
def test_every_parameter_reaches_the_model(algorithm, kind):
    params = {p["name"]: _pick(p) for p in search_spaces.params(algorithm, kind)}
    args = to_d3rlpy(algorithm, kind, params, max_abs_return=500.0)
    assert set(args.mapped) == set(params), "a search-space parameter has no destination"
    algo = make_d3rlpy_config(algorithm, kind, args.kwargs).create(device="cpu:0")
    algo.create_impl((4,), 1 if kind == "continuous" else 3)
    cfg = algo.config
    mods = _modules(algo)
    for name, value in params.items():
        where = args.mapped[name]
        if where in ("optim_factory",):
            opt = cfg.optim_factory
            assert (opt.weight_decay if name == "weight_decay" else opt.clip_grad_norm) == value
            optim = algo.impl.modules.optim.optim
            if name == "weight_decay":  # decoupled (AdamW), not Adam's coupled L2
                assert isinstance(optim, torch.optim.AdamW)
                decays = {g["weight_decay"] for g in optim.param_groups}
                # the study's AdamW decays every parameter (DT too: not GPTAdamW's groups)
                assert decays == {value}
        elif where == "encoder_factory":
            linear = [m for mod in mods.values() for m in mod.modules() if isinstance(m, torch.nn.Linear)]
            drops = [m.p for mod in mods.values() for m in mod.modules() if isinstance(m, torch.nn.Dropout)]
            if name == "hidden_units":
                assert linear[0].out_features == value
            else:
                assert value in drops
        elif where.startswith("attn_dropout"):
            assert cfg.attn_dropout == cfg.resid_dropout == cfg.embed_dropout == value
            drops = [m.p for mod in mods.values() for m in mod.modules() if isinstance(m, torch.nn.Dropout)]
            assert value in drops
        elif where == "reward_scaler":  # a switch: 1 = scale by 1 / max |episode return|
            assert value == 1 and cfg.reward_scaler.multiplier == pytest.approx(1 / 500)
            off = to_d3rlpy(algorithm, kind, {**params, name: 0}, max_abs_return=500.0)
            assert "reward_scaler" not in off.kwargs
        elif where == "trajectory filter":
            assert args.train_percentile == value
        else:
            assert getattr(cfg, where) == value, (name, where)
            if where == "n_critics":
                assert len(algo.impl.modules.q_funcs) == value


def test_validation_names_the_problem():
    with pytest.raises(HyperparameterError, match=r"'expectile' = 0\.95: outside the study's range \[0\.5, 0\.9\]"):
        validate("iql", "continuous", {"expectile": 0.95})
    with pytest.raises(HyperparameterError, match="did you mean 'expectile'"):
        validate("iql", "continuous", {"expectle": 0.7})
    with pytest.raises(HyperparameterError, match="must be a number"):
        validate("cql", "continuous", {"conservative_weight": "5"})
    with pytest.raises(HyperparameterError, match="must be an integer"):
        validate("cql", "continuous", {"n_critics": 2.5})
    with pytest.raises(HyperparameterError, match=r"one of \[128, 256, 512\]"):
        validate("bc", "continuous", {"hidden_units": 100})
    from jumpstart_zoo.errors import UnknownAlgorithm

    with pytest.raises(UnknownAlgorithm, match="discrete-action search space"):
        validate("iql", "discrete", {})
    assert validate("cql", "discrete", {"n_critics": 3.0}) == {"n_critics": 3}


def test_train_maps_study_hyperparameters_and_rejects_bad_ones_before_training(minari_dir, monkeypatch):
    from jumpstart_zoo.train.d3rlpy_run import train

    run = train("bcp", "demo-invertedpendulum-medium", n_steps=2, d3rlpy_kwargs={"batch_size": 4},
                hyperparameters={"learning_rate": 3e-4, "hidden_units": 128, "dropout": 0.1,
                                 "train_percentile": 60.0, "policy_type": "stochastic"})
    cfg = run.algo.config
    assert cfg.policy_type == "stochastic" and cfg.encoder_factory.hidden_units == [128, 128]
    assert run.hyperparameters["train_percentile"] == 60.0 and run.hyperparameters["batch_size"] == 4
    assert run.extra["bcp_kept_episodes"] < run.extra["bcp_total_episodes"]
    import d3rlpy

    def no_fit(*a, **k):
        raise AssertionError("training started")

    monkeypatch.setattr(d3rlpy.algos.IQL, "fit", no_fit)
    with pytest.raises(HyperparameterError, match="expectile"):
        train("iql", "demo-invertedpendulum-expert", n_steps=2, hyperparameters={"expectile": 2.0})
    with pytest.raises(ValueError, match="set both"):
        train("iql", "demo-invertedpendulum-expert", n_steps=2, hyperparameters={"expectile": 0.8},
              d3rlpy_kwargs={"expectile": 0.7})

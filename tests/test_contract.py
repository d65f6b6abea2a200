"""One contract for every d3rlpy-backed algorithm: export → publish → load by id in a fresh
process → ``act`` gives exactly the in-memory algorithm's actions (``np.array_equal``)."""

import json

import numpy as np
import pytest
import torch
from conftest import ALGO_CASES, run_python

import jumpstart_zoo as jz

DT_STEPS = 6
DT_REWARDS = [0.0] + [0.5] * (DT_STEPS - 1)

_FRESH = r"""
import json, sys
import numpy as np, torch
import jumpstart_zoo as jz
spec = json.load(open(sys.argv[1]))
out = {}
for pid, item in spec.items():
    obs = np.load(item["obs"])
    p = jz.load(pid, zoo=item["zoo"])
    if p.algorithm == "dt":
        p.reset()
        acts = [p.act(obs[:1], rewards=np.array([r]))[0] for r in item["rewards"]]
    else:
        torch.manual_seed(123)
        acts = p.act(obs)
    out[pid] = np.asarray(acts).tolist()
json.dump(out, open(sys.argv[2], "w"))
"""


def _obs(shape, n=5, seed=0):
    return np.random.default_rng(seed).normal(size=(n, *shape)).astype(np.float32)


def _dt_wrapper(run, config):
    import d3rlpy

    sampler = (d3rlpy.algos.GreedyTransformerActionSampler()
               if config["action_space"]["type"] == "discrete"
               else d3rlpy.algos.IdentityTransformerActionSampler())
    return run.algo.as_stateful_wrapper(target_return=config["inference"]["target_return"],
                                        action_sampler=sampler)


def _expected(run, config, obs):
    """d3rlpy's own answer: seeded ``predict``, or ``StatefulTransformerWrapper`` for DT."""
    if run.algorithm != "dt":
        torch.manual_seed(123)
        return run.algo.predict(obs)
    w = _dt_wrapper(run, config)
    return np.array([w.predict(obs[0], r) for r in DT_REWARDS])


@pytest.fixture(scope="module")
def fresh_actions(run_dirs, tmp_path_factory):
    """Publish every case into one zoo, then load and act on all of them in a new process."""
    tmp = tmp_path_factory.mktemp("contract")
    zoo = tmp / "zoo"
    ids = jz.publish(list(run_dirs.values()), zoo=zoo)
    assert sorted(ids) == sorted(f"{a}/{d}/seed-0" for a, d, _ in ALGO_CASES)
    spec, observations = {}, {}
    for (algo, ds), run_dir in run_dirs.items():
        config = json.loads((run_dir / "config.json").read_text())
        obs = _obs(tuple(config["observation_shape"]))
        path = tmp / f"{algo}-{ds}.npy"
        np.save(path, obs)
        pid = f"{algo}/{ds}/seed-0"
        spec[pid] = {"obs": str(path), "zoo": str(zoo), "rewards": DT_REWARDS}
        observations[pid] = (obs, config)
    (tmp / "spec.json").write_text(json.dumps(spec))
    proc = run_python(_FRESH, args=[str(tmp / "spec.json"), str(tmp / "out.json")])
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads((tmp / "out.json").read_text()), observations, zoo


@pytest.mark.parametrize("algo, ds", [(a, d) for a, d, _ in ALGO_CASES])
def test_load_in_fresh_process_acts_identically(algo, ds, trained, fresh_actions):
    out, observations, zoo = fresh_actions
    pid = f"{algo}/{ds}/seed-0"
    obs, config = observations[pid]
    want = np.asarray(_expected(trained[(algo, ds)], config, obs))
    got = np.asarray(out[pid])
    assert got.shape == want.shape
    assert np.array_equal(got.astype(want.dtype), want)
    policy = jz.load(pid, zoo=zoo)
    assert policy.is_discrete == (config["action_space"]["type"] == "discrete")
    live = policy.to_d3rlpy()
    assert live.config.get_type() == trained[(algo, ds)].algo.config.get_type()
    first = policy.act(obs[:2], rewards=np.zeros(2))
    assert first.shape[0] == 2
    assert first.dtype == (np.int64 if policy.is_discrete else np.float32)


def test_top_percentile_episodes():
    from jumpstart_zoo.datasets.convert import top_percentile_episodes

    returns = np.array([5.0, 1.0, 9.0, 3.0, 7.0])
    assert top_percentile_episodes(returns, 0.0) == [0, 1, 2, 3, 4]
    assert top_percentile_episodes(returns, 50.0) == [0, 2, 4]
    assert top_percentile_episodes(returns, 89.0) == [2]
    with pytest.raises(ValueError, match="train_percentile"):
        top_percentile_episodes(returns, 100.0)


def test_bcp_trains_on_the_top_trajectories_only(minari_dir):
    from conftest import MEDIUM

    from jumpstart_zoo.datasets.minari_io import episode_returns, load_dataset
    from jumpstart_zoo.train.d3rlpy_run import train

    returns = episode_returns(load_dataset(MEDIUM))
    assert len(set(returns.tolist())) > 1, "the medium demo data should have varied returns"
    run = train("bcp", MEDIUM, n_steps=2, d3rlpy_kwargs={"batch_size": 4}, train_percentile=60.0)
    kept = set(run.data.episode_indices)
    assert run.hyperparameters["train_percentile"] == 60.0
    assert 1 <= len(kept) < len(returns) == run.extra["bcp_total_episodes"]
    assert min(returns[list(kept)]) >= max(returns[[i for i in range(len(returns)) if i not in kept]])
    full = train("bc", MEDIUM, n_steps=2, d3rlpy_kwargs={"batch_size": 4})
    assert run.data.mdp.transition_count < full.data.mdp.transition_count
    with pytest.raises(ValueError, match="BCP hyperparameter"):
        train("bc", MEDIUM, n_steps=2, train_percentile=10.0)


@pytest.mark.parametrize("ds", ["demo-invertedpendulum-expert", "demo-cartpole-scripted"])
def test_dt_batch_rows_match_independent_wrappers(ds, trained, run_dirs):
    run = trained[("dt", ds)]
    config = json.loads((run_dirs[("dt", ds)] / "config.json").read_text())
    policy = jz.load(*jz.publish(run_dirs[("dt", ds)]))
    obs = _obs(tuple(config["observation_shape"]), n=3, seed=1)
    wrappers = [_dt_wrapper(run, config) for _ in range(3)]
    policy.reset()
    for t in range(5):
        rewards = np.array([0.0, 1.0, 2.0]) if t else np.zeros(3)
        got = policy.act(obs, rewards=rewards)
        want = np.array([w.predict(obs[i], float(rewards[i])) for i, w in enumerate(wrappers)])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    # resetting one row restarts only that row's context
    policy.reset(mask=[False, True, False])
    wrappers[1].reset()
    got = policy.act(obs, rewards=np.array([1.0, 0.0, 1.0]))
    want = np.array([w.predict(obs[i], r) for i, (w, r) in enumerate(zip(wrappers, [1.0, 0.0, 1.0], strict=True))])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_act_is_batch_first(run_dirs):
    policy = jz.load(*jz.publish(run_dirs[("iql", "demo-invertedpendulum-expert")]))
    with pytest.raises(jz.JumpStartZooError, match="batch-first"):
        policy.act(np.zeros(4))
    with pytest.raises(ValueError, match="does not match"):
        policy.act(np.zeros((2, 5)))


def test_to_d3rlpy_fine_tunes_from_the_baseline(trained, run_dirs):
    """The loaded module is a live d3rlpy algorithm: fit continues from the published weights."""
    policy = jz.load(*jz.publish(run_dirs[("iql", "demo-invertedpendulum-expert")]))
    algo = policy.to_d3rlpy()
    obs = _obs((4,), n=3)
    before = policy.act(obs).copy()
    torch.manual_seed(0)
    assert np.array_equal(before, trained[("iql", "demo-invertedpendulum-expert")].algo.predict(obs))
    import d3rlpy

    algo.fit(trained[("iql", "demo-invertedpendulum-expert")].data.mdp, n_steps=3, n_steps_per_epoch=3,
             show_progress=False, logger_adapter=d3rlpy.logging.NoopAdapterFactory())
    assert not np.array_equal(policy.act(obs), before)  # same object: the policy moved with it

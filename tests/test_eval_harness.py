"""The evaluation harness on real envs rebuilt from the tiny demo datasets' Minari metadata."""

import copy
import json
import subprocess
import sys
import threading

import gymnasium as gym
import numpy as np
import pytest
from conftest import ALGO_CASES, ATARI, CONTINUOUS, DISCRETE, ROOT, record_d4rl_pointmaze

import jumpstart_zoo as jz
from eval_harness import EnvMismatchError, Protocol, ProtocolError, evaluate, load_protocol
from eval_harness.envs import env_info, make_env_fn
from eval_harness.protocol import STUDY_PROTOCOL
from eval_harness.runner import run_episodes
from jumpstart_zoo.errors import PolicyNotFound, SpaceMismatchError
from jumpstart_zoo.preprocessing import Identity


@pytest.fixture
def zoo(run_dirs, tmp_path):
    z = tmp_path / "zoo"
    jz.publish(list(run_dirs.values()), zoo=z)
    return z


def test_jumpstart_zoo_never_imports_eval_harness():
    for path in (ROOT / "jumpstart_zoo").rglob("*.py"):
        assert "eval_harness" not in path.read_text(), path
    code = ("import sys, jumpstart_zoo, jumpstart_zoo.cli, jumpstart_zoo.registry.publish, "
            "jumpstart_zoo.importer.release, jumpstart_zoo.train.d3rlpy_run, jumpstart_zoo.demo; "
            "assert not [m for m in sys.modules if m.startswith('eval_harness')]")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_protocol_id_is_a_stable_hash_and_files_round_trip(tmp_path):
    assert Protocol().id == Protocol(name="other").id  # the name is a label, not a field
    assert Protocol(seed=1).id != Protocol().id
    shipped = load_protocol("jumpstart-study")
    assert shipped == STUDY_PROTOCOL and shipped.id == STUDY_PROTOCOL.id
    assert load_protocol(STUDY_PROTOCOL.id) == STUDY_PROTOCOL
    doc = STUDY_PROTOCOL.to_dict()
    (tmp_path / "bad.json").write_text(json.dumps({**doc, "episods": 10}))
    with pytest.raises(ProtocolError, match="'episods'"):
        load_protocol(tmp_path / "bad.json")
    (tmp_path / "bad2.json").write_text(json.dumps({**doc, "episodes": 0, "id": "x"}))
    with pytest.raises(ProtocolError, match="episodes"):
        load_protocol(tmp_path / "bad2.json")
    (tmp_path / "bad3.json").write_text(json.dumps({**doc, "seed": 5}))
    with pytest.raises(ProtocolError, match="'id'"):
        load_protocol(tmp_path / "bad3.json")
    with pytest.raises(ProtocolError, match="env"):
        Protocol(env="test")
    with pytest.raises(ProtocolError, match="jumpstart-study"):
        load_protocol("nonexistent-protocol")


def test_evaluate_gives_per_episode_data_deterministically(zoo):
    pid = f"iql/{CONTINUOUS}/seed-0"
    proto = Protocol(episodes=12, seed=3, num_envs=5)
    r = evaluate(pid, proto, zoo=zoo, progress=False)
    assert r.policy_id == pid and r.protocol_id == proto.id and r.dataset == CONTINUOUS
    assert len(r.returns) == len(r.lengths) == 12 and r.seeds == list(range(3, 15))
    assert r.return_mean == pytest.approx(np.mean(r.returns))
    assert r.normalized_score == pytest.approx((r.return_mean - r.r_random) / (r.r_expert - r.r_random))
    assert r.r_expert == 60.0  # the tiny expert dataset's episodes all last its 60-step limit
    assert r.env_id == "InvertedPendulum-v5" and r.env_steps == sum(r.lengths)
    assert set(r.weights_sha256) == {"model.safetensors", "config.json", "provenance.json", "README.md"}
    again = evaluate(pid, proto, zoo=zoo, progress=False)
    assert again.returns == r.returns and again.lengths == r.lengths
    sequential = evaluate(pid, Protocol(episodes=12, seed=3, num_envs=1), zoo=zoo, progress=False)
    assert sequential.returns == r.returns


def test_exactly_the_protocols_episodes_with_their_seeds(minari_dir):
    """Episode i always runs with seed base+i, whatever finishes first."""
    info = env_info(DISCRETE, Protocol())
    make = make_env_fn(info)

    def act(batch, rewards):  # a fixed deterministic rule: episodes of varied lengths
        return (batch[:, 2] + 0.2 * batch[:, 0] > 0).astype(np.int64)

    stats = run_episodes(act, lambda m: None, make, Identity(), episodes=9, seed=40, num_envs=4)
    assert [e.index for e in stats.episodes] == list(range(9))
    assert [e.seed for e in stats.episodes] == list(range(40, 49))
    for e in stats.episodes:
        one = run_episodes(act, lambda m: None, make, Identity(), episodes=1, seed=e.seed, num_envs=1)
        assert one.episodes[0].episode_return == e.episode_return
    assert len({e.length for e in stats.episodes}) > 1


def test_references_are_computed_once_and_cached(zoo, monkeypatch):
    import eval_harness.references as refs

    calls = []
    real = refs._random_returns
    monkeypatch.setattr(refs, "_random_returns", lambda info: calls.append(1) or real(info))
    evaluate(f"bc/{DISCRETE}/seed-0", Protocol(episodes=2), zoo=zoo, progress=False)
    evaluate(f"bcq/{DISCRETE}/seed-0", Protocol(episodes=3, seed=9), zoo=zoo, progress=False)
    assert len(calls) == 1
    table = json.loads(refs.references_path().read_text())
    [(key, entry)] = table.items()
    assert key.startswith("jumpstart-demo/cartpole/scripted-v0|collection|")
    assert len(entry["random_returns"]) == 100 and entry["r_random"] == pytest.approx(np.mean(entry["random_returns"]))
    evaluate(f"bc/{DISCRETE}/seed-0", Protocol(episodes=2, env="eval"), zoo=zoo, progress=False)
    assert len(calls) == 2  # another env choice is another reference


def test_processes_missing_the_same_references_at_once_compute_them_once(minari_dir, tmp_path, monkeypatch):
    """Two processes (the demo's workers) miss one key together: one computes, the other waits
    for its lock and reads the entry; another key has its own lock."""
    import time as _time

    import eval_harness.references as refs
    from jumpstart_zoo.datasets.minari_io import content_sha256, load_dataset

    calls = []
    real = refs._random_returns

    def slow(info):
        calls.append(info.choice)
        _time.sleep(1.5)
        return real(info)

    monkeypatch.setattr(refs, "_random_returns", slow)
    ds = load_dataset(DISCRETE)
    digest, cache = content_sha256(ds), tmp_path / "refs.json"
    collection, other = env_info(DISCRETE, Protocol(), ds), env_info(DISCRETE, Protocol(env="eval"), ds)
    got: list = []
    workers = [threading.Thread(target=lambda i=i: got.append(refs.get_references(i, ds, digest, cache)))
               for i in (collection, collection, other)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    assert sorted(calls) == ["collection", "eval"]  # the shared key once, the other key too
    by_choice = {}
    for g in got:
        by_choice.setdefault(g.r_random, []).append(g)
    assert len(got) == 3 and sorted(len(v) for v in by_choice.values()) in ([1, 2], [3])
    assert len(json.loads(cache.read_text())) == 2


def test_stateful_dt_is_reset_per_sub_env(zoo):
    pid = f"dt/{DISCRETE}/seed-0"
    many = evaluate(pid, Protocol(episodes=6, num_envs=3), zoo=zoo, progress=False)
    one = evaluate(pid, Protocol(episodes=6, num_envs=1), zoo=zoo, progress=False)
    assert many.returns == one.returns


def test_stochastic_returns_are_per_episode_whatever_num_envs(zoo):
    """Each episode samples from its own generator, seeded with its reset seed: the same
    per-episode returns with 1 or 3 envs, other returns than the greedy ones, and a rerun
    repeats them (CQL: d3rlpy's squashed Gaussian; DT: a softmax over its logits)."""
    for pid in (f"cql/{CONTINUOUS}/seed-0", f"dt/{DISCRETE}/seed-0"):
        stochastic = Protocol(episodes=6, seed=5, num_envs=3, deterministic=False)
        many = evaluate(pid, stochastic, zoo=zoo, progress=False)
        one = evaluate(pid, Protocol(episodes=6, seed=5, num_envs=1, deterministic=False), zoo=zoo,
                       progress=False)
        assert one.returns == many.returns, pid
        assert many.stochastic.startswith("sampled: ") and many.evaluation_doc()["stochastic"] == many.stochastic
        greedy = evaluate(pid, Protocol(episodes=6, seed=5, num_envs=3), zoo=zoo, progress=False)
        assert greedy.returns != many.returns, pid  # sampling is not a no-op
        assert greedy.stochastic is None and "stochastic" not in greedy.evaluation_doc()
        assert evaluate(pid, stochastic, zoo=zoo, progress=False).returns == many.returns
        assert many.protocol_id != greedy.protocol_id


def test_policies_without_a_stochastic_mode_say_so(zoo):
    """d3rlpy's BC (BCP), BCQ, discrete CQL (DQN), ReBRAC (TD3) sample their greedy action and
    continuous DT outputs one action: no stochastic mode, and the result says so."""
    sampling = []
    for algo, ds, _ in ALGO_CASES:
        p = jz.load(f"{algo}/{ds}/seed-0", zoo=zoo)
        if p.stochastic_mode is not None:
            sampling.append((algo, ds))
        else:
            assert p.no_stochastic_reason
    assert sorted(sampling) == [("cql", CONTINUOUS), ("dt", DISCRETE), ("iql", CONTINUOUS)]
    pid = f"bc/{DISCRETE}/seed-0"
    r = evaluate(pid, Protocol(episodes=3, num_envs=2, deterministic=False), zoo=zoo, progress=False)
    assert r.stochastic == "not available: d3rlpy's BCBaseImpl samples the greedy action (sample_action == predict)"
    assert r.to_dict()["stochastic"] == r.evaluation_doc()["stochastic"] == r.stochastic
    assert r.returns == evaluate(pid, Protocol(episodes=3, num_envs=2), zoo=zoo, progress=False).returns


def test_episode_seeds_give_each_row_its_own_generator_and_are_checked(zoo):
    policy = jz.load(f"iql/{CONTINUOUS}/seed-0", zoo=zoo)
    obs = np.random.default_rng(0).normal(size=(3, 4)).astype(np.float32)
    both = policy.act(obs[:2], deterministic=False, episode_seeds=[5, -1])
    assert np.array_equal(both[1], policy.act(obs[1:2])[0])  # a finished slot draws nothing: greedy
    policy.reset()  # a row re-seeds when its episode starts, so the same seed repeats its samples
    alone = policy.act(obs[:1], deterministic=False, episode_seeds=[5])
    assert np.array_equal(both[0], alone[0]) and not np.array_equal(alone[0], policy.act(obs[:1])[0])
    later = policy.act(obs[:1], deterministic=False, episode_seeds=[5])  # same episode: the stream goes on
    assert not np.array_equal(later, alone)
    policy.reset()
    moved = policy.act(obs[[2, 0]], deterministic=False, episode_seeds=[9, 5])  # episode 5 on row 1
    assert np.array_equal(moved[1], alone[0])
    with pytest.raises(SpaceMismatchError, match="one entry per observation row"):
        policy.act(obs, deterministic=False, episode_seeds=[1, 2])
    with pytest.raises(SpaceMismatchError, match=r"\[1, -2, 3\]"):
        policy.act(obs, deterministic=False, episode_seeds=[1, -2, 3])


def test_bad_inputs_are_typed_and_leave_nothing(zoo, run_dirs, tmp_path):
    mcap = tmp_path / "out.mcap"
    with pytest.raises(PolicyNotFound):
        evaluate(f"iql/{CONTINUOUS}/seed-9", Protocol(episodes=1), zoo=zoo, mcap_path=mcap)
    policy = jz.load(f"iql/{CONTINUOUS}/seed-0", zoo=zoo)
    with pytest.raises(SpaceMismatchError, match="action space of CartPole-v1"):
        evaluate(policy, Protocol(episodes=1), dataset=DISCRETE, mcap_path=mcap)
    cartpole = jz.load(f"bc/{DISCRETE}/seed-0", zoo=zoo)
    with pytest.raises(SpaceMismatchError, match=r"does not fit ALE/Breakout-v5's observations"):
        evaluate(cartpole, Protocol(episodes=1), dataset=ATARI, mcap_path=mcap)
    assert not mcap.exists() and not list(tmp_path.glob("*.incomplete"))


def _edit_metadata(minari_dir, dataset_path, **changes):
    meta_path = minari_dir / dataset_path / "data" / "metadata.json"
    original = meta_path.read_text()
    meta = json.loads(original)
    for key, fn in changes.items():
        meta[key] = fn(meta[key])
    meta_path.write_text(json.dumps(meta))
    return meta_path, original


def test_env_version_mismatch_raises_unless_allowed(zoo, minari_dir):
    def bump(spec):
        d = json.loads(spec)
        d["id"] = "InvertedPendulum-v99"
        return json.dumps(d)

    path, original = _edit_metadata(minari_dir, "jumpstart-demo/invertedpendulum/expert-v0",
                                    env_spec=bump, requirements=lambda r: r + ["mujoco==9.9.9"])
    try:
        with pytest.raises(EnvMismatchError, match=r"InvertedPendulum-v99.*InvertedPendulum-v5"):
            evaluate(f"bc/{CONTINUOUS}/seed-0", Protocol(episodes=1), zoo=zoo, progress=False)
        r = evaluate(f"bc/{CONTINUOUS}/seed-0", Protocol(episodes=1, allow_env_mismatch=True),
                     zoo=zoo, progress=False)
        assert r.env_id == "InvertedPendulum-v5"
        assert {"package": "mujoco", "recorded": "==9.9.9", "installed": "3.1.6",
                "source": "dataset requirements", "finding": "not checked"} in r.requirement_mismatches
    finally:
        path.write_text(original)


def test_pointmaze_continuing_collection_env_gets_the_recipes_time_limit(tmp_path, monkeypatch):
    """A tiny dataset recorded like Minari's D4RL PointMaze data (continuing task, huge limit)."""
    record_d4rl_pointmaze(tmp_path, monkeypatch, steps=20)
    collection = env_info("pointmaze-umaze", Protocol())
    assert collection.env_id == "PointMaze_UMaze-v3" and collection.max_episode_steps == 300
    assert env_info("pointmaze-umaze", Protocol(env="eval")).max_episode_steps == 300
    assert env_info("pointmaze-umaze", Protocol(max_episode_steps=50)).max_episode_steps == 50
    assert json.loads(collection.spec_json)["kwargs"]["continuing_task"] is True


@pytest.mark.parametrize("space", [
    gym.spaces.Box(-3.0, 3.0, (1,), np.float32), gym.spaces.Box(-1.0, 1.0, (2,), np.float32),
    gym.spaces.Box(np.array([[-1, 0], [2, -5]]), np.array([[1, 3], [4, 5]]), dtype=np.float64),
    gym.spaces.Box(np.array([-1.0, -np.inf]), np.array([1.0, np.inf]), dtype=np.float32),
    gym.spaces.Discrete(3)], ids=["pendulum", "pointmaze", "2x2-float64", "unbounded", "discrete"])
def test_the_batched_random_sampler_draws_what_box_sample_draws(space):
    """The random reference's rows: the same numbers, in order, as one ``sample()`` per row."""
    from eval_harness.references import batch_sampler

    mine, theirs = copy.deepcopy(space), copy.deepcopy(space)
    mine.seed(7)
    theirs.seed(7)
    act = batch_sampler(mine)
    for rows in (10, 3, 10, 1, 7):
        got = act(np.zeros((rows, 1)), np.zeros(rows))
        want = np.stack([np.asarray(theirs.sample()) for _ in range(rows)])
        assert got.dtype == want.dtype and got.shape == want.shape and np.array_equal(got, want)


def test_maze_envs_leave_no_model_file_in_the_temp_folder(minari_dir, tmp_path, monkeypatch):
    """gymnasium-robotics writes each maze env's MJCF to the temp folder and never deletes it:
    the harness removes it once the env is built, and the env still runs."""
    import tempfile

    from jumpstart_zoo.datasets import demo

    demo.generate("demo-pointmaze-umaze", n_episodes=2, max_episode_steps=40, seed=0)  # as elsewhere
    tmp = tmp_path / "t"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))
    make = make_env_fn(env_info("demo-pointmaze-umaze", Protocol()))
    envs = [make() for _ in range(3)]
    assert list(tmp.iterdir()) == []
    for env in envs:
        env.reset(seed=0)
        for _ in range(5):
            env.step(env.action_space.sample())
        env.close()

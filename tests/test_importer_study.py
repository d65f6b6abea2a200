"""The study's own checkpoints (issue 12, part 3): `.d3` files built by real d3rlpy the way the
study's trainers build them (dict observations concatenated in the study's key order, Atari frames
resized-then-grayed, Nature CNN), imported through the real importer and evaluated by the harness
with the study's *training* preprocessing; the release's raw `score` kept beside a normalized
score computed from our references where the dataset is local."""

import os
import sqlite3
from pathlib import Path

import cv2
import d3rlpy
import numpy as np
import pytest
import torch
from conftest import ATARI

import jumpstart_zoo as jz
from eval_harness import Protocol, evaluate
from eval_harness.envs import env_info, make_env_fn
from eval_harness.evaluate import check_spaces
from jumpstart_zoo.datasets.minari_io import load_dataset
from jumpstart_zoo.errors import ArtifactError, ReleaseImportError, SpaceMismatchError
from jumpstart_zoo.importer.release import RELEASE_PROTOCOL_ID, import_release
from jumpstart_zoo.preprocessing import AtariFrames, Study, recipe_from_config, study_recipe

POINTMAZE = "demo-pointmaze-umaze"
NATURE_CNN = [[32, 8, 4], [64, 4, 2], [64, 3, 1]]  # the study's Atari encoder (factory.py)


# ---------------------------------------------------------------- helpers

def _study_frames(frames: np.ndarray) -> np.ndarray:
    """The study's preprocess_atari_observation, by hand: resize RGB (INTER_AREA), then gray,
    stack 4 on the channel axis with the first frame repeated at the start."""
    small = [cv2.cvtColor(cv2.resize(f, (84, 84), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2GRAY)
             for f in frames]
    window = [small[0]] * 4
    out = []
    for t, f in enumerate(small):
        if t:
            window = window[1:] + [f]
        out.append(np.stack(window))
    return np.stack(out)


def _mdp(observations: list[np.ndarray], actions: list[np.ndarray], rewards: list[np.ndarray],
         discrete: bool = False) -> d3rlpy.dataset.MDPDataset:
    """An MDPDataset of episodes as the study's episode_list_to_array builds it: every episode
    end is a terminal (termination OR truncation)."""
    terminals = np.concatenate([np.eye(1, len(a), len(a) - 1)[0] for a in actions])
    return d3rlpy.dataset.MDPDataset(
        observations=np.concatenate(observations), actions=np.concatenate(actions),
        rewards=np.concatenate(rewards).astype(np.float32), terminals=terminals,
        action_space=d3rlpy.ActionSpace.DISCRETE if discrete else d3rlpy.ActionSpace.CONTINUOUS)


def _fit(algo, data):
    d3rlpy.seed(0)
    algo.fit(data, n_steps=2, n_steps_per_epoch=2, show_progress=False, save_interval=3,
             logger_adapter=d3rlpy.logging.NoopAdapterFactory())
    return algo


def _release(tmp_path, rows: list[tuple[str, str, float, object]]):
    """A release: table per algorithm as all_results.db has it; rows (table, environment,
    score, fitted algo)."""
    files = tmp_path / "files"
    files.mkdir()
    db = tmp_path / "all_results.db"
    con = sqlite3.connect(db)
    for i, (table, env, score, algo) in enumerate(rows):
        con.execute(f"CREATE TABLE IF NOT EXISTS {table} (environment TEXT, score REAL, file_path TEXT)")
        algo.save(str(files / f"{i}.d3"))
        con.execute(f"INSERT INTO {table} VALUES (?, ?, ?)", (env, score, f"{i}.d3"))
    con.commit()
    con.close()
    return db, files


def _antmaze_obs(rng, n=None):
    shape = (n,) if n else ()
    return {"observation": rng.normal(size=(*shape, 27)), "achieved_goal": rng.normal(size=(*shape, 2)),
            "desired_goal": rng.normal(size=(*shape, 2)) + 10.0}


# ---------------------------------------------------------------- the recipe itself

def test_study_dict_recipes_order_keys_as_the_study_did():
    rng = np.random.default_rng(0)
    obs = _antmaze_obs(rng)
    want = np.concatenate([obs["observation"], obs["achieved_goal"], obs["desired_goal"]]).astype(np.float32)
    ant = study_recipe("AntMaze")
    assert ant.to_config() == {"recipe": "study", "params": {
        "domain": "AntMaze", "keys": ["observation", "achieved_goal", "desired_goal"]}}
    got = ant.one(obs)
    assert got.dtype == np.float32 and np.array_equal(got, want)
    episode = _antmaze_obs(rng, 5)
    hand = np.concatenate([episode["observation"], episode["achieved_goal"], episode["desired_goal"]],
                          axis=1).astype(np.float32)
    assert np.array_equal(ant.episode(episode), hand)
    online = ant.online(2)
    assert np.array_equal(online.reset(1, obs), want) and np.array_equal(online.step(1, obs), want)
    # PointMaze and Kitchen: observation only; the goal (a nested dict for Kitchen) never fed
    point = {"observation": np.arange(4.0), "achieved_goal": np.ones(2), "desired_goal": np.full(2, 9.0)}
    assert np.array_equal(study_recipe("PointMaze").one(point), np.arange(4, dtype=np.float32))
    kitchen = {"observation": np.arange(59.0),
               "desired_goal": {"microwave": np.ones(1), "kettle": np.ones(7)},
               "achieved_goal": {"microwave": np.zeros(1), "kettle": np.zeros(7)}}
    assert np.array_equal(study_recipe("Kitchen").one(kitchen), np.arange(59, dtype=np.float32))
    for domain in ("MuJoCo", "Adroit", "Classic"):  # arrays as they are
        assert np.array_equal(study_recipe(domain).one(np.arange(3)), np.arange(3, dtype=np.float32))


def test_study_atari_recipe_is_the_studys_training_preprocessing():
    frames = np.random.default_rng(1).integers(0, 256, size=(6, 210, 160, 3), dtype=np.uint8)
    recipe = recipe_from_config({"recipe": "study", "params": {"domain": "Atari"}})
    want = _study_frames(frames)
    got = recipe.episode(frames)
    assert got.dtype == np.uint8 and got.shape == (6, 4, 84, 84) and np.array_equal(got, want)
    assert all(np.array_equal(got[0, k], got[0, 0]) for k in range(4))  # first frame repeated
    online = recipe.online(2)
    live = [online.reset(1, frames[0])] + [online.step(1, f) for f in frames[1:]]
    assert np.array_equal(np.stack(live), want)
    # this project's own `atari` recipe grays before resizing: not the study's frames
    assert not np.array_equal(AtariFrames().episode(frames), want)


def test_study_recipe_refuses_what_the_study_did_not_do():
    with pytest.raises(ArtifactError, match="keys \\['observation', 'desired_goal', 'achieved_goal'\\]"):
        Study("AntMaze", ["observation", "desired_goal", "achieved_goal"])
    with pytest.raises(ArtifactError, match="unknown domain 'Maze'"):
        recipe_from_config({"recipe": "study", "params": {"domain": "Maze"}})
    with pytest.raises(ArtifactError, match="bad parameters for recipe 'study'"):
        recipe_from_config({"recipe": "study", "params": {"domain": "Atari", "size": 64}})
    with pytest.raises(ArtifactError, match="lacks keys \\['achieved_goal', 'desired_goal'\\]"):
        study_recipe("AntMaze").one({"observation": np.zeros(27)})
    with pytest.raises(ArtifactError, match="study recipe expects RGB frames"):
        study_recipe("Atari").one(np.zeros((84, 84), dtype=np.uint8))
    again = recipe_from_config(study_recipe("Kitchen").to_config())
    assert isinstance(again, Study) and again.params == {"domain": "Kitchen", "keys": ["observation"]}


# ---------------------------------------------------------------- imported checkpoints

def test_imported_antmaze_checkpoint_fed_keys_in_the_studys_order(tmp_path):
    """The catalog's AntMaze data is not local: the raw return is kept, normalized null, said so."""
    rng = np.random.default_rng(2)
    eps = [_antmaze_obs(rng, 12) for _ in range(2)]
    obs = [np.concatenate([e["observation"], e["achieved_goal"], e["desired_goal"]], axis=1)
           .astype(np.float32) for e in eps]
    actions = [rng.uniform(-1, 1, size=(12, 8)).astype(np.float32) for _ in eps]
    algo = d3rlpy.algos.IQLConfig(
        batch_size=4, actor_encoder_factory=d3rlpy.models.VectorEncoderFactory([16, 16, 16]),
        critic_encoder_factory=d3rlpy.models.VectorEncoderFactory([16, 16, 16]),
        value_encoder_factory=d3rlpy.models.VectorEncoderFactory([16, 16, 16])).create(device="cpu:0")
    _fit(algo, _mdp(obs, actions, [np.zeros(12) for _ in eps]))
    db, files = _release(tmp_path, [("IQL", "D4RL/antmaze/large-play-v1", 0.35, algo)])
    zoo = tmp_path / "zoo"
    report = import_release(db, files, zoo)
    pid = "iql/antmaze-large-play/trial-0"
    assert report.imported == [pid] and report.normalized == {}
    assert "not in" in report.unnormalized["antmaze-large-play"]  # not available locally
    info = jz.info(pid, zoo=zoo)
    assert info.config["preprocessing"] == {"recipe": "study", "params": {
        "domain": "AntMaze", "keys": ["observation", "achieved_goal", "desired_goal"]}}
    ev = info.provenance["evaluation"]
    assert ev["reported_return"] == ev["return_mean"] == 0.35 and ev["normalized_score"] is None
    assert ev["protocol_id"] == RELEASE_PROTOCOL_ID and "not in" in ev["normalized_score_missing"]
    assert info.row["return_mean"] == 0.35 and info.row["normalized_score"] is None
    # a live AntMaze dict observation through the artifact's recipe = the study's concatenation
    policy = jz.load(pid, zoo=zoo)
    recipe = recipe_from_config(policy.config["preprocessing"])
    live = _antmaze_obs(rng)
    fed = recipe.online(1).reset(0, live)[None]
    hand = np.concatenate([live["observation"], live["achieved_goal"], live["desired_goal"]])[None]
    assert np.array_equal(fed, hand.astype(np.float32))
    torch.manual_seed(0)
    assert np.array_equal(policy.act(fed), algo.predict(hand.astype(np.float32)))
    swapped = np.concatenate([live["observation"], live["desired_goal"], live["achieved_goal"]])[None]
    assert not np.allclose(algo.predict(swapped.astype(np.float32)), policy.act(fed))


def test_imported_pointmaze_checkpoint_sees_no_goal_and_is_not_scored_across_horizons(minari_dir, tmp_path):
    """Demo PointMaze is local, but its data was recorded under a 40-step limit and the study's
    protocol evaluates PointMaze for 10,000 steps: the dataset's mean return is no R_expert for
    those episodes, so the rows keep their raw return, unnormalized, with the reason (found
    before any random-policy episode runs). The harness evaluates the checkpoint on 4-d inputs
    (the goal is never given, as in the study)."""
    from jumpstart_zoo.datasets import demo

    ds = demo.generate(POINTMAZE, n_episodes=2, max_episode_steps=40, seed=0)
    episodes = list(ds.iterate_episodes())
    obs = [study_recipe("PointMaze").episode(e.observations)[:len(e.actions)] for e in episodes]
    assert obs[0].shape[1] == 4  # observation only: the study's episode_list_to_array
    algo = d3rlpy.algos.BCConfig(batch_size=4, encoder_factory=d3rlpy.models.VectorEncoderFactory(
        [16, 16])).create(device="cpu:0")
    _fit(algo, _mdp(obs, [e.actions for e in episodes], [e.rewards for e in episodes]))
    db, files = _release(tmp_path, [("BC", POINTMAZE, 12.5, algo), ("BC", POINTMAZE, 3.0, algo)])
    zoo = tmp_path / "zoo"
    report = import_release(db, files, zoo)
    assert sorted(report.imported) == [f"bc/{POINTMAZE}/trial-0", f"bc/{POINTMAZE}/trial-1"]
    assert report.normalized == {}
    why = report.unnormalized[POINTMAZE]
    recorded = env_info(POINTMAZE, Protocol()).recorded_max_episode_steps  # 40, unless made before
    assert f"recorded under a {recorded}-step time limit" in why and "up to 10000 steps" in why
    assert not (Path(os.environ["JUMPSTART_ZOO_HOME"]) / "references.json").exists()  # none ran
    for trial, raw in ((0, 12.5), (1, 3.0)):
        info = jz.info(f"bc/{POINTMAZE}/trial-{trial}", zoo=zoo)
        assert info.row["return_mean"] == raw and info.row["normalized_score"] is None
        assert f"{recorded}-step" in info.provenance["evaluation"]["normalized_score_missing"]
    r = evaluate(f"bc/{POINTMAZE}/trial-0", Protocol(episodes=2, num_envs=2, max_episode_steps=recorded),
                 zoo=zoo, progress=False)
    assert r.recipe == {"recipe": "study", "params": {"domain": "PointMaze", "keys": ["observation"]}}
    assert r.lengths == [recorded] * 2 and r.normalized_score is not None  # its own horizon: scored


def test_imported_atari_checkpoint_gets_the_studys_training_frames(minari_dir, tmp_path):
    ds = load_dataset(ATARI)
    episodes = list(ds.iterate_episodes())
    recipe = study_recipe("Atari")
    obs = [recipe.episode(e.observations)[:len(e.actions)] for e in episodes]
    assert obs[0].dtype == np.uint8 and obs[0].shape[1:] == (4, 84, 84)
    assert np.array_equal(obs[0], _study_frames(episodes[0].observations)[:len(episodes[0].actions)])
    data = _mdp(obs, [e.actions.reshape(-1, 1) for e in episodes], [e.rewards for e in episodes],
                discrete=True)
    cnn = d3rlpy.models.PixelEncoderFactory(filters=NATURE_CNN, feature_size=16)
    algo = _fit(d3rlpy.algos.DiscreteBCConfig(batch_size=4, encoder_factory=cnn).create(device="cpu:0"),
                data)
    small = d3rlpy.algos.DiscreteBCConfig(batch_size=4, encoder_factory=cnn).create(device="cpu:0")
    small.build_with_dataset(_mdp([o[:, :, :64, :64] for o in obs],
                                  [e.actions.reshape(-1, 1) for e in episodes],
                                  [e.rewards for e in episodes], discrete=True))
    db, files = _release(tmp_path, [("BC", ATARI, 2.0, algo), ("BC", "atari-breakout", 7.0, algo),
                                    ("BC", ATARI, 1.0, small)])
    with pytest.raises(ReleaseImportError, match=r"rowid 3: observation shape \(4, 64, 64\) .* \(4, 84, 84\)"):
        import_release(db, files, tmp_path / "zoo", normalize=False)
    zoo = tmp_path / "zoo"
    # normalize=False: 100 random Breakout episodes at the study's 27,000-step limit take a minute
    # here (normalization itself is tested on PointMaze above)
    report = import_release(db, files, zoo, skip_bad=True, normalize=False)
    assert sorted(report.imported) == ["bc/atari-breakout/trial-0", f"bc/{ATARI}/trial-0"]
    assert report.normalized == {} and sorted(report.unnormalized) == ["atari-breakout", ATARI]
    assert report.skipped[0][:2] == ("BC", 3) and "(4, 64, 64)" in report.skipped[0][2]
    row = jz.info(f"bc/{ATARI}/trial-0", zoo=zoo).row
    assert row["return_mean"] == 2.0 and row["normalized_score"] is None
    pid = f"bc/{ATARI}/trial-0"
    policy = jz.load(pid, zoo=zoo)
    assert policy.config["preprocessing"] == {"recipe": "study", "params": {"domain": "Atari"}}
    # the live env's frames through the artifact's recipe are the study's training frames
    info = env_info(ATARI, Protocol(max_episode_steps=10))
    env = make_env_fn(info)()
    online = recipe_from_config(policy.config["preprocessing"]).online(1)
    raw, _ = env.reset(seed=0)
    frames, inputs = [raw], [online.reset(0, raw)]
    for _ in range(5):
        raw, *_ = env.step(1)
        frames.append(raw)
        inputs.append(online.step(0, raw))
    env.close()
    want = _study_frames(np.stack(frames))
    assert np.array_equal(np.stack(inputs), want)
    assert np.array_equal(policy.act(want), algo.predict(want))
    # the harness accepts it on the rebuilt env (a full `evaluate` would spend ~30 s here on the
    # 100 reseeded random Breakout episodes of its references; PointMaze above runs one)
    check_spaces(policy, info, recipe_from_config(policy.config["preprocessing"]))
    with pytest.raises(SpaceMismatchError, match=r"\(4, 84, 84\)"):
        check_spaces(policy, info, AtariFrames(64, 4))

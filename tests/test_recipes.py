"""One preprocessing code path for training and evaluation: bit-for-bit the same inputs."""

import numpy as np
import pytest
from conftest import ATARI

import jumpstart_zoo as jz
from eval_harness import Protocol, evaluate
from eval_harness.envs import env_info, make_env_fn
from jumpstart_zoo.datasets.convert import to_mdp_dataset
from jumpstart_zoo.datasets.minari_io import load_dataset
from jumpstart_zoo.errors import ArtifactError
from jumpstart_zoo.preprocessing import (
    AtariFrames,
    FlattenDict,
    Identity,
    default_recipe,
    recipe_from_config,
    study_recipe,
)


def test_atari_training_and_evaluation_inputs_are_bit_identical(minari_dir):
    ds = load_dataset(ATARI)
    recipe = default_recipe("Atari", ds.observation_space)
    assert recipe.to_config() == {"recipe": "atari", "params": {"size": 84, "stack": 4}}
    training = to_mdp_dataset(ds, recipe=recipe).mdp.episodes
    info = env_info(ATARI, Protocol(max_episode_steps=40))
    assert info.env_id == "ALE/Breakout-v5"
    assert '"repeat_action_probability": 0.0' in info.spec_json
    env = make_env_fn(info)()
    online = recipe.online(1)
    for k, ep in enumerate(ds.iterate_episodes()):
        raw, _ = env.reset(seed=k)  # the demo generator resets episode k with seed 0 + k
        assert np.array_equal(raw, ep.observations[0]), "rebuilt env differs from the recording"
        inputs = [online.reset(0, raw)]
        for a in ep.actions[:-1]:
            raw, *_ = env.step(int(a))
            inputs.append(online.step(0, raw))
        got = np.stack(inputs)
        want = training[k].observations
        assert got.dtype == want.dtype == np.uint8 and got.shape == want.shape == (len(ep.actions), 4, 84, 84)
        assert np.array_equal(got, want)
    env.close()


def test_atari_policy_trains_and_evaluates_through_the_same_recipe(minari_dir, tmp_path):
    from jumpstart_zoo.train.d3rlpy_run import export_run, train

    run = train("bc", ATARI, n_steps=2, d3rlpy_kwargs={"batch_size": 4})
    config_doc = export_run(run, tmp_path / "run") / "config.json"
    import json

    assert json.loads(config_doc.read_text())["preprocessing"]["recipe"] == "atari"
    [pid] = jz.publish(tmp_path / "run", zoo=tmp_path / "zoo")
    r = evaluate(pid, Protocol(episodes=2, num_envs=2, max_episode_steps=30), zoo=tmp_path / "zoo",
                 progress=False)
    assert r.recipe["recipe"] == "atari" and r.lengths == [30, 30]


def test_flatten_dict_order_and_nesting():
    r = FlattenDict(["observation", "desired_goal"])
    obs = {"observation": np.arange(3.0), "desired_goal": np.array([7.0, 8.0]), "achieved_goal": np.zeros(2)}
    assert np.array_equal(r.one(obs), np.array([0, 1, 2, 7, 8], dtype=np.float32))
    nested = FlattenDict(["observation", "desired_goal"])
    kitchen = {"observation": np.ones(2), "desired_goal": {"microwave": np.array([5.0]), "kettle": np.array([3.0, 4.0])}}
    assert np.array_equal(nested.one(kitchen), np.array([1, 1, 3, 4, 5], dtype=np.float32))
    episode = {"observation": np.arange(6.0).reshape(3, 2), "desired_goal": np.ones((3, 1))}
    assert nested.episode(episode).shape == (3, 3)
    with pytest.raises(ArtifactError, match="lacks keys"):
        r.one({"observation": np.zeros(3)})


def test_recipe_documents_round_trip_and_bad_ids():
    for recipe in (Identity(), FlattenDict(["a"]), AtariFrames(84, 4), study_recipe("AntMaze"),
                   study_recipe("Atari"), study_recipe("MuJoCo")):
        again = recipe_from_config(recipe.to_config())
        assert type(again) is type(recipe) and again.params == recipe.params
    with pytest.raises(ArtifactError, match="unknown preprocessing recipe 'gray'.*atari"):
        recipe_from_config({"recipe": "gray", "params": {}})
    with pytest.raises(ArtifactError, match="bad parameters"):
        recipe_from_config({"recipe": "atari", "params": {"colour": True}})


def test_project_recipes_are_unchanged_by_the_study_recipe():
    """`atari` still grays before resizing; dict defaults keep the project's key order."""
    import cv2
    import gymnasium as gym

    frame = np.random.default_rng(3).integers(0, 256, size=(210, 160, 3), dtype=np.uint8)
    want = cv2.resize(cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY), (84, 84), interpolation=cv2.INTER_AREA)
    assert np.array_equal(AtariFrames().one(frame), want)
    space = gym.spaces.Dict({k: gym.spaces.Box(-1, 1, (2,)) for k in ("achieved_goal", "desired_goal", "observation")})
    assert default_recipe("AntMaze", space).to_config() == {
        "recipe": "flatten_dict", "params": {"keys": ["observation", "desired_goal", "achieved_goal"]}}

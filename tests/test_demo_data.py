"""The offline demo suite: real Minari datasets with full metadata, deterministic."""

import json

import pytest

from jumpstart_zoo.datasets import demo
from jumpstart_zoo.datasets.convert import to_mdp_dataset
from jumpstart_zoo.datasets.minari_io import content_sha256, load_dataset
from jumpstart_zoo.errors import DatasetNotFound


def test_demo_dataset_metadata_and_determinism(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "a"))
    ds = demo.generate("demo-cartpole-scripted", n_episodes=3, seed=7)
    meta = ds.storage.metadata
    for key in ("env_spec", "eval_env_spec", "ref_min_score", "ref_max_score", "algorithm_name",
                "code_permalink", "requirements", "author"):
        assert meta.get(key) is not None, key
    assert json.loads(meta["env_spec"])["id"] == "CartPole-v1"
    assert meta["ref_max_score"] == 500.0 and meta["ref_min_score"] < 50
    assert any(r.startswith("gymnasium==") for r in meta["requirements"])
    h1 = content_sha256(ds)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "b"))
    assert content_sha256(demo.generate("demo-cartpole-scripted", n_episodes=3, seed=7)) == h1
    assert content_sha256(demo.generate("demo-cartpole-scripted", n_episodes=3, seed=8, overwrite=True)) != h1
    # an existing dataset is reused, not regenerated
    assert content_sha256(demo.generate("demo-cartpole-scripted", n_episodes=3, seed=9)) != h1


def test_expert_controller_is_an_expert(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    ds = demo.generate("demo-invertedpendulum-expert", n_episodes=2, seed=0)
    assert all(len(ep.rewards) == 1000 for ep in ds.iterate_episodes())
    conv = to_mdp_dataset(ds)
    assert sum(ep.size() for ep in conv.mdp.episodes) == 2000 and conv.action_space["type"] == "box"
    assert conv.action_space["low"] == [-3.0] and conv.action_space["high"] == [3.0]


def test_unknown_and_missing(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    with pytest.raises(DatasetNotFound):
        demo.generate("hopper-expert")
    with pytest.raises(FileNotFoundError, match="jumpstart-zoo demo"):
        load_dataset("demo-invertedpendulum-medium")
    with pytest.raises(FileNotFoundError, match="download=True"):
        load_dataset("hopper-expert")


def test_pointmaze_planner_data_is_expert(tmp_path, monkeypatch):
    import tempfile

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    ds = demo.generate("demo-pointmaze-umaze", n_episodes=3, seed=0)
    assert not list(scratch.glob("ant_maze*.xml"))  # gymnasium-robotics' model files deleted
    meta = ds.storage.metadata
    spec = json.loads(meta["env_spec"])
    assert spec["id"] == "PointMaze_UMaze-v3" and spec["max_episode_steps"] == 300
    assert spec["kwargs"]["continuing_task"] is True
    returns = [float(ep.rewards.sum()) for ep in ds.iterate_episodes()]
    assert min(returns) > 150  # the planner reaches the goal and stays there most of the 300 steps
    from jumpstart_zoo.preprocessing import default_recipe

    conv = to_mdp_dataset(ds, recipe=default_recipe("PointMaze", ds.observation_space))
    assert conv.recipe.to_config() == {"recipe": "flatten_dict",
                                       "params": {"keys": ["observation", "desired_goal", "achieved_goal"]}}
    assert conv.mdp.episodes[0].observations.shape == (300, 8)


def test_waypoint_controller_plans_around_walls():
    import numpy as np

    from jumpstart_zoo.datasets.maze_planner import WaypointController

    umaze = [[1, 1, 1, 1, 1], [1, 0, 0, 0, 1], [1, 1, 1, 0, 1], [1, 0, 0, 0, 1], [1, 1, 1, 1, 1]]
    c = WaypointController(umaze, noise=0.0)
    v = c.values((3, 1))  # goal: bottom-left cell
    assert v[3, 1] == 0 and v[3, 2] == -1 and v[1, 1] == -6  # around the wall, not through it
    top_left = c.center((1, 1))
    a = c({"observation": np.array([*top_left, 0.0, 0.0]), "desired_goal": c.center((3, 1))},
          np.random.default_rng(0))
    assert a[0] > 0 and abs(a[1]) < 1e-6  # first heads right (east), along the top corridor


def test_freeway_player_data_is_expert_and_deterministic(tmp_path, monkeypatch):
    import numpy as np

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "a"))
    ds = demo.generate("demo-atari-freeway", n_episodes=1, seed=0)
    spec = json.loads(ds.storage.metadata["env_spec"])
    assert spec["id"] == "ALE/Freeway-v5" and spec["max_episode_steps"] == 600  # the protocol's
    assert spec["kwargs"]["repeat_action_probability"] == 0.0
    (ep,) = list(ds.iterate_episodes())
    assert ep.observations.shape == (601, 210, 160, 3) and ep.observations.dtype == np.uint8
    assert ep.rewards.sum() >= 8  # random play scores 0 in 600 steps, holding UP 7
    counts = np.bincount(ep.actions, minlength=3) / len(ep.actions)
    assert counts[1] > 0.5 and 0.1 < counts[0] < 0.5  # mostly UP, waiting for cars read from the frame
    from jumpstart_zoo.preprocessing import study_recipe

    frames = to_mdp_dataset(ds, recipe=study_recipe("Atari")).mdp.episodes[0].observations
    assert frames.shape == (600, 4, 84, 84) and frames.dtype == np.uint8
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "b"))
    assert content_sha256(demo.generate("demo-atari-freeway", n_episodes=1, seed=0)) == content_sha256(ds)


def test_content_hash_is_computed_once_per_unchanged_dataset(tmp_path, monkeypatch):
    """A process hashes a dataset once; any change to its data files (here: the HDF5 file
    rewritten with the same bytes) hashes it again."""
    import os

    from jumpstart_zoo.datasets import minari_io

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    ds = demo.generate("demo-cartpole-scripted", n_episodes=2, seed=3)
    calls = []
    real = minari_io._content_sha256
    monkeypatch.setattr(minari_io, "_content_sha256", lambda d: calls.append(1) or real(d))
    first = content_sha256(ds)
    assert content_sha256(load_dataset("demo-cartpole-scripted")) == first and len(calls) == 1
    data = next(p for p in (tmp_path / "minari").rglob("main_data.hdf5"))
    raw = data.read_bytes()
    data.unlink()
    data.write_bytes(raw)  # a new inode and times, the same content
    os.utime(data, ns=(1, 1))
    assert content_sha256(load_dataset("demo-cartpole-scripted")) == first and len(calls) == 2

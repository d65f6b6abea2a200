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

import csv
from pathlib import Path

import pytest

from jumpstart_zoo import catalog
from jumpstart_zoo.errors import DatasetNotFound

REFERENCE = Path(__file__).resolve().parents[1] / "manifests" / "reference" / "datasets.csv"


def test_catalog_holds_the_studys_114_datasets_exactly():
    with REFERENCE.open(newline="") as f:
        ref = list(csv.DictReader(f))
    assert len(ref) == 114
    study = [e for e in catalog.entries() if e.in_study]
    assert [e.dataset for e in study] == [r["dataset"] for r in ref]
    for e, r in zip(study, ref, strict=True):
        assert e.minari_id == r["minari_id"]
        assert e.collection == r["collection"]
        assert e.expert_source == r["expert_source"]
        assert e.action_space == r["action_space"]
        assert e.ale_env == r["ale_env"]
        assert e.filtered == (r["in_paper_table"].strip() != "yes")
    assert sum(e.filtered for e in study) == 5
    assert {e.collection for e in study} == {"AntMaze", "Adroit", "Kitchen", "PointMaze", "MuJoCo", "Atari"}


def test_short_name_minari_id_round_trip():
    assert catalog.minari_id("antmaze-large-play") == "D4RL/antmaze/large-play-v1"
    assert catalog.short_name("mujoco/hopper/expert-v0") == "hopper-expert"
    assert catalog.short_name("atari/pong/expert-v0") == "atari-pong"
    for e in catalog.entries():
        assert catalog.short_name(e.minari_id) == e.dataset
        assert catalog.get(e.minari_id) == e
    assert catalog.get("atari-pong").env_id == "ALE/Pong-v5"
    assert catalog.get("hopper-expert").env_id == "Hopper-v5"


def test_demo_datasets_are_a_separate_collection():
    demo = [e for e in catalog.entries() if e.collection == "Demo"]
    assert demo and all(not e.in_study and e.minari_id.startswith("jumpstart-demo/") for e in demo)


def test_unknown_dataset():
    with pytest.raises(DatasetNotFound, match="did you mean 'hopper-expert'"):
        catalog.get("hoper-expert")
    with pytest.raises(LookupError):
        catalog.short_name("D4RL/nope-v0")


def test_dataframe():
    df = catalog.as_dataframe()
    assert len(df) == len(catalog.entries())
    assert set(df.columns) >= {"dataset", "minari_id", "collection", "expert_source", "filtered"}

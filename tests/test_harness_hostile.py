"""Red-team findings in the eval harness: crafted dataset metadata, protocol files, references
caches and log paths each raise a typed error naming the bad value, before anything runs, and
leave nothing partial on disk."""

from __future__ import annotations

import json

import pytest
from conftest import DISCRETE, leaves_unchanged

import jumpstart_zoo as jz
from eval_harness import McapFormatError, Protocol, ProtocolError, evaluate
from eval_harness.envs import env_info
from jumpstart_zoo import catalog
from jumpstart_zoo.errors import DatasetError

PID = f"bc/{DISCRETE}/seed-0"


@pytest.fixture
def meta_file(minari_dir):
    """The CartPole dataset's metadata.json, restored after the test."""
    path = minari_dir / catalog.get(DISCRETE).minari_id / "data" / "metadata.json"
    original = path.read_bytes()
    yield path
    path.write_bytes(original)


def _set_meta(path, **fields):
    doc = json.loads(path.read_text())
    doc.update(fields)
    path.write_text(json.dumps(doc))


@pytest.fixture
def zoo(run_dirs, tmp_path):
    z = tmp_path / "zoo"
    jz.publish([run_dirs[("bc", DISCRETE)]], zoo=z)
    return z


@pytest.mark.parametrize("field,value,expected", [
    ("ref_min_score", "abc", "a finite number or null"),
    ("ref_min_score", [1], "a finite number or null"),
    ("ref_max_score", True, "a finite number or null"),
    ("ref_max_score", 10**400, "a finite number or null"),
    ("requirements", [1, 2], "a list of strings"),
    ("requirements", "gymnasium==9", "a list of strings"),
    ("requirements", {"a": 1}, "a list of strings"),
])
def test_crafted_reference_scores_and_requirements_are_dataset_errors(meta_file, field, value, expected):
    _set_meta(meta_file, **{field: value})
    with leaves_unchanged(meta_file.parent), \
            pytest.raises(DatasetError, match=rf"metadata field '{field}' = .* is not {expected}"):
        env_info(DISCRETE, Protocol())


def test_a_crafted_reference_score_leaves_no_partial_log(meta_file, zoo, tmp_path):
    _set_meta(meta_file, ref_min_score="abc")
    out = tmp_path / "out.mcap"
    with leaves_unchanged(tmp_path, meta_file.parent), pytest.raises(DatasetError, match="ref_min_score"):
        evaluate(PID, Protocol(episodes=2, num_envs=1), zoo=zoo, mcap_path=out, progress=False)
    assert list(tmp_path.glob("out.mcap*")) == []


def test_a_failure_after_the_episodes_aborts_the_log(zoo, tmp_path, monkeypatch):
    import importlib

    ev = importlib.import_module("eval_harness.evaluate")  # the package exports the function

    def boom(*args):
        raise ValueError("scoring failed")

    monkeypatch.setattr(ev, "normalized_score", boom)
    out = tmp_path / "out.mcap"
    with pytest.raises(ValueError, match="scoring failed"):  # a fault, not an input: not counted
        evaluate(PID, Protocol(episodes=2, num_envs=1), zoo=zoo, mcap_path=out, progress=False)
    assert list(tmp_path.glob("out.mcap*")) == []


@pytest.mark.parametrize("name,text", [
    ("env_spec a JSON object", None),
    ("nested too deeply", "[" * 100_000 + "]" * 100_000),
])
def test_minari_assertions_and_recursion_are_dataset_errors(meta_file, name, text):
    from jumpstart_zoo.datasets.minari_io import load_dataset

    if text is None:
        doc = json.loads(meta_file.read_text())
        doc["env_spec"] = json.loads(doc["env_spec"])  # Minari asserts it is a string
        meta_file.write_text(json.dumps(doc))
    else:
        doc = json.loads(meta_file.read_text())
        meta_file.write_text(json.dumps(doc)[:-1] + ', "deep": ' + text + "}")
    with leaves_unchanged(meta_file.parent), pytest.raises(DatasetError, match="Minari cannot open it"):
        load_dataset(DISCRETE)


def test_protocol_files_not_utf8_nested_too_deeply_or_with_a_bad_name(tmp_path):
    from eval_harness.protocol import load_protocol

    binary = tmp_path / "bin.json"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with leaves_unchanged(tmp_path), pytest.raises(ProtocolError, match="valid UTF-8 JSON"):
        load_protocol(binary)
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with leaves_unchanged(tmp_path), pytest.raises(ProtocolError, match="nested too deeply"):
        load_protocol(deep)
    for name in ([1, 2], {"a": 1}, 3):
        with leaves_unchanged(tmp_path):
            with pytest.raises(ProtocolError, match="field 'name'"):
                Protocol(name=name)
            with pytest.raises(ProtocolError, match="field 'name'"):
                Protocol.from_dict({**Protocol().to_dict(), "name": name})


@pytest.mark.parametrize("content", [b"{", b"\xff\xfe", b"[1, 2]", b"[" * 100_000,
                                     json.dumps({"x": 1}).encode()])
def test_a_corrupt_references_cache_is_a_miss_and_is_rewritten(minari_dir, tmp_path, content):
    from eval_harness.references import get_references
    from jumpstart_zoo.datasets.minari_io import content_sha256, load_dataset

    cache = tmp_path / "references.json"
    cache.write_bytes(content)
    ds = load_dataset(DISCRETE)
    info = env_info(DISCRETE, Protocol(), ds)
    refs = get_references(info, ds, content_sha256(ds), cache)
    table = json.loads(cache.read_text())
    assert isinstance(table, dict) and any(v["r_random"] == refs.r_random for v in table.values()
                                           if isinstance(v, dict) and "r_random" in v)
    assert list(tmp_path.glob("*.incomplete")) == []


def test_a_mistyped_cache_entry_is_recomputed(minari_dir, tmp_path):
    from dataclasses import asdict

    from eval_harness.references import _key, get_references
    from jumpstart_zoo.datasets.minari_io import content_sha256, load_dataset

    cache = tmp_path / "references.json"
    ds = load_dataset(DISCRETE)
    info = env_info(DISCRETE, Protocol(), ds)
    good = get_references(info, ds, content_sha256(ds), cache)
    cache.write_text(json.dumps({_key(info): {**asdict(good), "r_random": "abc"}}))
    again = get_references(info, ds, content_sha256(ds), cache)
    assert again.r_random == good.r_random
    assert json.loads(cache.read_text())[_key(info)]["r_random"] == good.r_random


def test_the_logger_refuses_a_path_it_cannot_write_with_a_typed_error(tmp_path):
    from eval_harness.mcap_log import McapLogger

    afile = tmp_path / "afile"
    afile.write_text("x")
    with leaves_unchanged(tmp_path), \
            pytest.raises(McapFormatError, match=r"cannot write the log at .*afile/x\.mcap"):
        McapLogger(afile / "x.mcap", {}, {})
    with leaves_unchanged(tmp_path), pytest.raises(McapFormatError, match="cannot write the log at"):
        McapLogger(tmp_path, {}, {})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "hostile_cwd", "zoo_home"]

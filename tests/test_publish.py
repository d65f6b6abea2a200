"""Publishing is atomic, refuses bad input without touching the zoo, and loses no row."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
from conftest import CONTINUOUS, DISCRETE, artifact_folder, reweighted_run, run_python, tree_snapshot

import jumpstart_zoo as jz
from jumpstart_zoo.errors import ArtifactError, InvalidPolicyId, ManifestError, PolicyExists

IQL = ("iql", CONTINUOUS)


def _copy(run_dir, dest, **provenance_updates):
    shutil.copytree(run_dir, dest)
    if provenance_updates:
        p = json.loads((dest / "provenance.json").read_text())
        p.update(provenance_updates)
        (dest / "provenance.json").write_text(json.dumps(p))
    return dest


@pytest.fixture
def zoo(run_dirs, tmp_path):
    """A zoo with two policies already in it."""
    z = tmp_path / "zoo"
    jz.publish([run_dirs[IQL], run_dirs[("bc", DISCRETE)]], zoo=z)
    return z


def test_publish_layout_and_manifest(zoo):
    df = jz.list_policies(zoo=zoo, sort="id", ascending=True)
    assert df["policy_id"].tolist() == ["bc/demo-cartpole-scripted/seed-0",
                                        "iql/demo-invertedpendulum-expert/seed-0"]
    folder = artifact_folder(zoo, "iql/demo-invertedpendulum-expert/seed-0")
    assert folder.parent == zoo / "policies/iql/demo-invertedpendulum-expert/seed-0"
    assert sorted(p.name for p in folder.iterdir()) == ["README.md", "config.json",
                                                        "model.safetensors", "provenance.json"]
    assert not (zoo / ".staging").exists()
    card = jz.info("iql/demo-invertedpendulum-expert/seed-0", zoo=zoo)
    assert card.row["collection"] == "Demo" and card.row["backend"] == "d3rlpy"
    assert {f["name"] for f in card.files} == {"model.safetensors", "config.json", "provenance.json", "README.md"}
    from jumpstart_zoo.hashing import sha256_file

    for f in card.files:
        assert sha256_file(f["path"]) == f["sha256"]
    assert card.provenance["libraries"]["d3rlpy"] == "2.8.1"
    assert card.provenance["dataset"]["sha256"] and card.row["dataset_sha256"] == card.provenance["dataset"]["sha256"]


def test_trial_ids_and_explicit_ids(run_dirs, tmp_path):
    z = tmp_path / "zoo"
    d = _copy(run_dirs[IQL], tmp_path / "r7", trial=7, search="tpe")
    assert jz.publish(d, zoo=z) == ["iql/demo-invertedpendulum-expert/trial-7"]
    row = jz.info("iql/demo-invertedpendulum-expert/trial-7", zoo=z).row
    assert row["trial"] == 7 and row["search"] == "tpe" and row["selector_kind"] == "trial"
    assert jz.publish(run_dirs[IQL], zoo=z, policy_id="iql/demo-invertedpendulum-expert/seed-9")
    with pytest.raises(InvalidPolicyId, match="the run is iql"):
        jz.publish(run_dirs[IQL], zoo=z, policy_id="cql/demo-invertedpendulum-expert/seed-1")
    with pytest.raises(InvalidPolicyId, match="aliases"):
        jz.publish(run_dirs[IQL], zoo=z, policy_id="iql/demo-invertedpendulum-expert/best")


def _bad_inputs(run_dirs, tmp_path):
    """(callable, expected exception) pairs that must each leave the zoo untouched."""
    missing = _copy(run_dirs[IQL], tmp_path / "missing")
    (missing / "model.safetensors").unlink()
    badjson = _copy(run_dirs[IQL], tmp_path / "badjson")
    (badjson / "config.json").write_text("{not json")
    wrong_ds = _copy(run_dirs[IQL], tmp_path / "wrongds")
    p = json.loads((wrong_ds / "provenance.json").read_text())
    p["dataset"]["name"] = "hoper-expert"
    (wrong_ds / "provenance.json").write_text(json.dumps(p))
    discrete_on_cont = _copy(run_dirs[("bc", DISCRETE)], tmp_path / "mismatch")
    p = json.loads((discrete_on_cont / "provenance.json").read_text())
    p["dataset"]["name"] = CONTINUOUS
    (discrete_on_cont / "provenance.json").write_text(json.dumps(p))
    corrupt = _copy(run_dirs[IQL], tmp_path / "corrupt", trial=3)
    data = (corrupt / "model.safetensors").read_bytes()
    (corrupt / "model.safetensors").write_bytes(data[: len(data) // 2])  # truncated
    swapped = _copy(run_dirs[IQL], tmp_path / "swapped", trial=4)
    cfg = json.loads((swapped / "config.json").read_text())
    cfg["hyperparameters"]["note"] = "edited after training"
    (swapped / "config.json").write_text(json.dumps(cfg))
    bad_hp = _copy(run_dirs[IQL], tmp_path / "badhp", trial=5)
    cfg = json.loads((bad_hp / "config.json").read_text())
    cfg["hyperparameters"]["expectile"] = "high"
    (bad_hp / "config.json").write_text(json.dumps(cfg))
    return [
        (lambda z: jz.publish(missing, zoo=z), ArtifactError),
        (lambda z: jz.publish(badjson, zoo=z), ArtifactError),
        (lambda z: jz.publish(wrong_ds, zoo=z), ArtifactError),
        (lambda z: jz.publish(discrete_on_cont, zoo=z), ArtifactError),
        (lambda z: jz.publish(corrupt, zoo=z), ArtifactError),
        (lambda z: jz.publish(swapped, zoo=z), jz.IntegrityError),
        (lambda z: jz.publish(bad_hp, zoo=z, verify=False), ManifestError),
        (lambda z: jz.publish(run_dirs[IQL], zoo=z), PolicyExists),
        (lambda z: jz.publish([run_dirs[IQL], run_dirs[IQL]], zoo=z), InvalidPolicyId),
        (lambda z: jz.publish(run_dirs[("cql", CONTINUOUS)], zoo=z, aliases=["trial-1"]), InvalidPolicyId),
    ]


def test_rejected_publish_leaves_zoo_byte_for_byte_unchanged(zoo, run_dirs, tmp_path):
    before = tree_snapshot(zoo)
    for i, (call, exc) in enumerate(_bad_inputs(run_dirs, tmp_path)):
        with pytest.raises(exc):
            call(zoo)
        assert tree_snapshot(zoo) == before, (i, exc)


def test_failure_during_commit_rolls_back(zoo, run_dirs, tmp_path, monkeypatch):
    import jumpstart_zoo.registry.publish as pub

    before = tree_snapshot(zoo)

    def crash(*a, **k):
        raise OSError("simulated crash while writing the manifest")

    monkeypatch.setattr(pub.ManifestLog, "append", crash)
    with pytest.raises(OSError, match="simulated"):
        jz.publish([run_dirs[("cql", CONTINUOUS)], run_dirs[IQL]], zoo=zoo, overwrite=True)
    assert tree_snapshot(zoo) == before
    # the displaced old IQL artifact is back in place and still loads
    assert jz.load("iql/demo-invertedpendulum-expert/seed-0", zoo=zoo)


def test_killed_publisher_leaves_manifest_and_published_artifacts_intact(zoo, run_dirs):
    manifest = tree_snapshot(zoo / "manifests")
    published = {k: v for k, v in tree_snapshot(zoo).items() if not k.startswith(".staging")}
    code = f"""
import os, signal
import jumpstart_zoo as jz
import jumpstart_zoo.registry.publish as pub
import deltalake
deltalake.write_deltalake = lambda *a, **k: os.kill(os.getpid(), signal.SIGKILL)
jz.publish([{str(run_dirs[("cql", CONTINUOUS)])!r}], zoo={str(zoo)!r})
"""
    proc = run_python(code)
    assert proc.returncode == -9
    assert tree_snapshot(zoo / "manifests") == manifest
    now = tree_snapshot(zoo)
    for k, v in published.items():
        assert now[k] == v
    with pytest.raises(jz.PolicyNotFound):
        jz.load("cql/demo-invertedpendulum-expert/seed-0", zoo=zoo)
    # the next publish clears the dead publisher's leftovers and succeeds
    jz.publish([run_dirs[("cql", CONTINUOUS)]], zoo=zoo)
    assert jz.load("cql/demo-invertedpendulum-expert/seed-0", zoo=zoo)
    assert not (zoo / ".staging").exists()


_WORKER = r"""
import sys, jumpstart_zoo as jz
zoo, first = sys.argv[1], int(sys.argv[2])
dirs = sys.argv[3:]
for d in dirs:
    jz.publish(d, zoo=zoo, verify=False)
print("done", len(dirs))
"""


def test_two_processes_publishing_fifty_each_lose_no_row(trained, tmp_path):
    from jumpstart_zoo.train.d3rlpy_run import export_run

    run = trained[IQL]
    dirs = [str(export_run(run, tmp_path / "runs" / f"t{i}", trial=i)) for i in range(100)]
    zoo = tmp_path / "zoo"
    procs = [subprocess.Popen([sys.executable, "-c", _WORKER, str(zoo), str(k * 50),
                               *dirs[k * 50:(k + 1) * 50]], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for k in range(2)]
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
    df = jz.list_policies(zoo=zoo)
    assert len(df) == 100
    assert sorted(df["trial"].astype(int)) == list(range(100))
    assert not (zoo / ".staging").exists()


def test_aliases_move_and_best_resolves(run_dirs, tmp_path):
    z = tmp_path / "zoo"
    def ev(score):
        return {"normalized_score": score, "return_mean": 100 * score, "return_std": 1.0,
                "protocol_id": "p"}

    a = _copy(run_dirs[IQL], tmp_path / "a", trial=0, evaluation=ev(0.3))
    b = _copy(run_dirs[IQL], tmp_path / "b", trial=1, evaluation=ev(0.8))
    c = _copy(run_dirs[IQL], tmp_path / "c", trial=2)
    jz.publish([a, b, c], zoo=z)
    reg = jz.Registry(z)
    assert reg.resolve("iql/demo-invertedpendulum-expert/best")["policy_id"].endswith("trial-1")
    with pytest.raises(jz.PolicyNotFound, match="alias 'p95'"):
        reg.resolve("iql/demo-invertedpendulum-expert/p95")
    d = _copy(run_dirs[IQL], tmp_path / "d", trial=3)
    jz.publish(d, zoo=z, aliases=["best", "p95"])
    assert reg.resolve("iql/demo-invertedpendulum-expert/best")["policy_id"].endswith("trial-3")
    jz.publish(run_dirs[IQL], zoo=z, aliases=["p95"])
    assert reg.resolve("iql/demo-invertedpendulum-expert/p95")["policy_id"].endswith("seed-0")
    rows = jz.list_policies(zoo=z, sort="trial", ascending=True)
    assert [list(x) for x in rows["aliases"]] == [[], [], [], ["best"], ["p95"]]
    info = jz.info("iql/demo-invertedpendulum-expert/best", zoo=z)
    assert info.policy_id.endswith("trial-3") and info.requested.endswith("/best")


def test_overwrite_replaces(zoo, run_dirs, tmp_path):
    """Different bytes under the same id: the manifest and the loaded weights are the new ones."""
    from jumpstart_zoo.hashing import sha256_file

    pid = "iql/demo-invertedpendulum-expert/seed-0"
    obs = np.full((2, 4), 0.3, dtype=np.float32)
    old_row, old_act = jz.info(pid, zoo=zoo).row, jz.load(pid, zoo=zoo).act(obs)
    new_dir = reweighted_run(run_dirs[IQL], tmp_path / "new", 2.0)
    jz.publish(new_dir, zoo=zoo, overwrite=True)
    assert len(jz.list_policies(zoo=zoo)) == 2
    row = jz.info(pid, zoo=zoo).row
    assert row["model_sha256"] == sha256_file(new_dir / "model.safetensors") != old_row["model_sha256"]
    assert not np.allclose(jz.load(pid, zoo=zoo).act(obs), old_act)


def test_model_card_parses_with_huggingface_hub(zoo, run_dirs, tmp_path):
    from huggingface_hub import ModelCard

    text = jz.Registry(zoo).card("iql/demo-invertedpendulum-expert/seed-0")
    card = ModelCard(text)
    assert card.data.library_name == "jumpstart-zoo"
    assert card.data.datasets == ["jumpstart-demo/invertedpendulum/expert-v0"]
    assert "iql" in card.data.tags and card.data.eval_results is None
    ev = _copy(run_dirs[IQL], tmp_path / "ev", trial=11,
               evaluation={"normalized_score": 0.75, "return_mean": 45.0, "return_std": 2.0,
                           "protocol_id": "study-v1", "returns": [44.0, 46.0]})
    jz.publish(ev, zoo=zoo)
    card = ModelCard(jz.Registry(zoo).card("iql/demo-invertedpendulum-expert/trial-11"))
    [res] = [r for r in card.data.eval_results if r.metric_type == "normalized_score"]
    assert res.metric_value == 0.75 and res.dataset_type == "jumpstart-demo/invertedpendulum/expert-v0"
    row = jz.info("iql/demo-invertedpendulum-expert/trial-11", zoo=zoo).row
    assert row["normalized_score"] == 0.75 and row["n_episodes"] == 2 and row["protocol_id"] == "study-v1"


def test_no_pickle_on_the_load_path(zoo, monkeypatch):
    import pickle

    import torch

    def refuse(*a, **k):
        raise AssertionError("unpickling on the load path")

    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    jz.Registry(zoo).load("iql/demo-invertedpendulum-expert/seed-0").act(np.zeros((1, 4)))

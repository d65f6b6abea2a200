"""Any changed byte in a published file → IntegrityError naming the file; nothing loads."""

import json
import re

import numpy as np
import pytest
from conftest import CONTINUOUS, artifact_folder

import jumpstart_zoo as jz
from jumpstart_zoo.errors import ArtifactError, IntegrityError

PID = "iql/demo-invertedpendulum-expert/seed-0"


@pytest.fixture
def zoo(run_dirs, tmp_path):
    z = tmp_path / "zoo"
    jz.publish(run_dirs[("iql", CONTINUOUS)], zoo=z)
    return z


def _folder(zoo):
    return artifact_folder(zoo, "iql/demo-invertedpendulum-expert/seed-0")


@pytest.mark.parametrize("name, offset", [
    ("model.safetensors", -1), ("model.safetensors", 100), ("config.json", 10),
])
def test_tampered_file_is_refused(zoo, name, offset):
    path = _folder(zoo) / name
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(IntegrityError, match=name.replace(".", r"\.")) as ei:
        jz.load(PID, zoo=zoo)
    assert ei.value.path.endswith(name)
    assert isinstance(ei.value, ValueError)


def test_tampered_provenance_and_card_refused_by_info_and_card(zoo):
    (_folder(zoo) / "provenance.json").write_text(
        (_folder(zoo) / "provenance.json").read_text().replace('"seed": 0', '"seed": 1'))
    with pytest.raises(IntegrityError, match="provenance.json"):
        jz.info(PID, zoo=zoo)
    (_folder(zoo) / "README.md").write_text("# hijacked\n")
    with pytest.raises(IntegrityError, match="README.md"):
        jz.Registry(zoo).card(PID)


def test_weights_swapped_with_consistent_manifest_still_caught(zoo, run_dirs):
    """Replace config.json and fix the manifest hash: the safetensors header still disagrees."""
    import pyarrow as pa
    from manifest_forge import forge, zoo_rows

    from jumpstart_zoo.artifacts.layout import artifact_path
    from jumpstart_zoo.hashing import sha256_file

    cfg_path = _folder(zoo) / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["hyperparameters"]["forged"] = True
    cfg_path.write_text(json.dumps(cfg))
    t = zoo_rows(zoo)
    i = t.column_names.index("config_sha256")
    t = t.set_column(i, "config_sha256", pa.array([sha256_file(cfg_path)] * t.num_rows))
    j = t.column_names.index("config_size")
    t = t.set_column(j, "config_size", pa.array([cfg_path.stat().st_size] * t.num_rows, pa.int64()))
    # a careful forger also moves the folder to the digest of the new hashes
    row = {k: t.column(k)[0].as_py() for k in t.column_names}
    new_path = artifact_path(PID, {s: row[f"{s}_sha256"] for s in ("model", "config", "provenance", "card")})
    (zoo / row["artifact_path"]).rename(zoo / new_path)
    k = t.column_names.index("artifact_path")
    t = t.set_column(k, "artifact_path", pa.array([new_path]))
    forge(zoo, t)
    with pytest.raises(IntegrityError, match="header records config sha256"):
        jz.load(PID, zoo=zoo)


def test_missing_file(zoo):
    (_folder(zoo) / "model.safetensors").unlink()
    with pytest.raises(ArtifactError, match="missing"):
        jz.load(PID, zoo=zoo)


def test_untampered_loads(zoo):
    assert jz.load(PID, zoo=zoo).act(np.zeros((2, 4))).shape == (2, 1)


def test_info_verifies_every_listed_file_and_marks_the_one_that_fails(zoo):
    """info() reads every listed file (bounded by its manifest size): a tampered, missing or
    symlinked weights file does not hide behind the manifest's hash; info still returns."""
    card = jz.info(PID, zoo=zoo)
    assert [f["name"] for f in card.files] == ["model.safetensors", "config.json",
                                               "provenance.json", "README.md"]
    assert all(f["verified"] and f["problem"] is None for f in card.files)
    model = _folder(zoo) / "model.safetensors"
    good = model.read_bytes()
    data = bytearray(good)
    data[-1] ^= 0x01
    outside = zoo.parent / "elsewhere.safetensors"
    outside.write_bytes(good)
    for how, change, problem in [
            ("tampered", lambda: model.write_bytes(bytes(data)),
             r"IntegrityError: integrity check failed for .*model\.safetensors: sha256 is "),
            ("missing", model.unlink, r"ArtifactError: .*model\.safetensors.*missing"),
            ("symlinked", lambda: (model.unlink(), model.symlink_to(outside)),
             "ArtifactError: .*never symlinks")]:
        if model.exists() or model.is_symlink():
            model.unlink()
        model.write_bytes(good)
        change()
        card = jz.info(PID, zoo=zoo)
        status = {f["name"]: (f["verified"], f["problem"]) for f in card.files}
        assert status["model.safetensors"][0] is False, how
        assert re.search(problem, status["model.safetensors"][1]), (how, status)
        assert all(ok for name, (ok, _) in status.items() if name != "model.safetensors"), how
        with pytest.raises((IntegrityError, ArtifactError)):
            jz.load(PID, zoo=zoo)


def test_cli_info_shows_each_files_verification(zoo):
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).with_name("jumpstart-zoo"))
    ok = subprocess.run([exe, "info", PID, "--zoo", str(zoo), "--json"], capture_output=True,
                        text=True, timeout=120)
    assert ok.returncode == 0 and all(f["verified"] for f in json.loads(ok.stdout)["files"])
    card = _folder(zoo) / "README.md"
    text = card.read_bytes()
    assert b"#" in text
    card.write_bytes(text.replace(b"#", b"!", 1))  # same size, other bytes
    shown = subprocess.run([exe, "info", PID, "--zoo", str(zoo)], capture_output=True,
                           text=True, timeout=120, env={**__import__("os").environ,
                                                        "COLUMNS": "200"})
    assert shown.returncode == 0, shown.stderr
    assert "verified" in shown.stdout and "NO" in shown.stdout
    assert re.search(r"warning: README\.md failed verification: IntegrityError", shown.stdout)
    doc = json.loads(subprocess.run([exe, "info", PID, "--zoo", str(zoo), "--json"],
                                    capture_output=True, text=True, timeout=120).stdout)
    [readme] = [f for f in doc["files"] if f["name"] == "README.md"]
    assert readme["verified"] is False and readme["problem"].startswith("IntegrityError")

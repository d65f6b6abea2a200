"""The hf:// registry path, tested offline on a cache laid out as huggingface_hub documents."""

import json

import pytest
from conftest import CONTINUOUS, DISCRETE, artifact_folder, reweighted_run, run_python
from hf_cache import mirror_zoo

import jumpstart_zoo as jz

REPO = "jumpstart/demo-zoo"
COMMIT_V1 = "1" * 40
COMMIT_MAIN = "2" * 40

_CHECK = r"""
import json, sys
import numpy as np
import jumpstart_zoo as jz
from jumpstart_zoo import errors
out = {}
zoo = "hf://jumpstart/demo-zoo"
out["main"] = sorted(jz.list_policies(zoo=zoo)["policy_id"])
out["v1"] = sorted(jz.list_policies(zoo=zoo, revision="v1")["policy_id"])
p = jz.load("iql/demo-invertedpendulum-expert/seed-0", zoo=zoo)
out["act"] = p.act(np.full((2, 4), 0.1, dtype=np.float32)).tolist()
p1 = jz.load("iql/demo-invertedpendulum-expert/seed-0@v1", zoo=zoo)
out["act_v1"] = p1.act(np.full((2, 4), 0.1, dtype=np.float32)).tolist()
out["info_zoo"] = jz.info("bc/demo-cartpole-scripted/seed-0", zoo=zoo).zoo
for name, call in {
    "missing_policy_v1": lambda: jz.load("bc/demo-cartpole-scripted/seed-0@v1", zoo=zoo),
    "unknown_revision": lambda: jz.list_policies(zoo=zoo, revision="v9"),
    "unknown_repo": lambda: jz.list_policies(zoo="hf://nobody/nothing"),
    "conflicting_revision": lambda: jz.load("bc/demo-cartpole-scripted/seed-0@v1", zoo=zoo, revision="main"),
}.items():
    try:
        call()
        out[name] = "no error"
    except errors.JumpStartZooError as e:
        out[name] = [type(e).__name__, str(e)]
json.dump(out, open(sys.argv[1], "w"))
"""


@pytest.fixture
def hf_cache(run_dirs, tmp_path):
    """Revision v1 and main hold different weights for the same iql id."""
    v1 = tmp_path / "zoo_v1"
    jz.publish(reweighted_run(run_dirs[("iql", CONTINUOUS)], tmp_path / "iql_v1", 0.5), zoo=v1)
    main = tmp_path / "zoo_main"
    jz.publish([run_dirs[("iql", CONTINUOUS)], run_dirs[("bc", DISCRETE)]], zoo=main)
    cache = tmp_path / "hf_cache"
    mirror_zoo(v1, cache, REPO, COMMIT_V1, ["v1"])
    mirror_zoo(main, cache, REPO, COMMIT_MAIN, ["main"])
    return cache


def _run(cache, tmp_path):
    proc = run_python(_CHECK, args=[str(tmp_path / "out.json")],
                      env={"HF_HUB_CACHE": str(cache), "HF_HUB_OFFLINE": "1"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((tmp_path / "out.json").read_text())


def test_hf_zoo_offline_from_cache(hf_cache, tmp_path, run_dirs):
    out = _run(hf_cache, tmp_path)
    assert out["main"] == ["bc/demo-cartpole-scripted/seed-0", "iql/demo-invertedpendulum-expert/seed-0"]
    assert out["v1"] == ["iql/demo-invertedpendulum-expert/seed-0"]
    local = jz.load("iql/demo-invertedpendulum-expert/seed-0", zoo=tmp_path / "zoo_main")
    import numpy as np

    obs = np.full((2, 4), 0.1, dtype=np.float32)
    assert out["act"] == local.act(obs).tolist()
    # the artifact files are pinned to the revision too, not only the manifest
    local_v1 = jz.load("iql/demo-invertedpendulum-expert/seed-0", zoo=tmp_path / "zoo_v1")
    assert out["act_v1"] == local_v1.act(obs).tolist() and out["act_v1"] != out["act"]
    assert out["info_zoo"] == "hf://jumpstart/demo-zoo"
    assert out["missing_policy_v1"][0] == "PolicyNotFound"
    assert out["unknown_revision"][0] == "ZooNotFound" and "v9" in out["unknown_revision"][1]
    assert out["unknown_repo"][0] == "ZooNotFound"
    assert out["conflicting_revision"][0] == "InvalidPolicyId"


def test_tampered_blob_in_hf_cache_is_refused(hf_cache, tmp_path):
    from jumpstart_zoo.hashing import sha256_file

    repo = hf_cache / "models--jumpstart--demo-zoo"
    rel = str(artifact_folder(tmp_path / "zoo_main", "iql/demo-invertedpendulum-expert/seed-0")
              .relative_to(tmp_path / "zoo_main") / "model.safetensors")
    target = repo / "snapshots" / COMMIT_MAIN / rel
    blob = target.resolve()
    assert blob.name == sha256_file(blob)
    data = bytearray(blob.read_bytes())
    data[-1] ^= 1
    blob.write_bytes(bytes(data))
    proc = run_python("import jumpstart_zoo as jz; jz.load('iql/demo-invertedpendulum-expert/seed-0', zoo='hf://jumpstart/demo-zoo')",
                      env={"HF_HUB_CACHE": str(hf_cache), "HF_HUB_OFFLINE": "1"})
    assert proc.returncode != 0
    assert "IntegrityError" in proc.stderr and "model.safetensors" in proc.stderr


def test_hf_zoo_is_read_only(run_dirs):
    with pytest.raises(jz.JumpStartZooError, match="read-only"):
        jz.publish(run_dirs[("iql", CONTINUOUS)], zoo="hf://jumpstart/demo-zoo")

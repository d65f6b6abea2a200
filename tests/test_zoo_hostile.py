"""A zoo's manifest and folders are hostile until checked: crafted rows, symlinks, sizes, races.

Each attack crafts the bad file itself, runs the public API, and checks the typed error and
that nothing outside the zoo was read (no outside sha256 in any message) or changed.
"""

import json
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest
from conftest import CONTINUOUS, DISCRETE, ROOT, artifact_folder, reweighted_run, tree_snapshot

import jumpstart_zoo as jz
from jumpstart_zoo.errors import ArtifactError, IntegrityError, ManifestError, PolicyExists
from jumpstart_zoo.hashing import sha256_file
from jumpstart_zoo.manifest.store import MANIFEST_RELPATH, read_manifest, write_manifest_atomic

PID = f"iql/{CONTINUOUS}/seed-0"


@pytest.fixture
def zoo(run_dirs, tmp_path):
    z = tmp_path / "zoo"
    jz.publish([run_dirs[("iql", CONTINUOUS)], run_dirs[("bc", DISCRETE)]], zoo=z)
    return z


def _rewrite(zoo, column, fn):
    """Write the zoo's manifest back with ``column`` replaced by ``fn(old values)`` (a forger's edit)."""
    table = read_manifest(zoo / MANIFEST_RELPATH)
    field = table.schema.field(column)
    values = fn(table.column(column).to_pylist())
    table = table.set_column(table.column_names.index(column), field, pa.array(values, field.type))
    write_manifest_atomic(table, zoo / MANIFEST_RELPATH)


def _first(v):
    return lambda values: [v] + values[1:]


def _iql_index(zoo):
    return read_manifest(zoo / MANIFEST_RELPATH).column("policy_id").to_pylist().index(PID)


def _calls(zoo):
    return [lambda: jz.load(PID, zoo=zoo), lambda: jz.info(PID, zoo=zoo),
            lambda: jz.list_policies(zoo=zoo)]


ROW_ATTACKS = [
    ("artifact_path", lambda i: (lambda vs: [("../../outside/pol" if k == i else v)
                                             for k, v in enumerate(vs)]), "artifact_path"),
    ("artifact_path", lambda i: (lambda vs: [("/etc" if k == i else v) for k, v in enumerate(vs)]),
     "artifact_path"),
    ("model_sha256", lambda i: (lambda vs: [("zz" if k == i else v) for k, v in enumerate(vs)]),
     "model_sha256"),
    ("model_size", lambda i: (lambda vs: [(-5 if k == i else v) for k, v in enumerate(vs)]),
     "model_size"),
    ("status", lambda i: (lambda vs: [("pwned" if k == i else v) for k, v in enumerate(vs)]),
     "status"),
    ("policy_id", lambda i: (lambda vs: [vs[1 - i]] * 2), "policy_id"),  # duplicate / mismatch
    ("aliases", lambda i: (lambda vs: [(["../evil"] if k == i else v) for k, v in enumerate(vs)]),
     "aliases"),
    ("dataset", lambda i: (lambda vs: [("nope-dataset" if k == i else v) for k, v in enumerate(vs)]),
     "policy_id|dataset"),
]


@pytest.mark.parametrize(("column", "make", "named"), ROW_ATTACKS,
                         ids=[f"{c}-{k}" for k, (c, _, _) in enumerate(ROW_ATTACKS)])
def test_crafted_manifest_row_is_refused_on_every_read(zoo, tmp_path, column, make, named):
    outside = tmp_path / "outside" / "pol"
    outside.mkdir(parents=True)
    (outside / "model.safetensors").write_bytes(b"outside secret bytes")
    _rewrite(zoo, column, make(_iql_index(zoo)))
    before = tree_snapshot(zoo)
    for call in _calls(zoo):
        with pytest.raises(ManifestError, match=named) as ei:
            call()
        assert sha256_file(outside / "model.safetensors") not in str(ei.value)
    assert tree_snapshot(zoo) == before


def test_well_shaped_path_with_a_wrong_digest_is_refused_before_reading(zoo):
    i = _iql_index(zoo)
    _rewrite(zoo, "artifact_path", lambda vs: [(f"policies/{PID}/{'0' * 32}" if k == i else v)
                                               for k, v in enumerate(vs)])
    with pytest.raises(ManifestError, match="content-addressed folder"):
        jz.load(PID, zoo=zoo)
    assert len(jz.list_policies(zoo=zoo)) == 2  # the shape is valid; only use is refused


def test_symlinked_model_to_dev_zero_is_refused_without_reading(zoo):
    model = artifact_folder(zoo, PID) / "model.safetensors"
    model.unlink()
    model.symlink_to("/dev/zero")
    with pytest.raises(ArtifactError, match="symlink"):
        jz.load(PID, zoo=zoo)


def test_symlinked_folder_to_an_identical_copy_outside_is_refused(zoo, tmp_path):
    import shutil

    folder = artifact_folder(zoo, PID)
    copy = tmp_path / "elsewhere"
    shutil.copytree(folder, copy)
    shutil.rmtree(folder)
    folder.symlink_to(copy, target_is_directory=True)
    with pytest.raises(ArtifactError, match="never cross a symlink"):
        jz.load(PID, zoo=zoo)


def test_grown_file_is_refused_by_size_before_hashing(zoo):
    model = artifact_folder(zoo, PID) / "model.safetensors"
    with open(model, "ab") as f:
        f.write(b"\0" * 4096)
    with pytest.raises(IntegrityError, match="size is"):
        jz.load(PID, zoo=zoo)


def test_malformed_schema_version_is_one_typed_error(zoo):
    import pyarrow.parquet as pq

    path = zoo / MANIFEST_RELPATH
    table = pq.read_table(path)
    meta = dict(table.schema.metadata)
    meta[b"jumpstart_zoo.schema_version"] = b"one"
    pq.write_table(table.replace_schema_metadata(meta), path)
    with pytest.raises(ManifestError, match="malformed manifest schema_version 'one'"):
        jz.list_policies(zoo=zoo)


def test_hf_snapshot_link_outside_blobs_is_refused(zoo, tmp_path, monkeypatch):
    from hf_cache import mirror_zoo

    cache = tmp_path / "hf_cache"
    repo = mirror_zoo(zoo, cache, "jumpstart/evil", "3" * 40, ["main"])
    rel = artifact_folder(zoo, PID).relative_to(zoo) / "model.safetensors"
    link = repo / "snapshots" / ("3" * 40) / rel
    secret = tmp_path / "secret.bin"
    secret.write_bytes((zoo / rel).read_bytes())  # same bytes, same size: only the link is wrong
    link.unlink()
    link.symlink_to(secret)
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    with pytest.raises(ArtifactError, match="outside the snapshot's blobs"):
        jz.load(PID, zoo="hf://jumpstart/evil")


# -- publishing never destroys what it replaces -------------------------------------------------

def test_overwrite_writes_a_new_folder_and_collects_the_old(zoo, run_dirs, tmp_path):
    old = jz.info(PID, zoo=zoo)
    obs = np.full((3, 4), 0.2, dtype=np.float32)
    before = jz.load(PID, zoo=zoo).act(obs)
    new_dir = reweighted_run(run_dirs[("iql", CONTINUOUS)], tmp_path / "new", 1.7)
    with pytest.raises(PolicyExists):
        jz.publish(new_dir, zoo=zoo)
    jz.publish(new_dir, zoo=zoo, overwrite=True)
    new = jz.info(PID, zoo=zoo)
    assert new.row["model_sha256"] != old.row["model_sha256"]
    assert new.row["artifact_path"] != old.row["artifact_path"]
    assert not (zoo / old.row["artifact_path"]).exists()
    assert (zoo / new.row["artifact_path"] / "model.safetensors").read_bytes() == \
        (new_dir / "model.safetensors").read_bytes()
    assert not np.allclose(jz.load(PID, zoo=zoo).act(obs), before)
    assert len(jz.list_policies(zoo=zoo)) == 2


def test_failed_staging_leaves_nothing(zoo, run_dirs, monkeypatch):
    import jumpstart_zoo.registry.publish as pub

    before = tree_snapshot(zoo)

    def broken(*a, **k):
        raise OSError("disk full while rendering the card")

    monkeypatch.setattr(pub, "render_card", broken)
    with pytest.raises(OSError, match="disk full"):
        jz.publish(run_dirs[("cql", CONTINUOUS)], zoo=zoo)
    assert tree_snapshot(zoo) == before and not (zoo / ".staging").exists()


_CRASH_AT = r"""
import os, shutil, signal, sys
n = int(sys.argv[1])
count = [0]
def killing(fn):
    def wrapped(*a, **k):
        count[0] += 1
        if count[0] == n:
            os.kill(os.getpid(), signal.SIGKILL)
        return fn(*a, **k)
    return wrapped
import jumpstart_zoo as jz
for mod, name in ((os, "replace"), (os, "rename"), (os, "rmdir"), (os, "unlink"), (os, "mkdir"),
                  (os, "fsync"), (shutil, "rmtree"), (shutil, "copyfile")):
    setattr(mod, name, killing(getattr(mod, name)))
jz.publish(sys.argv[3], zoo=sys.argv[2], overwrite=True, verify=False)
print("steps", count[0])
"""


@pytest.mark.slow
def test_sigkill_at_every_step_of_an_overwrite_keeps_a_loadable_policy(zoo, run_dirs, tmp_path):
    old = jz.info(PID, zoo=zoo).row
    new_dir = reweighted_run(run_dirs[("iql", CONTINUOUS)], tmp_path / "new", 1.3)
    new_model = sha256_file(new_dir / "model.safetensors")
    n, outcomes = 1, []
    while True:
        proc = subprocess.run([sys.executable, "-c", _CRASH_AT, str(n), str(zoo), str(new_dir)],
                              capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert proc.returncode in (0, -9), proc.stderr[-2000:]
        row = jz.info(PID, zoo=zoo).row   # loads, verified, after every kill
        jz.load(PID, zoo=zoo)
        assert row["model_sha256"] in (old["model_sha256"], new_model)
        if row["model_sha256"] == old["model_sha256"]:
            assert row["artifact_path"] == old["artifact_path"]
        outcomes.append(row["model_sha256"] == new_model)
        if proc.returncode == 0:
            break
        # undo a completed commit so the next kill point also starts from the old version
        if outcomes[-1]:
            jz.publish(run_dirs[("iql", CONTINUOUS)], zoo=zoo, overwrite=True)
        n += 1
    assert n > 5 and not outcomes[0] and outcomes[-1]  # early kills keep old, the full run commits
    print(f"kill points: {n - 1}, of which {sum(outcomes[:-1])} after the commit")
    from jumpstart_zoo.registry.publish import collect_garbage

    collect_garbage(zoo)
    listed = {r for r in read_manifest(zoo / MANIFEST_RELPATH).column("artifact_path").to_pylist()}
    on_disk = {str(p.relative_to(zoo)) for p in (zoo / "policies").glob("*/*/*/*")}
    assert on_disk == listed and not (zoo / ".staging").exists()


_READER = r"""
import json, sys, time
import jumpstart_zoo as jz
from jumpstart_zoo.manifest.store import read_manifest
zoo, pid, stop, mode = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4]
import os
n, errors = 0, []
target = 600 if mode == "manifest" else 50
while not os.path.exists(stop) or n < target:
    try:
        if mode == "info":
            jz.info(pid, zoo=zoo)
        else:
            read_manifest(zoo + "/manifests/policies.parquet")
    except Exception as e:
        errors.append(f"{type(e).__name__}: {e}"[:300])
    n += 1
    if n >= 5000:
        break
print(json.dumps({"reads": n, "errors": errors[:5], "n_errors": len(errors)}))
"""


def _readers(zoo, mode, stop, k=2):
    return [subprocess.Popen([sys.executable, "-c", _READER, str(zoo), PID, str(stop), mode],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
            for _ in range(k)]


def _collect_readers(procs):
    total, errors = 0, []
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-2000:]
        doc = json.loads(out.strip().splitlines()[-1])
        total += doc["reads"]
        errors += doc["errors"] if doc["n_errors"] else []
    return total, errors


@pytest.mark.slow
def test_readers_during_twenty_overwrites_see_no_error(zoo, run_dirs, tmp_path):
    versions = [reweighted_run(run_dirs[("iql", CONTINUOUS)], tmp_path / f"v{i}", 1 + 0.1 * i)
                for i in range(2)]
    stop = tmp_path / "stop"
    procs = _readers(zoo, "info", stop)
    import time

    time.sleep(3)  # let the readers import and start reading
    for i in range(20):
        jz.publish(versions[i % 2], zoo=zoo, overwrite=True, verify=False)
    stop.touch()
    total, errors = _collect_readers(procs)
    print(f"reads during 20 overwrites: {total}, errors: {len(errors)}")
    assert errors == [] and total >= 1000, (total, errors)


def test_manifest_replaced_in_a_loop_is_never_read_torn(zoo, tmp_path):
    """Readers in other processes, a writer replacing the manifest in a loop: 0 torn reads."""
    import time

    table = read_manifest(zoo / MANIFEST_RELPATH)
    other = table.slice(0, 1)
    stop = tmp_path / "stop"
    stop.touch()  # readers stop by count (600 each), not by signal
    procs = _readers(zoo, "manifest", stop, k=2)
    deadline, writes = time.time() + 300, 0
    while time.time() < deadline and any(p.poll() is None for p in procs):
        write_manifest_atomic(other if writes % 2 else table, zoo / MANIFEST_RELPATH)
        writes += 1
    total, errors = _collect_readers(procs)
    print(f"manifest reads: {total} during {writes} replacements, errors: {len(errors)}")
    assert errors == [] and total >= 1000 and writes > 20, (total, writes, errors)

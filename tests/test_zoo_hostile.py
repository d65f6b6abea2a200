"""A zoo's manifest and folders are hostile until checked: crafted rows, symlinks, sizes, races.

Each attack crafts the bad file itself, runs the public API, and checks the typed error and
that nothing outside the zoo was read (no outside sha256 in any message) and that the zoo, the
home folder and the working directory are unchanged (``conftest.leaves_unchanged``).
"""

import json
import os
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest
from conftest import (
    CONTINUOUS,
    DISCRETE,
    ROOT,
    artifact_folder,
    leaves_unchanged,
    reweighted_run,
    run_python,
    tree_snapshot,
)
from manifest_forge import forge, to_legacy, zoo_rows

import jumpstart_zoo as jz
from jumpstart_zoo.errors import ArtifactError, IntegrityError, ManifestError, PolicyExists
from jumpstart_zoo.hashing import sha256_file
from jumpstart_zoo.manifest.store import MANIFEST_RELPATH, write_manifest_atomic

PID = f"iql/{CONTINUOUS}/seed-0"


@pytest.fixture
def zoo(run_dirs, tmp_path):
    z = tmp_path / "zoo"
    jz.publish([run_dirs[("iql", CONTINUOUS)], run_dirs[("bc", DISCRETE)]], zoo=z)
    return z


def _rewrite(zoo, column, fn):
    """Write the zoo's manifest back with ``column`` replaced by ``fn(old values)`` (a forger's edit)."""
    table = zoo_rows(zoo)
    field = table.schema.field(column)
    values = fn(table.column(column).to_pylist())
    table = table.set_column(table.column_names.index(column), field, pa.array(values, field.type))
    forge(zoo, table)


def _first(v):
    return lambda values: [v] + values[1:]


def _iql_index(zoo):
    return zoo_rows(zoo).column("policy_id").to_pylist().index(PID)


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
    with leaves_unchanged(zoo, outside):
        for call in _calls(zoo):
            with pytest.raises(ManifestError, match=named) as ei:
                call()
            assert sha256_file(outside / "model.safetensors") not in str(ei.value)


def test_well_shaped_path_with_a_wrong_digest_is_refused_before_reading(zoo):
    i = _iql_index(zoo)
    _rewrite(zoo, "artifact_path", lambda vs: [(f"policies/{PID}/{'0' * 32}" if k == i else v)
                                               for k, v in enumerate(vs)])
    with leaves_unchanged(zoo), pytest.raises(ManifestError, match="content-addressed folder"):
        jz.load(PID, zoo=zoo)
    assert len(jz.list_policies(zoo=zoo)) == 2  # the shape is valid; only use is refused


def test_symlinked_model_to_dev_zero_is_refused_without_reading(zoo):
    model = artifact_folder(zoo, PID) / "model.safetensors"
    model.unlink()
    model.symlink_to("/dev/zero")
    with leaves_unchanged(zoo), pytest.raises(ArtifactError, match="symlink"):
        jz.load(PID, zoo=zoo)


def test_symlinked_folder_to_an_identical_copy_outside_is_refused(zoo, tmp_path):
    import shutil

    folder = artifact_folder(zoo, PID)
    copy = tmp_path / "elsewhere"
    shutil.copytree(folder, copy)
    shutil.rmtree(folder)
    folder.symlink_to(copy, target_is_directory=True)
    with leaves_unchanged(zoo, copy), pytest.raises(ArtifactError, match="never cross a symlink"):
        jz.load(PID, zoo=zoo)


def test_grown_file_is_refused_by_size_before_hashing(zoo):
    model = artifact_folder(zoo, PID) / "model.safetensors"
    with open(model, "ab") as f:
        f.write(b"\0" * 4096)
    with leaves_unchanged(zoo), pytest.raises(IntegrityError, match="size is"):
        jz.load(PID, zoo=zoo)


def test_malformed_schema_version_is_one_typed_error(zoo):
    import pyarrow.parquet as pq

    path = to_legacy(zoo)  # the one-file manifest (and hf:// snapshot) reader
    table = pq.read_table(path)
    meta = dict(table.schema.metadata)
    meta[b"jumpstart_zoo.schema_version"] = b"one"
    pq.write_table(table.replace_schema_metadata(meta), path)
    with leaves_unchanged(zoo), \
            pytest.raises(ManifestError, match="malformed manifest schema_version 'one'"):
        jz.list_policies(zoo=zoo)


def test_hf_snapshot_link_outside_blobs_is_refused(zoo, tmp_path):
    from hf_cache import mirror_zoo

    cache = tmp_path / "hf_cache"
    repo = mirror_zoo(zoo, cache, "jumpstart/evil", "3" * 40, ["main"])
    rel = artifact_folder(zoo, PID).relative_to(zoo) / "model.safetensors"
    link = repo / "snapshots" / ("3" * 40) / rel
    secret = tmp_path / "secret.bin"
    secret.write_bytes((zoo / rel).read_bytes())  # same bytes, same size: only the link is wrong
    link.unlink()
    link.symlink_to(secret)
    # huggingface_hub reads HF_HUB_CACHE once, at import: load in a fresh interpreter
    code = (f"import jumpstart_zoo as jz\ntry:\n    jz.load({PID!r}, zoo='hf://jumpstart/evil')\n"
            "except jz.JumpStartZooError as e:\n    print(type(e).__name__, e)\n")
    with leaves_unchanged(zoo, cache, secret) as cwd:
        proc = run_python(code, env={"HF_HUB_CACHE": str(cache), "HF_HUB_OFFLINE": "1"}, cwd=cwd)
    assert proc.stdout.startswith("ArtifactError") and "outside the snapshot's blobs" in proc.stdout, \
        (proc.stdout, proc.stderr[-2000:])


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
import os, shutil, signal, sys, time
mode, arg, zoo, run = sys.argv[1:5]
parent = os.getpid()
if mode != "op":  # a killer process, forked first; on the go byte (the Delta commit entered):
    table = os.path.join(zoo, "manifests", "policies.delta")
    log = os.path.join(table, "_delta_log")
    go_r, go_w = os.pipe()
    if os.fork() == 0:
        os.close(go_w)
        target = f"{max(int(f[:20]) for f in os.listdir(log) if f[:20].isdigit()) + 1:020d}.json"
        data = {f for f in os.listdir(table) if f.endswith(".parquet")}
        if os.read(go_r, 1):
            if mode == "delay":  # after a fixed delay
                time.sleep(float(arg))
            deadline = time.monotonic() + 60
            while mode != "delay" and time.monotonic() < deadline:  # or as soon as delta-rs has
                if mode == "on-log" and os.path.exists(os.path.join(log, target)):
                    break  # ... written the commit's log entry (the commit point)
                if mode == "on-data" and any(f.endswith(".parquet") and f not in data
                                             for f in os.listdir(table)):
                    break  # ... written the new data file (before the log entry)
            if os.getppid() == parent:  # not a reused pid: the publisher is still running
                os.kill(parent, signal.SIGKILL)
        os._exit(0)
    os.close(go_r)
count = [0]
def point():
    count[0] += 1
    if mode == "op" and count[0] == int(arg):
        os.kill(os.getpid(), signal.SIGKILL)
def killing(fn):
    def wrapped(*a, **k):
        point()
        return fn(*a, **k)
    return wrapped
import deltalake
real_write = deltalake.write_deltalake
def write(*a, **k):  # the Delta commit: delta-rs writes the data file and the log entry in Rust
    point()  # just before it
    if mode != "op":
        os.write(go_w, b"x")
    t0 = time.perf_counter()
    out = real_write(*a, **k)
    os.write(1, f"returned {time.perf_counter() - t0:.6f}\n".encode())  # unbuffered: kept if killed
    point()  # just after it
    return out
deltalake.write_deltalake = write
import jumpstart_zoo as jz
for mod, name in ((os, "replace"), (os, "rename"), (os, "rmdir"), (os, "unlink"), (os, "mkdir"),
                  (os, "fsync"), (shutil, "rmtree"), (shutil, "copyfile")):
    setattr(mod, name, killing(getattr(mod, name)))
jz.publish(run, zoo=zoo, overwrite=True, verify=False)
os.write(1, f"steps {count[0]}\n".encode())
os._exit(0)  # as _READER: no interpreter teardown after the work is done
"""

#: Kill times after delta-rs's write is entered, as fractions of the commit's measured duration.
_KILL_FRACTIONS = (0.0, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2, 1.5)


@pytest.mark.slow
def test_sigkill_at_every_step_of_an_overwrite_keeps_a_loadable_policy(zoo, run_dirs, tmp_path):
    """An overwrite publish in a subprocess, SIGKILLed (1) at each Python-level file operation
    (os.replace, rename, rmdir, unlink, mkdir, fsync, shutil.rmtree, copyfile) and just before
    and just after the Delta commit (``deltalake.write_deltalake``), and (2) inside that commit,
    while delta-rs writes in Rust, by a killer process forked beforehand: at delays swept over
    the commit's measured duration, the moment the new data file appears and the moment the
    commit's log entry appears. Each attempt starts from the same copy of the zoo; after each
    kill the id loads, verified, with the old bytes or the new, the next publish works, and no
    folder is left that the manifest does not list."""
    import shutil

    from jumpstart_zoo.registry.publish import collect_garbage

    old = jz.info(PID, zoo=zoo).row
    new_dir = reweighted_run(run_dirs[("iql", CONTINUOUS)], tmp_path / "new", 1.3)
    new_model = sha256_file(new_dir / "model.safetensors")
    pristine = tmp_path / "pristine"
    shutil.copytree(zoo, pristine, symlinks=True)

    tries = iter(range(1000))

    def attempt(mode, arg):
        zoo = tmp_path / f"try-{next(tries)}"  # a fresh copy (and path) for every attempt
        shutil.copytree(pristine, zoo, symlinks=True)
        proc = subprocess.run([sys.executable, "-c", _CRASH_AT, mode, str(arg), str(zoo), str(new_dir)],
                              capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert proc.returncode in (0, -9), proc.stderr[-2000:]
        row = jz.info(PID, zoo=zoo).row   # loads, verified, after every kill
        jz.load(PID, zoo=zoo)
        assert row["model_sha256"] in (old["model_sha256"], new_model)
        if row["model_sha256"] == old["model_sha256"]:
            assert row["artifact_path"] == old["artifact_path"]
        committed = row["model_sha256"] == new_model
        jz.publish(new_dir, zoo=zoo, overwrite=True, verify=False)  # the next publish works
        assert jz.info(PID, zoo=zoo).row["model_sha256"] == new_model
        collect_garbage(zoo)
        listed = set(zoo_rows(zoo).column("artifact_path").to_pylist())
        on_disk = {str(p.relative_to(zoo)) for p in (zoo / "policies").glob("*/*/*/*")}
        assert on_disk == listed and not (zoo / ".staging").exists()
        returned = [float(w.split()[1]) for w in proc.stdout.splitlines() if w.startswith("returned")]
        return proc.returncode, committed, returned

    n, outcomes = 1, []
    while True:  # kill point n of the same publish from the same zoo, until a run completes
        rc, committed, returned = attempt("op", n)
        outcomes.append(committed)
        if rc == 0:
            break
        n += 1
    assert n > 5 and not outcomes[0] and outcomes[-1]  # early kills keep old, the full run commits
    commit_s = returned[0]
    timed = [("delay", round(f * commit_s, 6)) for f in _KILL_FRACTIONS]
    timed += [("on-data", 0)] * 3 + [("on-log", 0)] * 3
    inside = []  # (how, committed) of the kills that landed before write_deltalake returned
    for mode, arg in timed:
        rc, committed, returned = attempt(mode, arg)
        if rc == -9 and not returned:
            inside.append((f"{mode} {arg}" if mode == "delay" else mode, committed))
    print(f"kill points: {n - 1} (file operations and either side of the Delta commit), "
          f"{sum(outcomes[:-1])} of them after the commit; commit {commit_s * 1000:.1f} ms; "
          f"{len(timed)} kills timed from the commit's start, {len(inside)} inside delta-rs's "
          f"write, {sum(c for _, c in inside)} of those after its commit landed: {inside}")
    assert len(inside) >= 3  # the timed kills did reach inside the commit


_READER = r"""
import json, sys, time
import jumpstart_zoo as jz
zoo, pid, stop, mode = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4]
import os
n, errors = 0, []
target = 600 if mode == "manifest" else 500
while not os.path.exists(stop) or n < target:
    try:
        if mode == "info":
            jz.info(pid, zoo=zoo)
        else:
            jz.Registry(zoo).manifest()  # a fresh reader of the Delta manifest each time
    except Exception as e:
        errors.append(f"{type(e).__name__}: {e}"[:300])
    n += 1
    if n >= 5000:
        break
print(json.dumps({"reads": n, "errors": errors[:5], "n_errors": len(errors)}))
sys.stdout.flush()
os._exit(0)  # skip interpreter teardown: a native thread pool can abort there (SIGABRT) under load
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
def test_readers_during_repeated_overwrites_see_no_error(zoo, run_dirs, tmp_path):
    """Two reader processes call ``info`` (verified reads of the files) 500 times each while the
    id is overwritten in a loop, for as long as they read (and at least 20 times): 0 errors."""
    import time

    versions = [reweighted_run(run_dirs[("iql", CONTINUOUS)], tmp_path / f"v{i}", 1 + 0.1 * i)
                for i in range(2)]
    stop = tmp_path / "stop"
    stop.touch()  # readers stop by count (500 each), not by signal
    procs = _readers(zoo, "info", stop)
    deadline, writes = time.time() + 600, 0
    while time.time() < deadline and (writes < 20 or any(p.poll() is None for p in procs)):
        jz.publish(versions[writes % 2], zoo=zoo, overwrite=True, verify=False)
        writes += 1
    total, errors = _collect_readers(procs)
    print(f"info reads: {total} during {writes} overwrites, errors: {len(errors)}")
    assert errors == [] and total >= 1000 and writes >= 20, (total, writes, errors)


def test_manifest_replaced_in_a_loop_is_never_read_torn(zoo, tmp_path):
    """Readers in other processes, a writer replacing the manifest in a loop: 0 torn reads."""
    import time

    table = zoo_rows(zoo)
    other = table.slice(0, 1)
    stop = tmp_path / "stop"
    stop.touch()  # readers stop by count (600 each), not by signal
    procs = _readers(zoo, "manifest", stop, k=2)
    deadline, writes = time.time() + 300, 0
    while time.time() < deadline and any(p.poll() is None for p in procs):
        forge(zoo, other if writes % 2 else table)
        writes += 1
    total, errors = _collect_readers(procs)
    print(f"manifest reads: {total} during {writes} replacements, errors: {len(errors)}")
    assert errors == [] and total >= 1000 and writes > 20, (total, writes, errors)


# -- red-team findings: forged files with consistent hashes, bombs, FIFOs, odd types ------------

SHORTS = {"model": "model.safetensors", "config": "config.json", "provenance": "provenance.json",
          "card": "README.md"}


def _forge(zoo, pid, name, data, size=None):
    """Replace one artifact file and make the manifest agree (hashes, size, folder): a careful forger."""
    import hashlib
    import shutil

    from jumpstart_zoo.artifacts.layout import artifact_path

    table = zoo_rows(zoo)
    i = table.column("policy_id").to_pylist().index(pid)
    row = {k: table.column(k)[i].as_py() for k in table.column_names}
    old = zoo / row["artifact_path"]
    short = next(s for s, n in SHORTS.items() if n == name)
    if data is not None:
        (old / name).write_bytes(data)
        row[f"{short}_sha256"] = hashlib.sha256(data).hexdigest()
        row[f"{short}_size"] = len(data)
    if size is not None:
        row[f"{short}_size"] = size
    new = artifact_path(pid, {s: row[f"{s}_sha256"] for s in SHORTS})
    if zoo / new != old:
        shutil.move(old, zoo / new)
    for column in (f"{short}_sha256", f"{short}_size", "artifact_path"):
        field = table.schema.field(column)
        values = table.column(column).to_pylist()
        values[i] = row[column] if column != "artifact_path" else new
        table = table.set_column(table.column_names.index(column), field, pa.array(values, field.type))
    forge(zoo, table)
    return zoo / new


def _json_file(zoo, pid, name, edit):
    path = artifact_folder(zoo, pid) / name
    doc = json.loads(path.read_text())
    edit(doc)
    return _forge(zoo, pid, name, json.dumps(doc).encode())


@pytest.mark.parametrize(("name", "edit", "match"), [
    ("provenance.json", lambda d: d["dataset"].update(name=["x"]), "dataset must be"),
    ("provenance.json", lambda d: d.update(extra=json.loads("[" * 200 + "]" * 200)), "nested deeper"),
    ("provenance.json", lambda d: d.update(trial=2**70), "64-bit"),
    ("provenance.json", lambda d: d["dataset"].update(name=DISCRETE), "dataset is"),
    ("config.json", lambda d: d.update(backend=[]), "unknown backend"),
    ("config.json", lambda d: d.update(preprocessing={"recipe": [1]}), "preprocessing"),
    ("config.json", lambda d: d["action_space"].update(shape=[-3]), "shape"),
    ("config.json", lambda d: d.update(schema_version=True), "schema_version"),
])
def test_forged_json_with_consistent_hashes_is_refused(zoo, name, edit, match):
    _json_file(zoo, PID, name, edit)
    call = jz.info if name == "provenance.json" else jz.load
    with leaves_unchanged(zoo), pytest.raises(ArtifactError, match=match):
        call(PID, zoo=zoo)


def test_config_asking_for_a_huge_network_allocates_nothing(zoo):
    def wide(d):
        d["backend_config"]["config"]["params"]["actor_encoder_factory"] = {
            "type": "vector", "params": {"hidden_units": [20000, 20000]}}
    folder = _json_file(zoo, PID, "config.json", wide)
    # the safetensors header records the config's hash: forge it too, so only the shapes differ
    from safetensors.torch import load_file, save_file

    cfg = (folder / "config.json").read_bytes()
    from jumpstart_zoo.hashing import sha256_bytes

    tensors = load_file(str(folder / "model.safetensors"))
    tmp = folder.parent / "m.safetensors"
    save_file(tensors, str(tmp), metadata={"format": "jumpstart-zoo", "config_sha256": sha256_bytes(cfg),
                                           "backend": "d3rlpy"})
    data = tmp.read_bytes()
    tmp.unlink()
    _forge(zoo, PID, "model.safetensors", data)
    import resource

    with leaves_unchanged(zoo):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        with pytest.raises(ArtifactError, match="nothing was allocated"):
            jz.load(PID, zoo=zoo)
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 500_000  # < 500 MB


def test_sparse_giant_file_is_refused_by_its_listed_size(zoo):
    path = artifact_folder(zoo, PID) / "config.json"
    with open(path, "r+b") as f:
        f.truncate(3 << 30)  # 3 GiB, sparse: nothing on disk
    _forge(zoo, PID, "config.json", None, size=3 << 30)
    with leaves_unchanged(zoo), pytest.raises(ArtifactError, match="at most"):
        jz.info(PID, zoo=zoo)


def test_manifest_dictionary_bomb_is_refused_before_it_expands(zoo):
    table = zoo_rows(zoo)
    big = "A" * (5 << 20)
    rows = [{**{k: table.column(k)[0].as_py() for k in table.column_names},
             "policy_id": f"bc/{DISCRETE}/seed-{i + 1}", "algorithm": "bc", "dataset": DISCRETE,
             "selector": f"seed-{i + 1}", "status": "failed", "failure": big, "artifact_path": None}
            for i in range(100)]
    import pyarrow.parquet as pq

    to_legacy(zoo)  # the one-file reader; a Delta data file goes through the same bounded parse
    pq.write_table(pa.Table.from_pylist(rows, schema=table.schema), zoo / MANIFEST_RELPATH,
                   compression="zstd", use_dictionary=True)
    assert (zoo / MANIFEST_RELPATH).stat().st_size < 200_000  # 100 × 5 MiB inside
    with leaves_unchanged(zoo), pytest.raises(ManifestError, match="column failure holds a value of"):
        jz.list_policies(zoo=zoo)


@pytest.mark.parametrize("what", ["manifest", "config"])
def test_fifo_planted_as_a_file_does_not_hang(zoo, what):
    if what == "manifest":
        to_legacy(zoo)
    target = zoo / MANIFEST_RELPATH if what == "manifest" else artifact_folder(zoo, PID) / "config.json"
    target.unlink()
    os.mkfifo(target)
    code = (f"import jumpstart_zoo as jz\ntry:\n    jz.info({PID!r}, zoo={str(zoo)!r})\n"
            "except jz.JumpStartZooError as e:\n    print(type(e).__name__)\n")
    with leaves_unchanged(zoo) as cwd:
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                              timeout=120, cwd=cwd)
    assert proc.stdout.strip() in ("ManifestError", "ArtifactError"), proc.stderr[-2000:]


def test_out_of_range_timestamp_and_nulls_are_row_errors(zoo):

    table = zoo_rows(zoo)
    col = table.column("created_at").cast(pa.int64()).to_pylist()
    col[0] = 2**62
    bad = table.set_column(table.column_names.index("created_at"), table.schema.field("created_at"),
                           pa.array(col, pa.int64()).cast(pa.timestamp("us", tz="UTC")))
    forge(zoo, bad)
    with leaves_unchanged(zoo), pytest.raises(ManifestError, match="created_at"):
        jz.list_policies(zoo=zoo)
    loose = pa.schema([f.with_nullable(True) for f in table.schema], metadata=table.schema.metadata)
    values = table.column("backend").to_pylist()
    values[0] = None
    nulled = pa.Table.from_arrays([pa.array(values) if n == "backend" else table.column(n)
                                   for n in table.column_names], schema=loose)
    forge(zoo, nulled)
    with leaves_unchanged(zoo), pytest.raises(ManifestError, match="backend = None is null"):
        jz.list_policies(zoo=zoo)


def test_symlinked_manifests_folder_is_not_followed(zoo, tmp_path):
    import shutil

    outside = tmp_path / "outside_manifests"
    shutil.move(zoo / "manifests", outside)
    (zoo / "manifests").symlink_to(outside, target_is_directory=True)
    with leaves_unchanged(zoo, outside), pytest.raises(ManifestError, match="is a symlink"):
        jz.list_policies(zoo=zoo)


def test_markup_and_control_characters_in_data_print_inert(zoo):
    i = _iql_index(zoo)
    _rewrite(zoo, "collection", lambda vs: [("[/bad]\x1b]0;pwned\x07" if k == i else v)
                                            for k, v in enumerate(vs)])
    exe = str(ROOT / ".venv/bin/jumpstart-zoo") if (ROOT / ".venv/bin/jumpstart-zoo").exists() \
        else str(__import__("pathlib").Path(sys.executable).with_name("jumpstart-zoo"))
    proc = subprocess.run([exe, "list", "--zoo", str(zoo)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "[/bad]" in proc.stdout and "\x1b]0;" not in proc.stdout


def test_crafted_evaluations_rows_are_refused(zoo):
    import datetime as dt

    from jumpstart_zoo.manifest.evaluations import EVALUATIONS_RELPATH, evaluations_schema

    row = {"policy_id": PID, "protocol_id": "p", "protocol": "{}", "normalized_score": float("nan"),
           "return_mean": 1.0, "return_std": 0.0, "n_episodes": 1, "returns": [1.0], "lengths": [1],
           "seeds": [0], "created_at": dt.datetime(2026, 1, 1, tzinfo=dt.UTC)}
    table = pa.Table.from_pylist([row], schema=evaluations_schema())
    write_manifest_atomic(table, zoo / EVALUATIONS_RELPATH)
    with leaves_unchanged(zoo), \
            pytest.raises(ManifestError, match="normalized_score is not a finite number"):
        jz.list_policies(zoo=zoo, protocol="p")
    ok = {**row, "normalized_score": 0.5}
    write_manifest_atomic(pa.Table.from_pylist([ok, ok], schema=evaluations_schema()),
                          zoo / EVALUATIONS_RELPATH)
    with leaves_unchanged(zoo), pytest.raises(ManifestError, match="appears twice"):
        jz.list_policies(zoo=zoo, protocol="p")

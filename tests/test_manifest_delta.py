"""The Delta manifest: commits, revisions, compaction, migration, concurrent publishers, and
crafted Delta logs and data files (each attack built here, then read through the public API)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import CONTINUOUS, DISCRETE, ROOT, artifact_folder, tree_snapshot
from manifest_forge import forge, to_legacy, zoo_rows

import jumpstart_zoo as jz
from jumpstart_zoo.errors import ManifestError, PolicyNotFound, RevisionNotFound
from jumpstart_zoo.manifest.delta import DELTA_RELPATH, MAX_LOG_FILE_BYTES, log_for
from jumpstart_zoo.manifest.store import MANIFEST_RELPATH

BIN_DIR = Path(sys.executable).parent
IQL = f"iql/{CONTINUOUS}/seed-0"
BC = f"bc/{DISCRETE}/seed-0"


@pytest.fixture
def zoo(run_dirs, tmp_path):
    """Version 0: the IQL policy; version 1: the BC policy."""
    z = tmp_path / "zoo"
    jz.publish(run_dirs[("iql", CONTINUOUS)], zoo=z, verify=False)
    jz.publish(run_dirs[("bc", DISCRETE)], zoo=z, verify=False)
    return z


def _log_dir(zoo):
    return zoo / DELTA_RELPATH / "_delta_log"


def _data_files(zoo):
    return sorted(p for p in (zoo / DELTA_RELPATH).glob("*.parquet"))


def test_each_publish_is_one_commit_and_revisions_show_the_zoo_as_it_was(zoo):
    assert log_for(zoo).latest_version() == 1
    assert set(jz.list_policies(zoo=zoo)["policy_id"]) == {IQL, BC}
    assert list(jz.list_policies(zoo=zoo, revision="0")["policy_id"]) == [IQL]
    assert jz.load(IQL, zoo=zoo, revision="0").policy_id == IQL
    assert jz.info(f"{IQL}@0", zoo=zoo).policy_id == IQL
    with pytest.raises(PolicyNotFound):
        jz.info(BC, zoo=zoo, revision="0")  # published after version 0


@pytest.mark.parametrize("revision, match", [("7", r"table versions of this zoo: 0\.\.1"),
                                             ("v1", "table versions"), ("-1", "table versions")])
def test_a_revision_the_zoo_does_not_have_is_one_typed_error(zoo, revision, match):
    with pytest.raises(RevisionNotFound, match=match):
        jz.list_policies(zoo=zoo, revision=revision)


def test_a_republish_is_a_new_row_version_and_the_old_one_stays_at_its_revision(zoo, run_dirs, tmp_path):
    from conftest import reweighted_run

    before = jz.info(IQL, zoo=zoo).row["model_sha256"]
    jz.publish(reweighted_run(run_dirs[("iql", CONTINUOUS)], tmp_path / "v2", 1.5), zoo=zoo,
               overwrite=True, verify=False)
    now = jz.list_policies(zoo=zoo)
    assert sorted(now["policy_id"]) == sorted([IQL, BC])  # one row per id, not two
    assert jz.info(IQL, zoo=zoo).row["model_sha256"] != before
    old = jz.Registry(zoo, revision="1").manifest()
    assert old.column("model_sha256").to_pylist()[old.column("policy_id").to_pylist().index(IQL)] == before


def test_alias_moves_commit_only_the_rows_that_changed(zoo, run_dirs, tmp_path):
    from conftest import reweighted_run

    jz.publish(run_dirs[("iql", CONTINUOUS)], zoo=zoo, policy_id=f"iql/{CONTINUOUS}/seed-1",
               aliases=["best"], verify=False)
    jz.publish(reweighted_run(run_dirs[("iql", CONTINUOUS)], tmp_path / "b", 1.1), zoo=zoo,
               policy_id=f"iql/{CONTINUOUS}/seed-2", aliases=["best"], verify=False)
    table = zoo_rows(zoo)
    holders = [p for p, a in zip(table.column("policy_id").to_pylist(),
                                 table.column("aliases").to_pylist(), strict=True) if "best" in (a or [])]
    assert holders == [f"iql/{CONTINUOUS}/seed-2"]
    assert jz.info(f"iql/{CONTINUOUS}/best", zoo=zoo).policy_id == f"iql/{CONTINUOUS}/seed-2"
    last = pq.read_table(max(_data_files(zoo), key=os.path.getmtime))
    assert last.num_rows == 2  # the new row and seed-1 without its alias, not the whole zoo


def test_compact_rewrites_one_file_refreshes_the_snapshot_and_keeps_old_revisions(zoo, run_dirs, tmp_path):
    from conftest import reweighted_run

    jz.publish(reweighted_run(run_dirs[("iql", CONTINUOUS)], tmp_path / "v2", 1.5), zoo=zoo,
               overwrite=True, verify=False)
    proc = subprocess.run([str(BIN_DIR / "jumpstart-zoo"), "compact", "--zoo", str(zoo), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["rows"] == 2 and report["files_before"] == 3 and report["version"] == 3
    assert len(log_for(zoo).read()[0]) == 2
    snapshot = pq.read_table(zoo / MANIFEST_RELPATH)  # a plain Parquet reader
    assert sorted(snapshot.column("policy_id").to_pylist()) == sorted([IQL, BC])
    assert snapshot.schema.metadata[b"jumpstart_zoo.delta_version"] == b"3"
    assert list(jz.list_policies(zoo=zoo, revision="0")["policy_id"]) == [IQL]  # time travel
    log_for(zoo).compact(vacuum_hours=0)
    with pytest.raises(ManifestError, match="vacuumed"):
        jz.Registry(zoo, revision="0").manifest()
    assert sorted(jz.list_policies(zoo=zoo)["policy_id"]) == sorted([IQL, BC])


def test_a_zoo_of_the_one_file_format_reads_refuses_writes_and_migrates_once(zoo, run_dirs):
    def listing():
        df = jz.list_policies(zoo=zoo)
        return sorted(zip(df["policy_id"], df["normalized_score"].fillna(-1), strict=True))

    before = listing()
    to_legacy(zoo)
    assert listing() == before  # still readable
    snap = tree_snapshot(zoo)
    with pytest.raises(ManifestError, match="jumpstart-zoo migrate"):
        jz.publish(run_dirs[("cql", CONTINUOUS)], zoo=zoo, verify=False)
    assert tree_snapshot(zoo) == snap
    exe = str(BIN_DIR / "jumpstart-zoo")
    first = subprocess.run([exe, "migrate", "--zoo", str(zoo), "--json"], capture_output=True,
                           text=True, timeout=120)
    assert first.returncode == 0 and json.loads(first.stdout) == {"migrated": True, "rows": 2,
                                                                  "version": 1, "moved": 0}, first.stderr
    again = subprocess.run([exe, "migrate", "--zoo", str(zoo), "--json"], capture_output=True,
                           text=True, timeout=120)
    assert json.loads(again.stdout)["migrated"] is False
    assert listing() == before
    jz.publish(run_dirs[("cql", CONTINUOUS)], zoo=zoo, verify=False)
    assert len(jz.list_policies(zoo=zoo)) == 3


_PUBLISHER = r"""
import sys
from pathlib import Path
import jumpstart_zoo as jz
zoo, run, k, n = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
for i in range(n):
    jz.publish(run, zoo=zoo, policy_id=f"iql/demo-invertedpendulum-expert/seed-{100 + k * n + i}",
               verify=False)
"""


def test_concurrent_publishers_lose_and_duplicate_nothing(zoo, run_dirs):
    k, n = 3, 6
    procs = [subprocess.Popen([sys.executable, "-c", _PUBLISHER, str(zoo),
                               str(run_dirs[("iql", CONTINUOUS)]), str(j), str(n)],
                              cwd=ROOT, stderr=subprocess.PIPE, text=True) for j in range(k)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-2000:]
    ids = jz.Registry(zoo).manifest().column("policy_id").to_pylist()
    expected = {f"iql/{CONTINUOUS}/seed-{100 + i}" for i in range(k * n)} | {IQL, BC}
    assert sorted(ids) == sorted(expected)
    assert log_for(zoo).latest_version() == 1 + k * n  # one commit per publish


# ---- crafted Delta logs and data files --------------------------------------------------

def _commit(zoo, actions):
    """Write the next Delta commit file by hand (what a forger with write access could do)."""
    version = log_for(zoo).latest_version() + 1
    path = _log_dir(zoo) / f"{version:020d}.json"
    path.write_text("\n".join(json.dumps(a) for a in actions) + "\n")
    return path


def _add(path, size):
    return {"add": {"path": path, "size": size, "partitionValues": {}, "modificationTime": 1,
                    "dataChange": True}}


@pytest.mark.parametrize("path", ["../../../../etc/passwd.parquet", "/etc/passwd.parquet",
                                  "file:///etc/x.parquet", "sub/dir.parquet", "x.json"])
def test_a_log_listing_a_file_outside_the_table_is_refused(zoo, path):
    _commit(zoo, [_add(path, 10)])
    with pytest.raises(ManifestError, match="not a plain"):
        jz.list_policies(zoo=zoo)


def test_a_data_file_replaced_by_a_symlink_is_refused(zoo, tmp_path):
    target = _data_files(zoo)[0]
    outside = tmp_path / "outside.parquet"
    outside.write_bytes(target.read_bytes())
    target.unlink()
    target.symlink_to(outside)
    with pytest.raises(ManifestError, match="symlink|regular file|not a readable|size"):
        jz.Registry(zoo).manifest()


def test_a_data_file_of_another_size_than_the_log_records_is_refused(zoo):
    target = _data_files(zoo)[0]
    with open(target, "ab") as f:
        f.write(b"\0" * 64)
    with pytest.raises(ManifestError, match="the Delta log says"):
        jz.Registry(zoo).manifest()


def test_an_oversized_or_planted_log_file_is_refused_before_delta_rs_parses_it(zoo):
    big = _log_dir(zoo) / f"{2:020d}.json"
    with open(big, "wb") as f:
        f.truncate(MAX_LOG_FILE_BYTES + 1)  # sparse: nothing on disk
    with pytest.raises(ManifestError, match="a Delta log file may have"):
        jz.list_policies(zoo=zoo)
    big.unlink()
    link = _log_dir(zoo) / f"{2:020d}.json"
    link.symlink_to("/dev/zero")
    with pytest.raises(ManifestError, match="not a regular file"):
        jz.list_policies(zoo=zoo)
    link.unlink()
    os.mkfifo(link)  # must not hang
    with pytest.raises(ManifestError, match="not a regular file"):
        jz.list_policies(zoo=zoo)


def test_a_symlinked_log_folder_is_refused(zoo, tmp_path):
    log = _log_dir(zoo)
    moved = tmp_path / "elsewhere"
    log.rename(moved)
    log.symlink_to(moved)
    with pytest.raises(ManifestError, match="symlink"):
        jz.list_policies(zoo=zoo)


@pytest.mark.parametrize("feature", ["deletionVectors", "columnMapping", "timestampNtz"])
def test_a_table_needing_reader_features_is_refused(zoo, feature):
    from deltalake import DeltaTable

    _commit(zoo, [{"protocol": {"minReaderVersion": 3, "minWriterVersion": 7,
                                "readerFeatures": [feature], "writerFeatures": [feature]}}])
    # delta-rs itself opens the table and lists its files: what refuses it is our own check
    dt = DeltaTable(str(zoo / DELTA_RELPATH))
    assert dt.protocol().reader_features == [feature] and len(dt.get_add_actions(flatten=True)) == 2
    with pytest.raises(ManifestError, match=rf"needs Delta reader version 3 \(features \['{feature}'\]\); "
                                            r"this jumpstart-zoo reads version 1 tables"):
        jz.list_policies(zoo=zoo)


def test_a_partitioned_table_is_refused(zoo):
    """A real partitioned Delta table (``partitionColumns`` in its metadata), written by delta-rs
    and readable by it, holding the zoo's own rows: refused by our check before any file is read."""
    from deltalake import DeltaTable, write_deltalake

    from jumpstart_zoo.manifest.delta import REVISION_COLUMN, SCHEMA_VERSION_COLUMN
    from jumpstart_zoo.manifest.schema import SCHEMA_VERSION

    rows = zoo_rows(zoo).replace_schema_metadata(None)
    revision = log_for(zoo).latest_version() + 1
    rows = rows.append_column(REVISION_COLUMN, pa.array([revision] * rows.num_rows, pa.int64()))
    rows = rows.append_column(SCHEMA_VERSION_COLUMN,
                              pa.array([SCHEMA_VERSION] * rows.num_rows, pa.int64()))
    write_deltalake(str(zoo / DELTA_RELPATH), rows, mode="overwrite", schema_mode="overwrite",
                    partition_by=["algorithm"])
    dt = DeltaTable(str(zoo / DELTA_RELPATH))
    assert list(dt.metadata().partition_columns) == ["algorithm"]
    assert sorted(dt.to_pyarrow_dataset().to_table().column("policy_id").to_pylist()) == sorted([IQL, BC])
    with pytest.raises(ManifestError, match=r"is partitioned by \['algorithm'\]; a zoo manifest is not"):
        jz.list_policies(zoo=zoo)


@pytest.mark.parametrize("edit, match", [
    (lambda t: pa.concat_tables([t, t]), "appears more than once|twice at the same revision"),
    (lambda t: t.set_column(t.column_names.index("artifact_path"), "artifact_path",
                            pa.array(["../../etc"] * t.num_rows)), "canonical folder"),
])
def test_crafted_rows_in_a_data_file_are_row_errors(zoo, edit, match):
    forge(zoo, edit(zoo_rows(zoo)))
    with pytest.raises(ManifestError, match=match):
        jz.list_policies(zoo=zoo)


def test_a_data_file_of_a_newer_schema_version_says_upgrade(zoo):
    forge(zoo, zoo_rows(zoo), schema_version=2)
    with pytest.raises(ManifestError, match="upgrade the package"):
        jz.list_policies(zoo=zoo)


def test_rows_claiming_a_revision_after_the_table_version_are_refused(zoo):
    from deltalake import write_deltalake

    table = zoo_rows(zoo).replace_schema_metadata(None)
    table = table.append_column("revision", pa.array([99] * table.num_rows, pa.int64()))
    table = table.append_column("schema_version", pa.array([1] * table.num_rows, pa.int64()))
    write_deltalake(str(zoo / DELTA_RELPATH), table, mode="append")
    with pytest.raises(ManifestError, match="after the table's version"):
        jz.list_policies(zoo=zoo)


def test_a_publish_reads_only_the_data_files_that_may_hold_its_rows(zoo, run_dirs):
    from jumpstart_zoo.manifest.delta import ManifestLog

    fresh = ManifestLog(zoo)  # a process that has read nothing yet
    rows = fresh.rows_for([IQL], set())
    assert rows.column("policy_id").to_pylist() == [IQL]
    assert len(fresh._files) == 1  # the IQL commit's file, not the BC one
    assert fresh.rows_for([f"cql/{CONTINUOUS}/seed-0"], set()).num_rows == 0
    full, _ = fresh.read()
    assert full.num_rows == 2 and len(fresh._files) == 2  # a full read takes every file


def _to_legacy_folder(zoo, policy_id):
    """Copy a policy's files into the legacy ``policies/<id>`` folder (no digest); returns it."""
    import shutil

    from conftest import artifact_folder

    addressed = artifact_folder(zoo, policy_id)
    legacy = Path(zoo) / "policies" / policy_id
    for f in addressed.iterdir():
        if f.is_file():
            shutil.copy2(f, legacy / f.name)
    return f"policies/{policy_id}"


def _with_path(table, policy_id, path):
    paths = [path if pid == policy_id else p for pid, p in zip(
        table.column("policy_id").to_pylist(), table.column("artifact_path").to_pylist(), strict=True)]
    i = table.schema.get_field_index("artifact_path")
    return table.set_column(i, table.schema.field(i), pa.array(paths, pa.string()))


def test_a_delta_row_naming_a_legacy_folder_is_refused_on_every_read(zoo):
    """A Delta zoo's rows name content-addressed folders: ``policies/<id>`` (mutable, no
    digest) is refused, naming the row and the column, even with the files really there."""
    legacy = _to_legacy_folder(zoo, IQL)
    forge(zoo, _with_path(zoo_rows(zoo), IQL, legacy))
    snap = tree_snapshot(zoo)
    for call in (lambda: jz.list_policies(zoo=zoo), lambda: jz.info(IQL, zoo=zoo),
                 lambda: jz.load(IQL, zoo=zoo), lambda: jz.info(BC, zoo=zoo)):
        with pytest.raises(ManifestError, match=rf"row \d+ \('{IQL}'\): column artifact_path = "
                                                rf"'{legacy}' is the legacy folder"):
            call()
    assert tree_snapshot(zoo) == snap


def test_a_one_file_zoo_may_name_legacy_folders_and_migrates_them_to_content_addressed_ones(zoo):
    """A zoo of the earlier one-file format keeps reading its ``policies/<id>`` folders; its
    migration moves each into its content-addressed folder (hash-checked copies, committed, then
    the legacy files deleted), and the migrated zoo loads the same bytes."""
    addressed = artifact_folder(zoo, IQL)
    legacy = _to_legacy_folder(zoo, IQL)
    path = to_legacy(zoo)
    pq.write_table(_with_path(pq.read_table(path), IQL, legacy), path)
    card = jz.info(IQL, zoo=zoo)
    assert card.row["artifact_path"] == legacy and all(f["verified"] for f in card.files)
    model = jz.load(IQL, zoo=zoo)
    shutil.rmtree(addressed)  # the legacy folder is the only copy now, as in an old zoo
    done = subprocess.run([str(BIN_DIR / "jumpstart-zoo"), "migrate", "--zoo", str(zoo), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["migrated"] and report["moved"] == 1
    row = jz.info(IQL, zoo=zoo).row
    assert row["artifact_path"] == str(addressed.relative_to(zoo)) and (zoo / DELTA_RELPATH).is_dir()
    assert not (zoo / legacy / "model.safetensors").exists()
    assert jz.load(IQL, zoo=zoo).config == model.config


def test_a_migration_refuses_a_legacy_file_that_is_not_the_listed_one(zoo):
    """A legacy folder's file whose bytes differ from its row: one error, nothing committed."""
    addressed = artifact_folder(zoo, IQL)
    legacy = _to_legacy_folder(zoo, IQL)
    path = to_legacy(zoo)
    pq.write_table(_with_path(pq.read_table(path), IQL, legacy), path)
    shutil.rmtree(addressed)
    card = zoo / legacy / "README.md"
    card.write_bytes(card.read_bytes().replace(b"a", b"b", 1))
    snap = tree_snapshot(zoo)
    done = subprocess.run([str(BIN_DIR / "jumpstart-zoo"), "migrate", "--zoo", str(zoo)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "README.md" in lines[0], lines
    assert tree_snapshot(zoo) == snap and not (zoo / DELTA_RELPATH).exists()


def _failed_rows_commit(zoo, n):
    """One raw Delta commit adding ``n`` one-row data files (failed-run rows ``bc/<discrete>/
    trial-<i>``, valid manifest rows written with pyarrow): ``n`` more data files in one step."""
    import datetime as dt

    from jumpstart_zoo import catalog
    from jumpstart_zoo.manifest.delta import stamp
    from jumpstart_zoo.manifest.schema import rows_to_table

    entry = catalog.get(DISCRETE)
    version = log_for(zoo).latest_version() + 1
    rows = stamp(rows_to_table([
        {"policy_id": f"bc/{DISCRETE}/trial-{i}", "algorithm": "bc", "dataset": DISCRETE,
         "minari_id": entry.minari_id, "collection": entry.collection,
         "expert_source": entry.expert_source, "action_space": entry.action_space,
         "selector": f"trial-{i}", "selector_kind": "trial", "trial": i, "seed": None,
         "aliases": [], "status": "failed", "backend": "d3rlpy", "hyperparameters": {},
         "failure": "diverged", "search": None, "study": None,
         "created_at": dt.datetime(2026, 1, 1, tzinfo=dt.UTC)} for i in range(n)]), version)
    actions = []
    for i in range(n):
        name = f"part-forged-{i:05d}.parquet"
        pq.write_table(rows.slice(i, 1), zoo / DELTA_RELPATH / name)
        pid = f"bc/{DISCRETE}/trial-{i}"
        action = _add(name, (zoo / DELTA_RELPATH / name).stat().st_size)
        action["add"]["stats"] = json.dumps({"numRecords": 1, "nullCount": {},
                                             "minValues": {"policy_id": pid},
                                             "maxValues": {"policy_id": pid}})
        actions.append(action)
    _commit(zoo, actions)


def test_a_publish_compacts_by_itself_when_the_table_reaches_256_data_files(zoo, run_dirs):
    """The real threshold, no constant patched: 252 one-row data files (one raw commit) bring the
    table to 254; the next publish makes 255 and does not compact; the one after makes 256 and
    compacts in the same call: one data file, the Parquet snapshot refreshed, every row kept."""
    from deltalake import DeltaTable

    from jumpstart_zoo.manifest import delta

    assert delta.COMPACT_EVERY == 256
    _failed_rows_commit(zoo, 252)
    log = log_for(zoo)
    version = log.latest_version()
    assert version == 2 and len(_data_files(zoo)) == 254
    assert not (zoo / MANIFEST_RELPATH).exists()
    jz.publish(run_dirs[("cql", CONTINUOUS)], zoo=zoo, verify=False)
    assert len(_data_files(zoo)) == 255 and log.latest_version() == version + 1
    assert not (zoo / MANIFEST_RELPATH).exists()  # 255 files: no compaction yet
    before = log.read()[0]  # every row, the failed ones too
    assert before.num_rows == 255
    jz.publish(run_dirs[("bc", CONTINUOUS)], zoo=zoo, verify=False)
    # in that one publish: its commit (version + 2), then the compaction (version + 3)
    assert log.latest_version() == version + 3
    dt = DeltaTable(str(zoo / DELTA_RELPATH))
    assert len(dt.get_add_actions(flatten=True)) == 1  # the live table is one file again
    snapshot = pq.read_table(zoo / MANIFEST_RELPATH)
    assert snapshot.schema.metadata[b"jumpstart_zoo.delta_version"] == str(version + 3).encode()
    after = log.read()[0]
    ids = sorted([*before.column("policy_id").to_pylist(), f"bc/{CONTINUOUS}/seed-0"])
    assert sorted(after.column("policy_id").to_pylist()) == ids
    assert sorted(snapshot.column("policy_id").to_pylist()) == ids
    by_id = {r["policy_id"]: r for r in after.to_pylist()}
    assert all(by_id[r["policy_id"]] == r for r in before.to_pylist())  # rows kept exactly
    assert jz.load(f"bc/{CONTINUOUS}/seed-0", zoo=zoo).act is not None


def test_a_zoo_replaced_by_an_older_copy_is_read_afresh(zoo, run_dirs, tmp_path):
    """A zoo folder deleted and replaced by a copy of its older state, under a process that
    had read the newer one: the process reads the copy (its log is another one, even where the
    filesystem gives the new folder the old inode number)."""
    older = shutil.copytree(zoo, tmp_path / "older")
    jz.publish(run_dirs[("cql", CONTINUOUS)], zoo=zoo, verify=False)
    newer = set(jz.list_policies(zoo=zoo)["policy_id"])
    shutil.rmtree(zoo)
    shutil.copytree(older, zoo)
    assert set(jz.list_policies(zoo=zoo)["policy_id"]) == newer - {f"cql/{CONTINUOUS}/seed-0"}
    for pid in jz.list_policies(zoo=zoo)["policy_id"]:
        jz.load(pid, zoo=zoo)

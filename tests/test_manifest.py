import datetime as dt

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from jumpstart_zoo.artifacts.layout import artifact_path
from jumpstart_zoo.errors import ManifestError
from jumpstart_zoo.manifest.query import filter_table
from jumpstart_zoo.manifest.schema import (
    SCHEMA_VERSION,
    SCHEMA_VERSION_KEY,
    check_schema,
    hp_column,
    rows_to_table,
    schema,
)
from jumpstart_zoo.manifest.store import read_manifest, write_manifest_atomic


def _row(i, algorithm="iql", dataset="antmaze-large-play", collection="AntMaze", score=None, **kw):
    row = {"policy_id": f"{algorithm}/{dataset}/trial-{i}", "algorithm": algorithm,
           "dataset": dataset, "minari_id": "x", "collection": collection, "expert_source": "RL",
           "action_space": "continuous", "selector": f"trial-{i}", "selector_kind": "trial",
           "trial": i, "seed": 0, "aliases": [], "status": "published", "backend": "d3rlpy",
           "hyperparameters": {"expectile": 0.7, "n_critics": 2}, "normalized_score": score,
           "created_at": dt.datetime(2026, 1, 1, tzinfo=dt.UTC)}
    hashes = {short: f"{i:x}{short}".encode().hex().ljust(64, "0")[:64]
              for short in ("model", "config", "provenance", "card")}
    for short, sha in hashes.items():
        row[f"{short}_sha256"], row[f"{short}_size"] = sha, 10
    row["artifact_path"] = artifact_path(row["policy_id"], hashes)
    row.update(kw)
    return row


def test_schema_is_explicit_and_versioned():
    s = schema()
    assert s.metadata[SCHEMA_VERSION_KEY] == str(SCHEMA_VERSION).encode()
    assert s.field("policy_id").type == pa.string() and not s.field("policy_id").nullable
    assert s.field(hp_column("iql", "expectile")).type == pa.float64()
    assert s.field(hp_column("iql", "n_critics")).type == pa.int64()
    assert s.field(hp_column("bc", "policy_type")).type == pa.string()
    assert s.field("created_at").type == pa.timestamp("us", tz="UTC")
    for short in ("model", "config", "provenance", "card"):
        assert s.field(f"{short}_sha256").type == pa.string()


def test_typed_hp_columns_filled_from_json():
    t = rows_to_table([_row(0)])
    assert t.column(hp_column("iql", "expectile"))[0].as_py() == 0.7
    assert t.column(hp_column("iql", "n_critics"))[0].as_py() == 2
    assert t.column(hp_column("cql", "n_critics"))[0].as_py() is None


@pytest.mark.parametrize("hps, column", [
    ({"expectile": "high"}, "hp.iql.expectile"),
    ({"n_critics": 2.5}, "hp.iql.n_critics"),
    ({"expectile": float("nan")}, "hp.iql.expectile"),
    ({"n_critics": True}, "hp.iql.n_critics"),
])
def test_wrong_hp_type_is_named(hps, column):
    with pytest.raises(ManifestError, match=column.replace(".", r"\.")):
        rows_to_table([_row(0, hyperparameters=hps)])


def test_missing_and_unknown_columns_rejected():
    r = _row(0)
    del r["status"]
    with pytest.raises(ManifestError, match="status"):
        rows_to_table([r])
    with pytest.raises(ManifestError, match="bogus"):
        rows_to_table([_row(0, bogus=1)])


def test_atomic_write_and_read_round_trip(tmp_path):
    path = tmp_path / "m" / "policies.parquet"
    t = rows_to_table([_row(i, score=i / 10) for i in range(5)])
    write_manifest_atomic(t, path)
    back = read_manifest(path)
    assert back.equals(t)
    assert [p.name for p in path.parent.iterdir()] == ["policies.parquet"]  # no temp left


def test_failed_write_leaves_old_manifest(tmp_path, monkeypatch):
    path = tmp_path / "policies.parquet"
    write_manifest_atomic(rows_to_table([_row(0)]), path)
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(pq, "write_table", boom)
    with pytest.raises(OSError):
        write_manifest_atomic(rows_to_table([_row(1)]), path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["policies.parquet"]


def test_unknown_schema_version_and_non_parquet(tmp_path):
    t = rows_to_table([_row(0)])
    t2 = t.replace_schema_metadata({SCHEMA_VERSION_KEY: b"99"})
    pq.write_table(t2, tmp_path / "v99.parquet")
    with pytest.raises(ManifestError, match="schema_version 99"):
        read_manifest(tmp_path / "v99.parquet")
    (tmp_path / "junk.parquet").write_bytes(b"not parquet")
    with pytest.raises(ManifestError, match="not a readable Parquet"):
        read_manifest(tmp_path / "junk.parquet")
    assert read_manifest(tmp_path / "missing.parquet").num_rows == 0


def test_older_writer_without_nullable_column_is_upgraded():
    t = rows_to_table([_row(0)])
    older = t.drop_columns(["search"]).replace_schema_metadata(t.schema.metadata)
    up = check_schema(older, "older")
    assert up.schema.names == schema().names
    assert up.column("search")[0].as_py() is None


def test_filters_sort_top():
    rows = [_row(i, score=s) for i, s in enumerate([0.2, None, 0.9, 0.5])]
    rows.append(_row(0, algorithm="cql", score=0.99))
    rows.append(_row(0, algorithm="iql", dataset="hopper-expert", collection="MuJoCo", score=0.7))
    t = rows_to_table(rows)
    got = filter_table(t, algorithm="iql", collection="AntMaze", sort="score", top=2)
    assert got.column("policy_id").to_pylist() == ["iql/antmaze-large-play/trial-2",
                                                   "iql/antmaze-large-play/trial-3"]
    asc = filter_table(t, algorithm="iql", collection="AntMaze", sort="score", ascending=True)
    assert asc.column("normalized_score").to_pylist() == [0.2, 0.5, 0.9, None]  # nulls last
    assert filter_table(t, dataset="antmaze-*", algorithm=["cql"]).num_rows == 1
    assert filter_table(t, min_score=0.5, max_score=0.9).num_rows == 3
    with pytest.raises(ManifestError, match="unknown sort key"):
        filter_table(t, sort="nope")

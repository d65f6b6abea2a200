"""MCAP audit logs: written per evaluation, read by the MCAP library, checked by ``audit``."""

import json
import subprocess

import numpy as np
import pytest
from conftest import CONTINUOUS, DISCRETE, ROOT, artifact_folder

import jumpstart_zoo as jz
from eval_harness import AuditError, McapFormatError, Protocol, evaluate
from eval_harness.audit import audit
from eval_harness.mcap_log import array_sha256, decode_array, encode_array

PID = f"bc/{DISCRETE}/seed-0"


@pytest.fixture
def logged(run_dirs, tmp_path):
    zoo = tmp_path / "zoo"
    jz.publish([run_dirs[("bc", DISCRETE)], run_dirs[("iql", CONTINUOUS)]], zoo=zoo)
    path = tmp_path / "bc.mcap"
    result = evaluate(PID, Protocol(episodes=5, num_envs=2), zoo=zoo, mcap_path=path, progress=False)
    return zoo, path, result


def _rewrite(src, dst, edit=None, meta=None, rehash=True):
    """Copy an MCAP file record by record: ``edit(topic, doc)`` may change messages in place,
    ``meta(name, record)`` metadata records (return None to drop the record).

    With ``rehash`` the forger recomputes each chunk's ``obs_sha256`` after editing, so the copy
    is self-consistent.
    """
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start()
        schemas, channels = {}, {}
        for m in reader.iter_metadata():
            record = dict(m.metadata)
            if meta is not None:
                record = meta(m.name, record)
            if record is not None:
                w.add_metadata(m.name, record)
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          schemas[schema.id])
            doc = json.loads(message.data)
            if edit is not None:
                edit(channel.topic, doc)
            if channel.topic == "/steps" and rehash:
                doc["obs_sha256"] = array_sha256(decode_array(doc["observations"]))
            w.add_message(channels[channel.id], log_time=message.log_time,
                          publish_time=message.publish_time, sequence=message.sequence,
                          data=json.dumps(doc).encode())
        w.finish()


def _edit_json(record, key, change):
    """``record[key]`` is JSON text: decode it, let ``change(doc)`` edit it in place, encode it."""
    doc = json.loads(record[key])
    change(doc)
    record[key] = json.dumps(doc)


def _cli(*args, cwd=None):
    return subprocess.run([str(ROOT / ".venv/bin/jumpstart-eval"), *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=300)


def test_log_holds_every_step_and_the_metadata(logged):
    from mcap.reader import make_reader

    zoo, path, result = logged
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()}
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        n_steps = sum(len(json.loads(m.data)["steps"]) for _, _, m in reader.iter_messages(topics=["/steps"]))
    assert topics == {"/steps", "/episode"}
    assert n_steps == sum(result.lengths)
    assert meta["evaluation"]["policy_id"] == PID
    assert json.loads(meta["evaluation"]["protocol"])["id"] == result.protocol_id
    assert json.loads(meta["evaluation"]["env_spec"])["id"] == "CartPole-v1"
    assert json.loads(meta["evaluation"]["recipe"])["recipe"] == "identity"
    assert "d3rlpy" in json.loads(meta["evaluation"]["libraries"]) and meta["evaluation"]["host"]
    assert meta["artifacts"] == result.weights_sha256
    assert json.loads(meta["result"]["returns"]) == result.returns
    report = audit(path)
    assert report.episodes == 5 and report.steps == n_steps


def test_replay_passes_on_an_untouched_log(logged):
    zoo, path, _ = logged
    assert audit(path, replay=True, zoo=zoo).replayed


def test_editing_one_reward_fails_the_audit_naming_the_episode(logged, tmp_path):
    _, path, _ = logged
    bad = tmp_path / "edited.mcap"

    def edit(topic, doc):
        if topic == "/steps":
            for s in doc["steps"]:
                if s["episode"] == 3 and s["t"] == 2:
                    s["reward"] = 7.0

    _rewrite(path, bad, edit)
    with pytest.raises(AuditError, match=r"episode 3: logged rewards sum to") as ei:
        audit(bad)
    assert len(ei.value.problems) == 1


def test_editing_a_weight_file_fails_the_replay_naming_the_file(logged):
    zoo, path, _ = logged
    weights = artifact_folder(zoo, "bc/demo-cartpole-scripted/seed-0") / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0x10
    weights.write_bytes(bytes(data))
    with pytest.raises(AuditError, match=r"model\.safetensors"):
        audit(path, replay=True, zoo=zoo)


def test_truncated_and_foreign_files(logged, tmp_path):
    _, path, _ = logged
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(McapFormatError, match="truncated or corrupt|lacks"):
        audit(cut)
    junk = tmp_path / "junk.mcap"
    junk.write_text("not an mcap file")
    with pytest.raises(McapFormatError, match="not an MCAP file"):
        audit(junk)
    with pytest.raises(McapFormatError, match="does not exist"):
        audit(tmp_path / "missing.mcap")


# --- forgeries that pass the consistency check but must fail the replay ------------------------


def _forged(path, tmp_path, name, edit=None, meta=None):
    bad = tmp_path / f"{name}.mcap"
    _rewrite(path, bad, edit, meta)
    return bad


def test_honest_log_records_references_dataset_hash_and_chunk_hashes(logged):
    from eval_harness.mcap_log import read_log
    from eval_harness.references import RANDOM_EPISODES, RANDOM_SEED

    _, path, result = logged
    log = read_log(path)
    refs = log.evaluation_json("references")
    assert refs["r_random"] == result.r_random and refs["r_expert"] == result.r_expert
    assert refs["random_seeds"] == [RANDOM_SEED + i for i in range(RANDOM_EPISODES)]
    assert len(refs["random_returns"]) == RANDOM_EPISODES and "action_space.sample" in refs["method"]
    assert len(log.evaluation["dataset_sha256"]) == 64
    assert refs["dataset_sha256"] == log.evaluation["dataset_sha256"]
    assert sorted(log.artifacts) == ["README.md", "config.json", "model.safetensors", "provenance.json"]


def test_lowered_r_expert_passes_consistency_but_fails_the_replay(logged, tmp_path):
    zoo, path, result = logged
    fake = result.r_expert / 3

    def meta(name, record):
        if name == "result":
            score = (result.return_mean - result.r_random) / (fake - result.r_random)
            record["r_expert"], record["normalized_score"] = json.dumps(fake), json.dumps(score)
        if name == "evaluation":
            _edit_json(record, "references", lambda d: d.update(r_expert=fake))
        return record

    bad = _forged(path, tmp_path, "r_expert", meta=meta)
    audit(bad)  # self-consistent: plain audit is a consistency check only
    with pytest.raises(AuditError, match=rf"r_expert: log claims {fake}, recomputed "
                                         rf"{result.r_expert}") as ei:
        audit(bad, replay=True, zoo=zoo)
    assert any(p.startswith("normalized_score") for p in ei.value.problems)


def test_removed_r_random_with_a_claimed_score_fails(logged, tmp_path):
    zoo, path, _ = logged

    def meta(name, record):
        if name == "result":
            record.pop("r_random")
            record["normalized_score"] = json.dumps(42.0)
        if name == "evaluation":
            _edit_json(record, "references", lambda d: d.pop("r_random"))
        return record

    bad = _forged(path, tmp_path, "r_random", meta=meta)
    for kwargs in ({}, {"replay": True, "zoo": zoo}):
        with pytest.raises(AuditError, match=r"normalized_score 42\.0 is claimed but the result "
                                             r"has no r_random"):
            audit(bad, **kwargs)


def test_zeroed_observations_fail_the_replay_naming_them(logged, tmp_path):
    zoo, path, _ = logged

    def edit(topic, doc):
        if topic == "/steps":
            obs = decode_array(doc["observations"])
            doc["observations"] = encode_array(np.zeros_like(obs))

    bad = _forged(path, tmp_path, "zeroed", edit=edit)
    audit(bad)
    with pytest.raises(AuditError, match=r"episode 0, step 0: replayed observation differs") as ei:
        audit(bad, replay=True, zoo=zoo)
    assert len(ei.value.problems) == 5  # one per episode


def test_a_chunk_whose_observations_do_not_match_their_hash_is_refused(logged, tmp_path):
    _, path, _ = logged

    def edit(topic, doc):
        if topic == "/steps":
            obs = decode_array(doc["observations"])
            doc["observations"] = encode_array(np.zeros_like(obs))

    stale = tmp_path / "stale-hash.mcap"
    _rewrite(path, stale, edit, rehash=False)
    with pytest.raises(McapFormatError, match="do not match the chunk's obs_sha256"):
        audit(stale)


def test_another_env_spec_fails_the_replay(logged, tmp_path):
    zoo, path, _ = logged

    def meta(name, record):
        if name == "evaluation":
            _edit_json(record, "env_spec", lambda d: d.update(max_episode_steps=17))
        return record

    bad = _forged(path, tmp_path, "env_spec", meta=meta)
    audit(bad)
    with pytest.raises(AuditError, match=r"env_spec max_episode_steps: log claims 17, "
                                         r"recomputed 60") as ei:  # the demo data's limit
        audit(bad, replay=True, zoo=zoo)
    assert len(ei.value.problems) == 1


def test_another_dataset_name_fails_the_replay(logged, tmp_path):
    zoo, path, _ = logged

    def meta(name, record):
        if name == "evaluation":
            record["dataset"] = CONTINUOUS
        return record

    bad = _forged(path, tmp_path, "dataset", meta=meta)
    audit(bad)
    with pytest.raises(AuditError, match=rf"dataset: log claims {CONTINUOUS}, the policy's "
                                         rf"provenance names {DISCRETE}"):
        audit(bad, replay=True, zoo=zoo)


def test_empty_artifacts_fail_the_replay_naming_the_files(logged, tmp_path):
    zoo, path, _ = logged
    bad = _forged(path, tmp_path, "artifacts", meta=lambda name, r: {} if name == "artifacts" else r)
    audit(bad)
    with pytest.raises(AuditError, match=r"artifacts record lacks config\.json, model\.safetensors, "
                                         r"provenance\.json, README\.md") as ei:
        audit(bad, replay=True, zoo=zoo)
    assert len(ei.value.problems) == 1


def test_an_edited_action_fails_the_replay_naming_episode_and_step(logged, tmp_path):
    zoo, path, _ = logged

    def edit(topic, doc):
        if topic == "/steps":
            actions = decode_array(doc["actions"]).copy()
            for row, s in enumerate(doc["steps"]):
                if s["episode"] == 2 and s["t"] == 4:
                    actions[row] = 1 - actions[row]
            doc["actions"] = encode_array(actions)

    bad = _forged(path, tmp_path, "action", edit=edit)
    audit(bad)
    with pytest.raises(AuditError, match=r"episode 2, step 4: replayed action \S+ != logged") as ei:
        audit(bad, replay=True, zoo=zoo)
    assert len(ei.value.problems) == 1


def test_a_result_without_lengths_is_a_format_error_at_the_api_and_the_cli(logged, tmp_path):
    _, path, _ = logged

    def meta(name, record):
        if name == "result":
            record.pop("lengths")
        return record

    bad = _forged(path, tmp_path, "no-lengths", meta=meta)
    with pytest.raises(McapFormatError, match="the result record lacks lengths"):
        audit(bad)
    done = _cli("audit", bad)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert "lacks lengths" in done.stderr

    def wrong_type(name, record):
        if name == "result":
            record["seeds"] = json.dumps(["0", 1])
        return record

    with pytest.raises(McapFormatError, match="result 'seeds' is not a list of integers"):
        audit(_forged(path, tmp_path, "bad-seeds", meta=wrong_type))


def test_array_sizes_are_bounded_by_their_declared_shape(logged, tmp_path):
    _, path, _ = logged

    def edit(topic, doc):
        if topic == "/steps":
            doc["actions"]["shape"] = [10**9, 10**9]

    with pytest.raises(McapFormatError, match="over the .*-byte limit"):
        audit(_forged(path, tmp_path, "huge", edit=edit))


def test_record_into_an_hf_zoo_is_refused_before_anything_runs(tmp_path):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    done = _cli("run", f"bc/{DISCRETE}/seed-0", "--record", "--zoo", "hf://org/name", cwd=cwd)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert "hf://org/name" in done.stderr and "read-only" in done.stderr
    assert list(cwd.iterdir()) == []


def test_replay_recomputes_the_references_instead_of_trusting_the_cache(logged, tmp_path):
    from eval_harness.references import references_path

    zoo, _, result = logged
    cache = references_path()
    table = json.loads(cache.read_text())
    for entry in table.values():
        entry["r_expert"] = 20.0  # a poisoned cache: evaluate() itself now logs a wrong score
    cache.write_text(json.dumps(table))
    path = tmp_path / "poisoned.mcap"
    evaluate(PID, Protocol(episodes=5, num_envs=2), zoo=zoo, mcap_path=path, progress=False)
    audit(path)
    with pytest.raises(AuditError, match=rf"r_expert: log claims 20\.0, recomputed {result.r_expert}"):
        audit(path, replay=True, zoo=zoo)


def test_a_log_over_the_size_limit_is_refused_before_reading(logged, monkeypatch):
    import eval_harness.mcap_log as mcap_log

    _, path, _ = logged
    monkeypatch.setattr(mcap_log, "MAX_LOG_BYTES", 1000)
    with pytest.raises(McapFormatError, match="over the 1000-byte limit"):
        audit(path)

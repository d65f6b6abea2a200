"""MCAP audit logs: written per evaluation, read by the MCAP library, checked by ``audit``."""

import json
import subprocess

import numpy as np
import pytest
from conftest import CONTINUOUS, DISCRETE, ROOT, artifact_folder, leaves_unchanged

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
    # the audit's channels, and the per-step Foxglove ones (tests/test_foxglove_mcap.py)
    assert topics == {"/steps", "/episode", "/episode/reward", "/episode/log"}
    assert n_steps == sum(result.lengths)
    assert meta["evaluation"]["policy_id"] == PID
    assert json.loads(meta["evaluation"]["protocol"])["id"] == result.protocol_id
    assert json.loads(meta["evaluation"]["env_spec"])["id"] == "CartPole-v1"
    assert json.loads(meta["evaluation"]["recipe"])["recipe"] == "identity"
    assert "d3rlpy" in json.loads(meta["evaluation"]["libraries"]) and meta["evaluation"]["host"]
    assert __import__("socket").gethostname() not in json.dumps(meta)  # the machine's kind only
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
    with leaves_unchanged(path.parent), pytest.raises(AuditError, match=r"episode 3: logged rewards sum to") as ei:
        audit(bad)
    # and the Foxglove view, left alone, no longer shows what /steps holds
    assert len(ei.value.problems) == 2
    assert ei.value.problems[1].startswith("episode 3, step 2: /episode/reward shows value 1.0, "
                                           "the logged reward is 7.0")


def test_editing_a_weight_file_fails_the_replay_naming_the_file(logged):
    zoo, path, _ = logged
    weights = artifact_folder(zoo, "bc/demo-cartpole-scripted/seed-0") / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-3] ^= 0x10
    weights.write_bytes(bytes(data))
    with leaves_unchanged(path.parent), pytest.raises(AuditError, match=r"model\.safetensors"):
        audit(path, replay=True, zoo=zoo)


def test_truncated_and_foreign_files(logged, tmp_path):
    _, path, _ = logged
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match="truncated or corrupt|lacks"):
        audit(cut)
    junk = tmp_path / "junk.mcap"
    junk.write_text("not an mcap file")
    with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match="not an MCAP file"):
        audit(junk)
    with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match="does not exist"):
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
    with leaves_unchanged(path.parent), pytest.raises(AuditError, match=rf"r_expert: log claims {fake}, recomputed "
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
    with leaves_unchanged(tmp_path):  # one crafted log, refused with and without the replay
        for kwargs in ({}, {"replay": True, "zoo": zoo}):
            with pytest.raises(AuditError, match=r"normalized_score 42\.0 is claimed but the "
                                                 r"result has no r_random"):
                audit(bad, **kwargs)


def test_zeroed_observations_fail_the_replay_naming_them(logged, tmp_path):
    zoo, path, _ = logged

    def steps_only(topic, doc):
        if topic == "/steps":
            obs = decode_array(doc["observations"])
            doc["observations"] = encode_array(np.zeros_like(obs))

    def edit(topic, doc):  # a careful forger also zeroes what the Foxglove view shows
        steps_only(topic, doc)
        if topic == "/episode/reward":
            doc["observation"] = [0.0] * len(doc["observation"])

    steps_zeroed = _forged(path, tmp_path, "zeroed-steps", edit=steps_only)
    with leaves_unchanged(path.parent), pytest.raises(AuditError, match=r"episode 0, step 0: /episode/reward shows an "
                                         r"observation other than the logged one"):
        audit(steps_zeroed)
    bad = _forged(path, tmp_path, "zeroed", edit=edit)
    audit(bad)
    with leaves_unchanged(path.parent), pytest.raises(AuditError, match=r"episode 0, step 0: replayed observation differs") as ei:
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
    with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match="do not match the chunk's obs_sha256"):
        audit(stale)


def test_another_env_spec_fails_the_replay(logged, tmp_path):
    zoo, path, _ = logged

    def meta(name, record):
        if name == "evaluation":
            _edit_json(record, "env_spec", lambda d: d.update(max_episode_steps=17))
        return record

    bad = _forged(path, tmp_path, "env_spec", meta=meta)
    audit(bad)
    with leaves_unchanged(path.parent), pytest.raises(AuditError, match=r"env_spec max_episode_steps: log claims 17, "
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
    with leaves_unchanged(path.parent), pytest.raises(AuditError, match=rf"dataset: log claims {CONTINUOUS}, the policy's "
                                         rf"provenance names {DISCRETE}"):
        audit(bad, replay=True, zoo=zoo)


def test_empty_artifacts_fail_the_replay_naming_the_files(logged, tmp_path):
    zoo, path, _ = logged
    bad = _forged(path, tmp_path, "artifacts", meta=lambda name, r: {} if name == "artifacts" else r)
    audit(bad)
    with leaves_unchanged(path.parent), pytest.raises(AuditError, match=r"artifacts record lacks config\.json, model\.safetensors, "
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
        if topic == "/episode/reward" and (doc["episode"], doc["t"]) == (2, 4):
            doc["action"] = [1 - doc["action"][0]]  # and what the Foxglove view shows

    bad = _forged(path, tmp_path, "action", edit=edit)
    audit(bad)
    with leaves_unchanged(path.parent), pytest.raises(AuditError, match=r"episode 2, step 4: replayed action \S+ != logged") as ei:
        audit(bad, replay=True, zoo=zoo)
    assert len(ei.value.problems) == 1


def test_a_result_without_lengths_is_a_format_error_at_the_api_and_the_cli(logged, tmp_path):
    _, path, _ = logged

    def meta(name, record):
        if name == "result":
            record.pop("lengths")
        return record

    bad = _forged(path, tmp_path, "no-lengths", meta=meta)
    with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match="the result record lacks lengths"):
        audit(bad)
    done = _cli("audit", bad)
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert "lacks lengths" in done.stderr

    def wrong_type(name, record):
        if name == "result":
            record["seeds"] = json.dumps(["0", 1])
        return record

    bad_seeds = _forged(path, tmp_path, "bad-seeds", meta=wrong_type)
    with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match="result 'seeds' is not a list of integers"):
        audit(bad_seeds)


def test_array_sizes_are_bounded_by_their_declared_shape(logged, tmp_path):
    _, path, _ = logged

    def edit(topic, doc):
        if topic == "/steps":
            doc["actions"]["shape"] = [10**9, 10**9]

    huge = _forged(path, tmp_path, "huge", edit=edit)
    with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match="over the .*-byte limit"):
        audit(huge)


def test_record_into_an_hf_zoo_is_refused_before_anything_runs(tmp_path):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    with leaves_unchanged(cwd):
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
    with leaves_unchanged(path.parent), pytest.raises(AuditError, match=rf"r_expert: log claims 20\.0, recomputed {result.r_expert}"):
        audit(path, replay=True, zoo=zoo)


def test_a_log_over_the_size_limit_is_refused_before_reading(logged, monkeypatch):
    import eval_harness.mcap_read as mcap_read  # where the reader's limits live

    _, path, _ = logged
    monkeypatch.setattr(mcap_read, "MAX_LOG_BYTES", 1000)
    with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match="over the 1000-byte limit"):
        audit(path)


# --- red-team findings: lying result fields, bombs, deep JSON, mistyped references ------------


def _result_meta(**fields):
    """A ``meta`` editor setting result fields (JSON-encoded)."""
    def meta(name, record):
        if name == "result":
            record = {**record, **{k: json.dumps(v) for k, v in fields.items()}}
        return record
    return meta


def _raw_rewrite(src, dst, data=None, meta=None, chunk_size=1024 * 1024):
    """Copy an MCAP file byte-for-byte per message; ``data(topic, i, bytes)`` may replace one."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g, chunk_size=chunk_size)
        w.start()
        schemas, channels = {}, {}
        for m in reader.iter_metadata():
            record = dict(m.metadata) if meta is None else meta(m.name, dict(m.metadata))
            w.add_metadata(m.name, record)
        for i, (schema, channel, message) in enumerate(reader.iter_messages(log_time_order=False)):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          schemas[schema.id])
            body = message.data if data is None else data(channel.topic, i, message.data)
            w.add_message(channels[channel.id], log_time=message.log_time,
                          publish_time=message.publish_time, sequence=message.sequence, data=body)
        w.finish()


def test_forged_protocol_id_env_id_and_return_std_fail_naming_each(logged, tmp_path):
    zoo, path, _ = logged
    bad = tmp_path / "lying.mcap"
    _rewrite(path, bad, meta=_result_meta(protocol_id="p-000000000000", env_id="Hopper-v4",
                                          return_std=12.5))
    with leaves_unchanged(tmp_path):  # one crafted log, refused with and without the replay
        for replay in (False, True):
            with pytest.raises(AuditError) as ei:
                audit(bad, replay=replay, zoo=zoo)
            text = "\n".join(ei.value.problems)
            assert "result protocol_id" in text and "p-000000000000" in text
            assert "result env_id" in text and "Hopper-v4" in text
            assert "return_std 12.5" in text


def test_a_result_protocol_other_than_the_logged_one_fails(logged, tmp_path):
    from eval_harness.protocol import STUDY_PROTOCOL

    zoo, path, _ = logged
    bad = tmp_path / "study.mcap"
    study = STUDY_PROTOCOL.to_dict()
    _rewrite(path, bad, meta=_result_meta(protocol=study, protocol_id=study["id"]))
    with leaves_unchanged(path.parent), pytest.raises(AuditError, match=r"result protocol episodes .*log claims 100, recomputed 5"):
        audit(bad, replay=True, zoo=zoo)


def test_replay_compares_every_result_key(logged, tmp_path):
    zoo, path, _ = logged
    bad = tmp_path / "sampled.mcap"
    _rewrite(path, bad, meta=_result_meta(stochastic="sampled: a Gaussian"))
    audit(bad)  # consistent with itself
    with leaves_unchanged(path.parent), pytest.raises(AuditError, match=r"result stochastic: log claims sampled: a Gaussian, "
                                         r"recomputed \(absent\)"):
        audit(bad, replay=True, zoo=zoo)


def test_unknown_result_keys_and_mistyped_result_fields_are_refused(logged, tmp_path):
    _, path, _ = logged
    for name, fields, pattern in (("unknown", {"bonus": 1}, r"unknown keys \['bonus'\]"),
                                  ("env_id", {"env_id": [1]}, r"result 'env_id' = \[1\] is not a string"),
                                  ("nan", {"return_std": float("nan")}, r"'return_std' = nan is not a number"),
                                  ("bigint", {"return_mean": 10**400}, r"'return_mean' = 1000")):
        bad = tmp_path / f"{name}.mcap"
        _rewrite(path, bad, meta=_result_meta(**fields))
        with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match=pattern):
            audit(bad)


@pytest.mark.parametrize("field,value", [("r_random", "abc"), ("r_expert", [1]),
                                         ("random_returns", ["x"]), ("minari_ref_min", {}),
                                         ("random_seeds", [1.5]), ("method", 3),
                                         ("expert_not_comparable", 7)])
def test_mistyped_references_fields_are_format_errors(logged, tmp_path, field, value):
    _, path, _ = logged
    bad = tmp_path / "refs.mcap"
    _rewrite(path, bad, meta=lambda n, r: (_edit_json(r, "references", lambda d: d.update({field: value}))
                                          or r) if n == "evaluation" else r)
    with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match=rf"references '{field}' = .* is not"):
        audit(bad)


def test_deep_json_anywhere_in_the_log_is_a_format_error(logged, tmp_path):
    _, path, _ = logged
    deep = "[" * 50_000 + "]" * 50_000
    cases = {
        "protocol": dict(meta=lambda n, r: {**r, "protocol": deep} if n == "evaluation" else r),
        "result": dict(meta=lambda n, r: {**r, "returns": deep} if n == "result" else r),
        "message": dict(data=lambda t, i, d: deep.encode() if t == "/episode" else d),
    }
    for name, kw in cases.items():
        bad = tmp_path / f"deep_{name}.mcap"
        _raw_rewrite(path, bad, **kw)
        with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match="nested too deeply"):
            audit(bad)


def test_a_decompression_bomb_is_refused_before_it_is_inflated(logged, tmp_path):
    """400 MiB of padding compresses to a few KB; reading it must stay small in memory."""
    import sys

    from eval_harness.mcap_log import MAX_CHUNK_BYTES

    _, path, _ = logged
    bomb = tmp_path / "bomb.mcap"
    pad = b" " * (MAX_CHUNK_BYTES + (8 << 20))

    episodes = iter(range(1 << 30))  # i counts every channel's messages; pad 3 boundaries

    def padded(topic, i, data):
        return pad + data if topic == "/episode" and next(episodes) < 3 else data

    _raw_rewrite(path, bomb, data=padded)
    assert bomb.stat().st_size < 1 << 20
    # VmHWM: the peak of this process's own memory (ru_maxrss would carry pytest's across exec)
    code = ("import re, sys\nfrom eval_harness.mcap_log import read_log\n"
            "try:\n    read_log(sys.argv[1])\nexcept Exception as e:\n    print(type(e).__name__, e)\n"
            "print(re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read())[1])\n")
    with leaves_unchanged(tmp_path) as cwd:
        proc = subprocess.run([sys.executable, "-c", code, str(bomb)], capture_output=True,
                              text=True, timeout=120, cwd=cwd)
    lines = proc.stdout.strip().splitlines()
    assert lines[0].startswith("McapFormatError") and "limit per chunk" in lines[0], proc.stdout + proc.stderr
    assert int(lines[-1]) < 250_000, f"peak RSS {lines[-1]} KiB"  # one padded message: 136 MiB


def test_a_chunk_that_inflates_past_its_declared_size_is_refused(logged, tmp_path):
    from mcap.reader import make_reader

    _, path, _ = logged
    copy = tmp_path / "copy.mcap"
    _raw_rewrite(path, copy)
    raw = bytearray(copy.read_bytes())
    with open(copy, "rb") as f:
        index = make_reader(f).get_summary().chunk_indexes[0]
    at = index.chunk_start_offset + 1 + 8 + 8 + 8  # opcode, length, start and end times
    assert int.from_bytes(raw[at:at + 8], "little") == index.uncompressed_size
    raw[at:at + 8] = (100).to_bytes(8, "little")
    copy.write_bytes(bytes(raw))
    with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match="decompresses to more than 100 bytes"):
        audit(copy)


def test_padded_oversized_and_too_many_messages_are_refused(logged, tmp_path, monkeypatch):
    from eval_harness import mcap_read as mcap_log  # the reader's limits live there

    _, path, _ = logged
    padded = tmp_path / "padded.mcap"
    _raw_rewrite(path, padded, data=lambda t, i, d: d + b"    " if t == "/episode" else d)
    with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match="padded with whitespace"):
        audit(padded)
    limit = mcap_log.MAX_MESSAGE_BYTES
    monkeypatch.setattr(mcap_log, "MAX_MESSAGE_BYTES", 64)
    with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match="over the 64-byte limit per message"):
        audit(path)
    monkeypatch.setattr(mcap_log, "MAX_MESSAGE_BYTES", limit)  # not undo(): that drops the test's home
    monkeypatch.setattr(mcap_log, "MAX_DECODED_BYTES", 1000)
    with leaves_unchanged(path.parent), pytest.raises(McapFormatError, match="decompress to more than 1000 bytes in all"):
        audit(path)


def test_replay_refuses_a_protocol_costlier_than_the_study_unless_allowed(run_dirs, tmp_path):
    zoo = tmp_path / "zoo"
    jz.publish([run_dirs[("bc", DISCRETE)]], zoo=zoo)
    path = tmp_path / "long.mcap"
    evaluate(PID, Protocol(episodes=2, num_envs=1, max_episode_steps=5000), zoo=zoo,
             mcap_path=path, progress=False)
    audit(path)
    with leaves_unchanged(path.parent), pytest.raises(AuditError, match=r"max_episode_steps 5000, over the env's own limit"):
        audit(path, replay=True, zoo=zoo)
    proc = _cli("audit", path, "--replay", "--zoo", zoo)
    assert proc.returncode == 2 and "--allow-long" in proc.stderr
    assert audit(path, replay=True, zoo=zoo, allow_long=True).replayed


def test_markup_in_a_logged_policy_id_is_printed_literally(logged, tmp_path):
    _, path, _ = logged
    bad = tmp_path / "markup.mcap"
    _rewrite(path, bad, meta=lambda n, r: {**r, "policy_id": "[/oops]"} if n == "evaluation" else r)
    proc = _cli("audit", bad)
    assert proc.returncode == 0, proc.stderr
    assert "[/oops]" in proc.stdout

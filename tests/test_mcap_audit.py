"""MCAP audit logs: written per evaluation, read by the MCAP library, checked by ``audit``."""

import json

import pytest
from conftest import CONTINUOUS, DISCRETE

import jumpstart_zoo as jz
from eval_harness import AuditError, McapFormatError, Protocol, evaluate
from eval_harness.audit import audit

PID = f"bc/{DISCRETE}/seed-0"


@pytest.fixture
def logged(run_dirs, tmp_path):
    zoo = tmp_path / "zoo"
    jz.publish([run_dirs[("bc", DISCRETE)], run_dirs[("iql", CONTINUOUS)]], zoo=zoo)
    path = tmp_path / "bc.mcap"
    result = evaluate(PID, Protocol(episodes=5, num_envs=2), zoo=zoo, mcap_path=path, progress=False)
    return zoo, path, result


def _rewrite(src, dst, edit):
    """Copy an MCAP file record by record, letting ``edit(topic, doc)`` change step messages."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start()
        schemas, channels = {}, {}
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          schemas[schema.id])
            doc = json.loads(message.data)
            edit(channel.topic, doc)
            w.add_message(channels[channel.id], log_time=message.log_time,
                          publish_time=message.publish_time, sequence=message.sequence,
                          data=json.dumps(doc).encode())
        w.finish()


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
    weights = zoo / "policies/bc/demo-cartpole-scripted/seed-0/model.safetensors"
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

"""The MCAP log as Foxglove reads it: well-known schemas per channel, synthetic per-step time,
``/camera`` frames with ``--video``; the reader still bounded and the audit still passing."""

import json
import re

import numpy as np
import pytest
from conftest import CONTINUOUS

import jumpstart_zoo as jz
from eval_harness import McapFormatError, Protocol, evaluate
from eval_harness.audit import audit
from eval_harness.mcap_log import read_log

PID = f"bc/{CONTINUOUS}/seed-0"
#: What Foxglove expects per topic: (schema name, schema encoding, message encoding).
EXPECTED = {
    "/steps": ("jumpstart.StepChunk", "jsonschema", "json"),
    "/episode": ("jumpstart.Episode", "jsonschema", "json"),
    "/episode/reward": ("jumpstart.Reward", "jsonschema", "json"),
    "/episode/log": ("foxglove.Log", "jsonschema", "json"),
    "/camera": ("foxglove.CompressedImage", "protobuf", "protobuf"),
}


@pytest.fixture(scope="module")
def filmed(run_dirs, tmp_path_factory):
    """A 3-episode InvertedPendulum run on 2 envs: full log with 2 episodes' frames, and lite."""
    tmp = tmp_path_factory.mktemp("foxglove")
    zoo = tmp / "zoo"
    jz.publish([run_dirs[("bc", CONTINUOUS)]], zoo=zoo)
    proto = Protocol(episodes=3, seed=5, num_envs=2)
    full = evaluate(PID, proto, zoo=zoo, progress=False, mcap_path=tmp / "full.mcap",
                    video_dir=tmp / "video", video_episodes=2)
    lite = evaluate(PID, proto, zoo=zoo, progress=False, mcap_path=tmp / "lite.mcap",
                    mcap_lite=True)
    return zoo, tmp / "full.mcap", tmp / "lite.mcap", full, lite


def _messages(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: (summary.schemas[c.schema_id], c) for c in summary.channels.values()}
        out = {}
        for _, channel, m in reader.iter_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append(m)
    return channels, out


def test_every_channel_declares_the_schema_foxglove_expects_and_messages_validate(filmed):
    import jsonschema
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    _, path, _, result, _ = filmed
    channels, msgs = _messages(path)
    assert set(channels) == set(EXPECTED)
    for topic, (schema, channel) in channels.items():
        assert (schema.name, schema.encoding, channel.message_encoding) == EXPECTED[topic], topic
        if schema.encoding == "jsonschema":
            doc = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(doc)
            validator = jsonschema.Draft202012Validator(doc)
            for m in msgs[topic]:
                validator.validate(json.loads(m.data))
        else:
            files = FileDescriptorSet.FromString(schema.data)
            names = {f"{f.package}.{t.name}" for f in files.file for t in f.message_type}
            assert "foxglove.CompressedImage" in names and "google.protobuf.Timestamp" in names
    rewards = [json.loads(m.data) for m in msgs["/episode/reward"]]
    assert len(rewards) == sum(result.lengths)  # one message a step, carrying all four fields
    for k, (ret, length) in enumerate(zip(result.returns, result.lengths, strict=True)):
        mine = [r for r in rewards if r["episode"] == k]
        assert [r["t"] for r in mine] == list(range(length))
        assert mine[-1]["return"] == pytest.approx(ret, rel=1e-12)
        assert sum(r["value"] for r in mine) == pytest.approx(ret, rel=1e-12)
    assert all(len(r["action"]) == 1 and len(r["observation"]) == 4 for r in rewards)
    assert all(isinstance(x, float) for r in rewards for x in r["action"] + r["observation"])
    # the per-step view is the audited /steps data, to the float32 they were logged as
    log = read_log(path)
    for r in rewards:
        step = log.steps[r["episode"]][r["t"]]
        assert r["env"] == step["env"] and r["value"] == step["reward"]
        assert np.array_equal(np.array(r["action"], step["action"].dtype), step["action"].ravel())
        assert np.array_equal(np.array(r["observation"], step["observation"].dtype),
                              step["observation"].ravel())
    logs = [json.loads(m.data) for m in msgs["/episode/log"]]
    assert len(logs) == 2 * 3 and all(entry["level"] == 2 for entry in logs)
    assert sum("end: return" in entry["message"] for entry in logs) == 3
    for m in msgs["/episode/log"]:
        stamp = json.loads(m.data)["timestamp"]
        assert stamp["sec"] * 10**9 + stamp["nsec"] == m.log_time
    # /camera: one JPEG per frame of the 2 recorded episodes (after reset + each step), 480x480
    import cv2

    frames = [CompressedImage.FromString(m.data) for m in msgs["/camera"]]
    assert len(frames) == result.lengths[0] + 1 + result.lengths[1] + 1
    assert {f.format for f in frames} == {"jpeg"}
    for f, m in zip(frames, msgs["/camera"], strict=True):
        assert f.timestamp.ToNanoseconds() == m.log_time
    image = cv2.imdecode(np.frombuffer(frames[0].data, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (480, 480, 3)


def test_per_step_time_is_synthetic_episode_after_episode_at_the_envs_dt(filmed):
    _, path, _, result, _ = filmed
    _, msgs = _messages(path)
    by_episode: dict[int, list[int]] = {}
    for m in msgs["/episode/reward"]:
        by_episode.setdefault(json.loads(m.data)["episode"], []).append(m.log_time)
    dt_ns = 40_000_000  # InvertedPendulum-v5: timestep 0.02 s x frame_skip 2
    for k, times in by_episode.items():
        assert np.all(np.diff(sorted(times)) == dt_ns), k
    starts = [min(by_episode[k]) for k in range(3)]
    ends = [max(by_episode[k]) for k in range(3)]
    assert all(ends[k] < starts[k + 1] for k in range(2))  # one after another, never overlapping
    assert len({starts[1] - starts[0], starts[2] - starts[1]}) == 1  # a fixed slot per episode
    frames_ep0 = [m.log_time for m in msgs["/camera"]][: result.lengths[0] + 1]
    assert frames_ep0 == [starts[0] + j * dt_ns for j in range(result.lengths[0] + 1)]


def test_a_log_with_frames_reads_audits_and_replays(filmed):
    zoo, path, lite_path, result, lite = filmed
    log = read_log(path)
    assert log.frames == result.lengths[0] + result.lengths[1] + 2
    assert audit(path).episodes == 3
    assert audit(path, replay=True, zoo=zoo).replayed
    assert read_log(lite_path).frames == 0 and audit(lite_path).episodes == 3


def test_lite_log_holds_only_the_audit_channels_and_the_same_result(filmed):
    _, path, lite_path, result, lite = filmed
    channels, _ = _messages(lite_path)
    assert set(channels) == {"/steps", "/episode"}
    assert lite.returns == result.returns and lite.lengths == result.lengths
    assert lite_path.stat().st_size < path.stat().st_size


def _with_extra(src, dst, topic, schema, message_encoding, data):
    """Copy a log (record by record) and add one channel with one crafted message."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start()
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        ids, chans = {}, {}
        for s, c, m in reader.iter_messages(log_time_order=False):
            if s.id not in ids:
                ids[s.id] = w.register_schema(s.name, s.encoding, s.data)
            if c.id not in chans:
                chans[c.id] = w.register_channel(c.topic, c.message_encoding, ids[s.id])
            w.add_message(chans[c.id], log_time=m.log_time, publish_time=m.publish_time,
                          sequence=m.sequence, data=m.data)
        sid = w.register_schema(*schema)
        cid = w.register_channel(topic, message_encoding, sid)
        w.add_message(cid, log_time=1, publish_time=1, sequence=0, data=data)
        w.finish()


def test_crafted_foxglove_channels_and_frames_are_refused_naming_the_problem(filmed, tmp_path,
                                                                              monkeypatch):
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap_protobuf.schema import build_file_descriptor_set

    import eval_harness.mcap_log as mcap_log

    _, _, lite_path, _, _ = filmed
    proto = ("foxglove.CompressedImage", "protobuf",
             build_file_descriptor_set(CompressedImage).SerializeToString())
    png_magic_jpeg = CompressedImage(format="png", data=b"\xff\xd8\xff\xe0" + b"x" * 20)
    cases = {
        "garbage frame": ("/camera", proto, "protobuf", b"\xff\xff\xff\xff\xff",
                          "not a foxglove.CompressedImage"),
        "bmp frame": ("/camera", proto, "protobuf",
                      CompressedImage(format="bmp", data=b"BM..").SerializeToString(),
                      "format 'bmp' is not 'jpeg' or 'png'"),
        "mislabelled frame": ("/camera", proto, "protobuf", png_magic_jpeg.SerializeToString(),
                              "not a png image"),
        "camera as json": ("/camera", ("foxglove.CompressedImage", "jsonschema", b"{}"), "json",
                           b"{}", "channel /camera declares schema 'foxglove.CompressedImage' "
                                  "(jsonschema, messages json)"),
        "reward as protobuf": ("/episode/reward", proto, "protobuf", b"",
                               "channel /episode/reward declares schema"),
        # older logs' per-step vectors: no longer written, still checked when present
        "legacy action as protobuf": ("/episode/action", proto, "protobuf", b"",
                                      "channel /episode/action declares schema"),
    }
    for name, (topic, schema, enc, data, match) in cases.items():
        bad = tmp_path / f"{name.replace(' ', '_')}.mcap"
        _with_extra(lite_path, bad, topic, schema, enc, data)
        with pytest.raises(McapFormatError, match=re.escape(match)):
            read_log(bad)
    # a JSON view is not decoded, but its size is bounded like every message
    big = tmp_path / "big_reward.mcap"
    _with_extra(lite_path, big, "/episode/reward",
                ("jumpstart.Reward", "jsonschema", b"{}"), "json", b'{"value": 1}' + b" " * 4096)
    assert read_log(big).frames == 0  # within the limit: accepted, never parsed
    monkeypatch.setattr(mcap_log, "MAX_MESSAGE_BYTES", 1024)
    with pytest.raises(McapFormatError, match="over the 1024-byte limit per message"):
        read_log(big)
    monkeypatch.undo()
    # frames count: over MAX_FRAMES is refused
    ok = tmp_path / "one_frame.mcap"
    jpeg = CompressedImage(format="jpeg", data=b"\xff\xd8\xff\xe0rest").SerializeToString()
    _with_extra(lite_path, ok, "/camera", proto, "protobuf", jpeg)
    assert read_log(ok).frames == 1
    import eval_harness.foxglove_channels as fc

    monkeypatch.setattr(fc, "MAX_FRAMES", 0)
    with pytest.raises(McapFormatError, match="more than 0 frames"):
        read_log(ok)


def _message_indexes_point_at_their_messages(path):
    """Every MessageIndex entry of every chunk is a Message record of its channel at its time,
    and every message of a chunk is indexed once."""
    import struct

    import zstandard
    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        records = list(StreamReader(f, emit_chunks=True).records)
    checked = 0
    for i, rec in enumerate(records):
        if not isinstance(rec, Chunk):
            continue
        data = zstandard.ZstdDecompressor().decompress(rec.data, rec.uncompressed_size)
        messages, pos = set(), 0
        while pos < len(data):
            op, length = struct.unpack_from("<BQ", data, pos)
            if op == 0x05:
                messages.add(pos)
            pos += 9 + length
        indexed = set()
        for idx in records[i + 1:]:
            if not isinstance(idx, MessageIndex):
                break
            for when, offset in idx.records:
                op, _, channel, _, log_time = struct.unpack_from("<BQHIQ", data, offset)
                assert (op, channel, log_time) == (0x05, idx.channel_id, when)
                indexed.add(offset)
            checked += len(idx.records)
        assert indexed == messages
    return checked


def test_step_messages_bypass_add_message_but_read_back_as_if_written_by_it(tmp_path, monkeypatch):
    """The batched chunk path (pinned mcap) writes what ``Writer.add_message`` would: the same
    messages, statistics and a valid message index; the fallback is ``add_message`` itself."""
    import io
    import types

    from mcap.reader import make_reader
    from mcap.writer import Writer

    import eval_harness.foxglove_channels as fc
    import eval_harness.mcap_log as mcap_log
    from eval_harness.mcap_log import McapLogger

    assert fc._ChunkAppender(Writer(io.BytesIO())).available  # not silently off
    monkeypatch.setattr(mcap_log, "time", types.SimpleNamespace(time_ns=lambda: 1_766_000_000 * 10**9))
    rng = np.random.default_rng(0)

    def write(path):
        log = McapLogger(path, {"policy_id": "x"}, {}, dt_s=0.04, time_limit=50)
        for t in range(60):  # 3 envs; episode k on env k % 3, 20 steps each
            k = [t // 20 * 3 + j for j in range(3)]
            log.steps(env_indices=[0, 1, 2], episodes=k, ts=[t % 20] * 3,
                      observations=rng.standard_normal((3, 5)).astype(np.float32),
                      actions=rng.integers(0, 4, (3,)), rewards=[0.5, -1.25, float(t)],
                      terminated=[False] * 3, truncated=[t % 20 == 19] * 3)
            if t % 20 == 19:
                for j in range(3):
                    log.episode_end(env_index=j, episode=k[j], seed=k[j], episode_return=0.0,
                                    length=20, terminated=False)
        return log.finish({"returns": "[]"})

    def read(path):
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            topic = {c.id: c.topic for c in summary.channels.values()}
            msgs = sorted((topic[c.id], m.sequence, m.log_time, m.publish_time,
                           m.data if topic[c.id] == "/episode/reward" else b"")
                          for _, c, m in reader.iter_messages())
            counts = {topic[i]: n for i, n in summary.statistics.channel_message_counts.items()}
            return msgs, counts, summary.statistics.message_count

    fast = read(write(tmp_path / "fast.mcap"))
    rng = np.random.default_rng(0)
    monkeypatch.setattr(fc._ChunkAppender, "__init__",
                        lambda self, w: setattr(self, "_w", w) or setattr(self, "available", False))
    slow = read(write(tmp_path / "slow.mcap"))
    steps = [m for m in fast[0] if m[0] == "/episode/reward"]
    assert len(steps) == 180 and [m[1] for m in steps] == list(range(180))
    assert fast == slow and fast[1]["/episode/reward"] == 180
    assert _message_indexes_point_at_their_messages(tmp_path / "fast.mcap") == fast[2]
    doc = json.loads(steps[0][4])
    assert set(doc) == {"value", "return", "episode", "t", "env", "action", "observation"}
    assert len(doc["observation"]) == 5 and isinstance(doc["action"][0], int)


def test_numbers_text_round_trips_each_dtype_and_nulls_non_finite_values():
    from eval_harness.foxglove_channels import numbers_text

    cases = [np.array([[0.1, 2.0], [np.nan, -np.inf]]), np.array([[0.1, 1e-45, 3.4e38]], np.float32),
             np.array([[2**62, -5], [0, 1]]), np.array([[True], [False]]), np.array([[7]], np.uint8),
             np.array([[1e300, -1e-300, 5e-324]]), np.array([[1.5, np.nan]], np.float32),
             np.array([[0.25, 0.1]], np.float16), np.array([[2**64 - 1]], np.uint64),
             np.asfortranarray(np.arange(6.0).reshape(2, 3)), np.zeros((2, 0))]
    for a in cases:
        out = numbers_text(a)
        assert len(out) == len(a)
        for text, row in zip(out, a, strict=True):
            back = json.loads(b"[" + text + b"]")
            assert len(back) == len(row)
            for x, y in zip(back, row, strict=True):
                assert (x is None) == (not np.isfinite(y)), (a.dtype, text)
                assert x is None or np.array(x, a.dtype) == y, (a.dtype, text)
    assert numbers_text(np.array([[0.1, 3]], np.float32)) == [b"0.1,3.0"]  # float32's shortest
    assert numbers_text(np.array([[0.1, 3]])) == [b"0.1,3.0"]
    assert numbers_text(np.array([[True, False]])) == [b"1,0"]  # numbers, not JSON booleans
    assert numbers_text(np.zeros((0, 3))) == [] and numbers_text(np.zeros((2, 0))) == [b"", b""]
    rng = np.random.default_rng(1)  # float32 from all magnitudes convert back exactly
    wide = (rng.standard_normal((500, 8)) * 10.0 ** rng.integers(-40, 38, (500, 8))).astype(np.float32)
    back = np.array([json.loads(b"[" + t + b"]") for t in numbers_text(wide)], np.float32)
    assert np.array_equal(back, wide)


def test_step_messages_carry_each_field_exactly_for_each_dtype():
    from eval_harness.foxglove_channels import step_messages

    rng = np.random.default_rng(2)
    n = 7
    base = dict(rewards=list(rng.standard_normal(n)), returns=list(rng.standard_normal(n) * 1e3),
                episodes=list(range(n)), ts=list(range(100, 100 + n)), envs=[3] * n)
    cases = [(rng.standard_normal((n, 2)).astype(np.float32), rng.standard_normal((n, 4))),
             (rng.integers(-3, 3, (n, 1)), rng.standard_normal((n, 3)).astype(np.float32)),
             (rng.standard_normal((n, 1)), None),
             (rng.integers(0, 2, (n, 1)).astype(bool), rng.integers(0, 255, (n, 5)).astype(np.uint8)),
             (np.full((n, 1), np.nan, np.float32), rng.standard_normal((n, 4)))]
    for acts, obs in cases:
        msgs = step_messages(**base, actions=acts, observations=obs)
        assert len(msgs) == n
        for j, doc in enumerate(map(json.loads, msgs)):
            assert doc["value"] == base["rewards"][j] and doc["return"] == base["returns"][j]
            assert (doc["episode"], doc["t"], doc["env"]) == (j, 100 + j, 3)
            if np.isnan(acts).all():
                assert doc["action"] == [None]  # non-finite: null, still valid JSON
            else:
                assert np.array_equal(np.array(doc["action"], acts.dtype), acts[j])
            assert obs is None and "observation" not in doc or \
                np.array_equal(np.array(doc["observation"], obs.dtype), obs[j])
    assert step_messages([], [], [], [], [], np.zeros((0, 1)), None) == []


def test_steps_chunk_text_is_the_json_of_the_step_dicts():
    """The ``/steps`` items are formatted in one pass; they parse to the dicts the JSON encoder
    wrote before (rewards exactly, numpy bools as JSON booleans); a non-finite reward falls back
    to the encoder (its NaN/Infinity)."""
    from eval_harness.mcap_log import _steps_text

    rng = np.random.default_rng(3)
    rewards = [float(x) for x in rng.standard_normal(6) * 10.0 ** rng.integers(-30, 30, 6)]
    cols = ([0, 1, 2, 0, 1, 2], [0, 1, 2, 3, 4, 5], [5, 0, 7, 6, 1, 8], rewards,
            [False, np.bool_(True), False, True, False, False], [False] * 5 + [np.True_])
    docs = json.loads(b"[" + _steps_text(*cols) + b"]")
    keys = ("env", "episode", "t", "reward", "terminated", "truncated")
    assert docs == [dict(zip(keys, (int(e), k, t, r, bool(te), bool(tr)), strict=True))
                    for e, k, t, r, te, tr in zip(*cols, strict=True)]
    assert _steps_text(*cols[:3], [1.0, float("nan"), 0, 0, 0, 0], *cols[4:]) is None


def test_appender_keeps_the_index_entries_add_message_made_in_the_same_chunk(tmp_path):
    """A message written through ``add_message`` on a channel, then a batch through the appender
    into the same chunk: both are indexed (the appender takes over the writer's index entries)."""
    from mcap.writer import Writer

    from eval_harness.foxglove_channels import _ChunkAppender

    path = tmp_path / "mixed.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        chan = w.register_channel("/x", "json", w.register_schema("s", "jsonschema", b"{}"))
        w.add_message(chan, log_time=5, publish_time=5, sequence=0, data=b'{"a":0}')
        _ChunkAppender(w).add(chan, 1, np.array([6, 7], np.int64), [b'{"a":1}', b'{"a":22}'])
        w.finish()
    assert _message_indexes_point_at_their_messages(path) == 3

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

    import eval_harness.mcap_read as mcap_log  # the reader's limits live there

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
    import eval_harness.mcap_writer as mcap_log  # the writer's clock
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
    from eval_harness.mcap_writer import _steps_text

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


# --- the view is audited: every channel a viewer shows, against /steps and /episode ---------


def _forge(src, dst, edit=None, channels=None):
    """Copy a log message by message (metadata kept, every channel registered up front).

    ``edit(topic, log_time, data)`` returns the ``(topic, log_time, data)`` messages to write
    in its place (``[]`` drops it); ``channels`` adds topics: ``{topic: ((schema name,
    encoding, data), message encoding)}``.
    """
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = Writer(g)
        w.start()
        for m in reader.iter_metadata():
            w.add_metadata(m.name, dict(m.metadata))
        declared = {}
        for c in summary.channels.values():
            s = summary.schemas[c.schema_id]
            declared[c.topic] = ((s.name, s.encoding, s.data), c.message_encoding)
        declared.update(channels or {})
        schema_ids, ids = {}, {}
        for topic, (schema, encoding) in declared.items():
            if schema not in schema_ids:
                schema_ids[schema] = w.register_schema(*schema)
            ids[topic] = w.register_channel(topic, encoding, schema_ids[schema])
        seq = dict.fromkeys(ids, 0)
        for _, c, m in reader.iter_messages(log_time_order=False):
            out = ([(c.topic, m.log_time, m.data)] if edit is None
                   else edit(c.topic, m.log_time, m.data))
            for topic, when, data in out:
                w.add_message(ids[topic], log_time=when, publish_time=when, sequence=seq[topic],
                              data=data)
                seq[topic] += 1
        w.finish()


def _on_reward(change, episode=None, t=None):
    """An ``edit`` applying ``change(doc)`` to the /episode/reward messages of one episode/step."""
    def edit(topic, when, data):
        if topic == "/episode/reward":
            doc = json.loads(data)
            if episode in (None, doc["episode"]) and t in (None, doc["t"]):
                change(doc)
                return [(topic, when, json.dumps(doc).encode())]
        return [(topic, when, data)]
    return edit


def _on_log(change):
    def edit(topic, when, data):
        if topic == "/episode/log":
            doc = change(json.loads(data))
            return [] if doc is None else [(topic, when, json.dumps(doc).encode())]
        return [(topic, when, data)]
    return edit


def _camera_frames(path, result):
    """Log times of the /camera frames, by episode (episode 0's first, as recorded)."""
    _, msgs = _messages(path)
    times = sorted(m.log_time for m in msgs["/camera"])
    n0 = result.lengths[0] + 1
    return times[:n0], times[n0:]


def _view_cases(path, result):
    frames0, frames1 = _camera_frames(path, result)
    last1 = result.lengths[1]

    def drop_step(topic, when, data):
        doc = json.loads(data) if topic == "/episode/reward" else {}
        return [] if (doc.get("episode"), doc.get("t")) == (2, 5) else [(topic, when, data)]

    def retime(topic, when, data):
        doc = json.loads(data) if topic == "/episode/reward" else {}
        shift = 1_000_000 if (doc.get("episode"), doc.get("t")) == (1, 4) else 0
        return [(topic, when + shift, data)]

    def end_text(old, new):
        def change(doc):
            if doc["message"].startswith("episode 0 end"):
                doc["message"] = doc["message"].replace(old, new)
            return doc
        return change

    def drop_frame(at):
        return lambda topic, when, data: ([] if topic == "/camera" and when == at
                                          else [(topic, when, data)])

    def move_frame(topic, when, data):
        if topic == "/camera" and when == frames0[0]:
            return [(topic, frames1[0] + (frames1[0] - frames0[0]), data)]  # into episode 2's slot
        return [(topic, when, data)]

    def extra_channel(topic, when, data):
        out = [(topic, when, data)]
        if topic == "/episode" and json.loads(data)["episode"] == 0:
            out.append(("/episode/score", when, b'{"normalized_score": 99.0}'))
        return out

    score = {"/episode/score": (("jumpstart.Score", "jsonschema", b"{}"), "json")}
    first_end = "end: return "
    return {
        "reward raised by 100": (_on_reward(lambda d: d.update(value=d["value"] + 100), 1, 3), None,
                                 r"episode 1, step 3: /episode/reward shows value 101\.0, the "
                                 r"logged reward is 1\.0"),
        "returns raised by 100": (_on_reward(lambda d: d.update({"return": d["return"] + 100}), 2),
                                  None, r"episode 2, step 0: /episode/reward shows return 101\.0, "
                                        r"the return so far is 1\.0"),
        "action": (_on_reward(lambda d: d["action"].__setitem__(0, d["action"][0] + 0.5), 0, 2),
                   None, r"episode 0, step 2: /episode/reward shows action \[\S+\], the logged "
                         r"action is"),
        "observation": (_on_reward(lambda d: d["observation"].__setitem__(2, 9.0), 0, 1), None,
                        "episode 0, step 1: /episode/reward shows an observation other than the "
                        "logged one"),
        "env": (_on_reward(lambda d: d.update(env=7), 1), None,
                "episode 1, step 0: /episode/reward shows env 7, the step ran on env"),
        "extra field": (_on_reward(lambda d: d.update(score=1.0), 0, 0), None,
                        r"episode 0, step 0: /episode/reward shows fields \['score'\] the logger "
                        "does not write"),
        "dropped step": (drop_step, None, rf"episode 2: /episode/reward shows "
                                          rf"{result.lengths[2] - 1} of its {result.lengths[2]} "
                                          "logged steps"),
        "retimed step": (retime, None, r"episode 1, step 4: /episode/reward: shown at \d+ ns, "
                                       r"where its episode's other steps put it at \d+ ns"),
        "end return": (_on_log(end_text(first_end, first_end + "1")), None,
                       r"episode 0: /episode/log end shows \{'message': 'episode 0 end: return "
                       r"1\d+"),
        "end length": (_on_log(end_text(f"{result.lengths[0]} steps", "999 steps")), None,
                       "episode 0: /episode/log end shows .*999 steps"),
        "dropped start": (_on_log(lambda d: None if d["message"].startswith("episode 1 start")
                                  else d), None, "episode 1: /episode/log shows no start"),
        "dropped frame": (drop_frame(frames1[-1]), None,
                          rf"episode 1: /camera shows {last1} frames; its {last1} logged steps "
                          rf"make {last1 + 1}"),
        "frame moved": (move_frame, None, r"episode 0: /camera shows \d+ frames"),
        "unknown channel": (extra_channel, score, "channel /episode/score is not one the logger "
                                                  "writes"),
    }


@pytest.mark.parametrize("case", ["reward raised by 100", "returns raised by 100", "action",
                                  "observation", "env", "extra field", "dropped step",
                                  "retimed step", "end return", "end length", "dropped start",
                                  "dropped frame", "frame moved", "unknown channel"])
def test_a_forged_view_fails_the_audit_naming_the_channel(filmed, tmp_path, case):
    """/steps and /episode untouched, so only the Foxglove view lies: plain audit and replay
    both fail, naming the channel, the episode (and step) and what differs."""
    from eval_harness import AuditError

    zoo, path, _, result, _ = filmed
    # InvertedPendulum pays 1.0 a step until it falls: the matches below rely on it
    steps = read_log(path).steps
    assert steps[1][3]["reward"] == steps[2][0]["reward"] == 1.0 and min(result.lengths) > 5
    edit, channels, match = _view_cases(path, result)[case]
    bad = tmp_path / "forged.mcap"
    _forge(path, bad, edit, channels)
    for kwargs in ({}, {"replay": True, "zoo": zoo}):
        with pytest.raises(AuditError, match=match) as ei:
            audit(bad, **kwargs)
        assert len(ei.value.problems) <= 3, ei.value.problems  # named, not a flood
    if case == "reward raised by 100":  # at the CLI: one line, exit 2
        import subprocess

        from conftest import ROOT

        done = subprocess.run([str(ROOT / ".venv/bin/jumpstart-eval"), "audit", str(bad)],
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 2 and "Traceback" not in done.stderr
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and "/episode/reward shows value 101.0" in lines[0]


def test_an_honest_copy_of_the_view_passes(filmed, tmp_path):
    """The forging helper itself changes nothing the audit reads: its plain copy passes."""
    _, path, _, _, _ = filmed
    copy = tmp_path / "copy.mcap"
    _forge(path, copy)
    assert audit(copy).episodes == 3


@pytest.mark.parametrize("data, match", [
    (b"not json", "/episode/reward message .* is not JSON"),
    (b'{"value": 1.0, "return": 1.0, "t": 0, "env": 0}', "'episode' = None is not an integer"),
    (b'{"value": true, "return": 1.0, "episode": 0, "t": 0, "env": 0}', "'value' = True has "
                                                                       "the wrong type"),
    (b'{"return": 1.0, "episode": 0, "t": 0, "env": 0}', "lacks 'value'"),
])
def test_a_malformed_view_message_is_a_format_error(filmed, tmp_path, data, match):
    _, path, _, _, _ = filmed

    def edit(topic, when, old):
        if topic == "/episode/reward" and json.loads(old)["t"] == 3:
            return [(topic, when, data)]
        return [(topic, when, old)]

    bad = tmp_path / "malformed.mcap"
    _forge(path, bad, edit)
    read_log(bad)  # the reader bounds the view; the audit decodes it
    with pytest.raises(McapFormatError, match=match):
        audit(bad)


def test_a_log_that_changes_between_the_two_reads_is_refused(filmed):
    from eval_harness.foxglove_audit import audit_view

    _, path, _, _, _ = filmed
    log = read_log(path)
    assert audit_view(path, log) == []
    log.sha256 = "0" * 64  # what a file rewritten after the first read would give
    with pytest.raises(McapFormatError, match="changed while it was audited"):
        audit_view(path, log)


def _legacy(src, dst, forge=None):
    """The log as written before 2026-12-18: /episode/reward without action and observation,
    which were ``jumpstart.Vector`` messages on /episode/action and /episode/observation."""
    vector = json.dumps({"title": "jumpstart.Vector", "type": "object",
                         "properties": {"values": {"type": "array", "items": {"type": "number"}},
                                        "episode": {"type": "integer"},
                                        "t": {"type": "integer"}}}).encode()
    channels = {t: (("jumpstart.Vector", "jsonschema", vector), "json")
                for t in ("/episode/action", "/episode/observation")}

    def edit(topic, when, data):
        if topic != "/episode/reward":
            return [(topic, when, data)]
        doc = json.loads(data)
        action, obs = doc.pop("action"), doc.pop("observation")
        k, t = doc["episode"], doc["t"]
        out = [(topic, when, json.dumps(doc).encode())]
        for name, values in (("/episode/action", action), ("/episode/observation", obs)):
            if forge is not None:
                values = forge(name, k, t, values)
            out.append((name, when, json.dumps({"values": values, "episode": k, "t": t}).encode()))
        return out

    _forge(src, dst, edit, channels)


def test_older_logs_with_action_and_observation_channels_read_and_audit(filmed, tmp_path):
    zoo, path, _, result, _ = filmed
    old = tmp_path / "legacy.mcap"
    _legacy(path, old)
    log = read_log(old)
    assert {"/episode/action", "/episode/observation"} <= set(log.topics)
    assert audit(old).episodes == 3
    for channel, match in (("/episode/action", r"episode 0, step 2: /episode/action shows values "
                                                r"\[\S+\], the logged action is"),
                           ("/episode/observation", r"episode 0, step 2: /episode/observation "
                                                     r"shows values \[.*\], the logged observation")):
        def forge(name, k, t, values, channel=channel):
            return [v + 1 for v in values] if (name, k, t) == (channel, 0, 2) else values

        bad = tmp_path / f"legacy-{channel.rsplit('/', 1)[1]}.mcap"
        _legacy(path, bad, forge)
        from eval_harness import AuditError

        with pytest.raises(AuditError, match=match):
            audit(bad, replay=True, zoo=zoo)


def test_a_first_to_finish_run_with_video_passes_the_view_audit(filmed, tmp_path):
    """Discarded episodes keep their frames (one after reset and after each logged step): an
    honest view. Seeds are tried until a filmed episode is among the discarded ones."""
    zoo, _, _, _, _ = filmed
    for seed in range(6):
        proto = Protocol(episodes=3, seed=seed, num_envs=4, episode_selection="first-to-finish")
        path = tmp_path / f"ftf-{seed}.mcap"
        evaluate(PID, proto, zoo=zoo, progress=False, mcap_path=path,
                 video_dir=tmp_path / f"v{seed}", video_episodes=3)
        log = read_log(path)
        assert log.frames > 0 and audit(path).episodes == 3
        if set(log.result["discarded_episodes"]) & {0, 1, 2}:
            break
    else:
        pytest.fail("no seed of 0..5 discards a filmed episode")

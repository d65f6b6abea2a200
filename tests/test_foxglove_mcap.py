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
    "/episode/action": ("jumpstart.Vector", "jsonschema", "json"),
    "/episode/observation": ("jumpstart.Vector", "jsonschema", "json"),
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
    assert len(rewards) == sum(result.lengths) == len(msgs["/episode/action"])
    assert len(msgs["/episode/observation"]) == sum(result.lengths)
    for k, (ret, length) in enumerate(zip(result.returns, result.lengths, strict=True)):
        mine = [r for r in rewards if r["episode"] == k]
        assert [r["t"] for r in mine] == list(range(length))
        assert mine[-1]["return"] == pytest.approx(ret, rel=1e-12)
        assert sum(r["value"] for r in mine) == pytest.approx(ret, rel=1e-12)
    assert all(len(json.loads(m.data)["values"]) == 1 for m in msgs["/episode/action"])
    assert all(len(json.loads(m.data)["values"]) == 4 for m in msgs["/episode/observation"])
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

"""The optional rollout preview (``preview.mp4``) published with a policy: rendered by the
harness, hashed in the manifest, folded into the folder digest, verified on read; bad files
refused before anything is written."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import CONTINUOUS, artifact_folder, leaves_unchanged, reweighted_run, tree_snapshot

import jumpstart_zoo as jz
from jumpstart_zoo.artifacts.layout import artifact_path
from jumpstart_zoo.errors import ArtifactError, IntegrityError, ManifestError
from jumpstart_zoo.hashing import sha256_file

BIN = Path(sys.executable).parent
PID = f"iql/{CONTINUOUS}/seed-0"


@pytest.fixture
def zoo(run_dirs, tmp_path):
    """A zoo whose manifest table predates the preview: one policy without one."""
    z = tmp_path / "zoo"
    jz.publish(run_dirs[("bc", CONTINUOUS)], zoo=z, verify=False)
    return z


def test_publish_with_video_attaches_a_short_hashed_preview(zoo, run_dirs):
    proc = subprocess.run([str(BIN / "jumpstart-zoo"), "publish", str(run_dirs[("iql", CONTINUOUS)]),
                           "--zoo", str(zoo), "--with-video", "--json"],
                          capture_output=True, text=True, timeout=600,
                          env={**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa")})
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and "Exception ignored" not in proc.stderr
    row = jz.info(PID, zoo=zoo).row
    folder = artifact_folder(zoo, PID)
    clip = folder / "preview.mp4"
    assert row["preview_sha256"] == sha256_file(clip) and row["preview_size"] == clip.stat().st_size
    hashes = {s: row[f"{s}_sha256"] for s in ("model", "config", "provenance", "card", "preview")}
    assert row["artifact_path"] == artifact_path(PID, hashes)  # the preview is in the digest
    import av

    with av.open(str(clip)) as c:
        stream = c.streams.video[0]
        frames = sum(1 for _ in c.decode(stream))
        rate = float(stream.average_rate)
        assert stream.codec_context.name == "h264" and stream.codec_context.pix_fmt == "yuv420p"
    assert 1 <= frames <= int(rate * 4.0) + 1
    assert "preview.mp4" in (folder / "README.md").read_text()
    assert jz.Registry(zoo).preview(PID) == clip.read_bytes()
    assert jz.Registry(zoo).preview(f"bc/{CONTINUOUS}/seed-0") is None
    info = subprocess.run([str(BIN / "jumpstart-zoo"), "info", PID, "--zoo", str(zoo), "--json"],
                          capture_output=True, text=True, timeout=120)
    assert any(f["name"] == "preview.mp4" for f in json.loads(info.stdout)["files"])
    with open(clip, "r+b") as f:  # one changed byte
        f.seek(100)
        byte = f.read(1)
        f.seek(100)
        f.write(bytes([byte[0] ^ 1]))
    with pytest.raises(IntegrityError):
        jz.Registry(zoo).preview(PID)


@pytest.mark.parametrize("make, match", [
    (lambda p: p.write_bytes(b"GIF89a" + b"\0" * 64), "not an MP4"),
    (lambda p: p.symlink_to("/dev/zero"), "regular file"),
    (lambda p: os.mkfifo(p), "regular file"),
])
def test_a_bad_preview_file_is_one_error_and_writes_nothing(zoo, run_dirs, tmp_path, make, match):
    bad = tmp_path / "clip.mp4"
    make(bad)
    before = tree_snapshot(zoo)
    with pytest.raises(ArtifactError, match=match):
        jz.publish(run_dirs[("iql", CONTINUOUS)], zoo=zoo, preview=bad, verify=False)
    assert tree_snapshot(zoo) == before
    proc = subprocess.run([str(BIN / "jumpstart-zoo"), "publish", str(run_dirs[("iql", CONTINUOUS)]),
                           "--zoo", str(zoo), "--preview", str(bad)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert tree_snapshot(zoo) == before


def test_a_preview_over_32_mib_is_refused_unread_and_writes_nothing(zoo, run_dirs, tmp_path):
    """A sparse MP4 (a valid ``ftyp`` box, then zeros) one byte over the cap: one ArtifactError at
    the API and exit 2 at the CLI, the zoo unchanged; a file of exactly the cap passes the check."""
    from jumpstart_zoo.registry.publish import MAX_PREVIEW_BYTES, check_preview

    assert MAX_PREVIEW_BYTES == 32 * 1024**2
    ftyp = (24).to_bytes(4, "big") + b"ftypisom" + (512).to_bytes(4, "big") + b"isomiso2"
    clips = tmp_path / "clips"
    clips.mkdir()
    for name, size in (("at_cap.mp4", MAX_PREVIEW_BYTES), ("over.mp4", MAX_PREVIEW_BYTES + 1)):
        with open(clips / name, "wb") as f:
            f.write(ftyp)
            f.truncate(size)  # sparse: no disk used
    assert check_preview(clips / "at_cap.mp4") == clips / "at_cap.mp4"
    match = f"the preview is {MAX_PREVIEW_BYTES + 1} bytes; at most {MAX_PREVIEW_BYTES}"
    with leaves_unchanged(zoo, clips), pytest.raises(ArtifactError, match=match):
        jz.publish(run_dirs[("iql", CONTINUOUS)], zoo=zoo, preview=clips / "over.mp4", verify=False)
    with leaves_unchanged(zoo, clips) as cwd:
        proc = subprocess.run([str(BIN / "jumpstart-zoo"), "publish", str(run_dirs[("iql", CONTINUOUS)]),
                               "--zoo", str(zoo), "--preview", str(clips / "over.mp4")],
                              capture_output=True, text=True, timeout=300, cwd=cwd)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and match in lines[0], proc.stderr


def _frames(clip):
    """Every frame of an MP4, decoded to RGB arrays."""
    import av

    with av.open(str(clip)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]


def test_the_preview_shows_the_published_weights(zoo, run_dirs, tmp_path):
    """The published preview is, frame for frame, the rollout of the policy loaded back from the
    zoo (``jz.load``, its verified published bytes) rendered again through the harness, and it
    differs from the same episode rolled out by the run's weights before they were changed."""
    import numpy as np

    from eval_harness.plugin import render_preview
    from eval_harness.protocol import Protocol, save_protocol

    protocol = str(save_protocol(Protocol(episodes=1, num_envs=1, max_episode_steps=40,
                                          name="preview-check"), tmp_path / "p.json"))
    original = run_dirs[("iql", CONTINUOUS)]
    changed = reweighted_run(original, tmp_path / "reweighted", 1.3)  # other weights, same id
    jz.publish(changed, zoo=zoo, with_video=True, protocol=protocol, verify=False)
    published = _frames(artifact_folder(zoo, PID) / "preview.mp4")
    again = _frames(render_preview(jz.load(PID, zoo=zoo), tmp_path / "again.mp4",
                                   dataset=CONTINUOUS, protocol=protocol))
    before = _frames(render_preview(_policy_of(original), tmp_path / "before.mp4",
                                    dataset=CONTINUOUS, protocol=protocol))
    assert len(published) >= 5 and len(again) == len(published)
    assert all(np.array_equal(a, b) for a, b in zip(published, again, strict=True))
    assert any(not np.array_equal(a, b) for a, b in zip(published, before, strict=False))


def _policy_of(run_dir):
    """The policy of a run directory's own files (what ``render_run_preview`` rebuilds)."""
    from jumpstart_zoo.artifacts.files import read_run, read_tensors
    from jumpstart_zoo.backends import get_backend

    config, _ = read_run(run_dir)
    tensors = read_tensors((run_dir / "model.safetensors").read_bytes(),
                           (run_dir / "config.json").read_bytes(), str(run_dir / "model.safetensors"))
    backend = get_backend(config["backend"])
    return backend.policy(backend.build(config, tensors), config)


def test_a_crafted_preview_row_is_a_row_error(zoo):
    import pyarrow as pa
    from manifest_forge import forge, zoo_rows

    table = zoo_rows(zoo)
    i = table.column_names.index("preview_sha256")
    forge(zoo, table.set_column(i, "preview_sha256", pa.array(["not-a-hash"] * table.num_rows)))
    with pytest.raises(ManifestError, match="preview_sha256"):
        jz.list_policies(zoo=zoo)


def test_train_and_publish_with_video_previews_the_weights_it_publishes(minari_dir, tmp_path):
    """The path retrain-p95 --with-video takes for every seed."""
    from eval_harness.protocol import Protocol, save_protocol
    from jumpstart_zoo.train.pipeline import train_and_publish

    proto = str(save_protocol(Protocol(episodes=2, num_envs=2, name="quick"), tmp_path / "q.json"))
    zoo = tmp_path / "zoo"
    pid, evaluation = train_and_publish("iql", CONTINUOUS, steps=2, protocol=proto, zoo=zoo,
                                        d3rlpy_kwargs={"batch_size": 8}, show_progress=False,
                                        with_video=True, policy_id=f"iql/{CONTINUOUS}/seed-3")
    row = jz.info(pid, zoo=zoo).row
    assert row["preview_sha256"] and evaluation is not None
    clip = artifact_folder(zoo, pid) / "preview.mp4"
    assert clip.read_bytes()[4:8] == b"ftyp" and sha256_file(clip) == row["preview_sha256"]

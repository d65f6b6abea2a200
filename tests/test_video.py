"""Rollout videos: rendered from the scored run's own envs, browser-playable, nothing changed."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import CONTINUOUS, ROOT, tree_snapshot

import jumpstart_zoo as jz
from eval_harness import Protocol, evaluate
from eval_harness.errors import VideoError
from eval_harness.video import check_video_request, configure_gl, overlay

PID = f"bc/{CONTINUOUS}/seed-0"


@pytest.fixture
def zoo(run_dirs, tmp_path):
    z = tmp_path / "zoo"
    jz.publish([run_dirs[("bc", CONTINUOUS)]], zoo=z)
    return z


def _probe(path):
    """(codec, pix_fmt, width, height, frames, moov before mdat) of an MP4, read with PyAV."""
    import av

    with av.open(str(path)) as c:
        s = c.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(s)]
        info = (s.codec_context.name, s.codec_context.pix_fmt, s.width, s.height)
    data = path.read_bytes()
    return (*info, frames, data.find(b"moov") < data.find(b"mdat"))


def test_video_does_not_change_a_return_and_records_the_scored_episodes(zoo, tmp_path):
    proto = Protocol(episodes=4, seed=3, num_envs=2)
    plain = evaluate(PID, proto, zoo=zoo, progress=False)
    out = zoo / "videos" / PID  # the convention jumpstart-zoo info and the model card follow
    filmed = evaluate(PID, proto, zoo=zoo, progress=False, video_dir=out, video_episodes=3)
    # bit for bit: the same floats, the same lengths, seeds and flags
    assert np.array(filmed.returns).tobytes() == np.array(plain.returns).tobytes()
    assert (filmed.lengths, filmed.seeds, filmed.terminated) == (plain.lengths, plain.seeds,
                                                                 plain.terminated)
    assert filmed.videos == [str(out / f"episode-{k}.mp4") for k in range(3)]
    assert sorted(p.name for p in out.iterdir()) == ["episode-0.mp4", "episode-1.mp4",
                                                     "episode-2.mp4", "video.json"]
    index = json.loads((out / "video.json").read_text())
    assert index["policy_id"] == PID and index["protocol_id"] == proto.id
    for k, entry in enumerate(index["episodes"]):
        codec, pix_fmt, w, h, frames, faststart = _probe(out / entry["file"])
        assert (codec, pix_fmt, w % 2, h % 2, faststart) == ("h264", "yuv420p", 0, 0, True)
        assert len(frames) == plain.lengths[k] + 1 == entry["frames"]  # after reset + each step
        assert (frames[0].shape[0], frames[0].shape[1]) == (h, w) == (480, 480)
        assert entry["seed"] == 3 + k and entry["return"] == plain.returns[k]
        assert entry["length"] == plain.lengths[k]
        assert frames[0].std() > 5  # a rendered scene, not a blank frame


def test_overlay_draws_step_and_return_in_the_corner_only():
    frame = np.full((480, 480, 3), 120, dtype=np.uint8)
    a, b = overlay(frame, 0, 5, 1.0), overlay(frame, 0, 5, 2.0)
    assert frame.max() == 120  # the input is not drawn on
    band = a[:40, :240]
    assert band.max() == 255 and band.min() < 60  # white text on a darkened band
    assert not np.array_equal(a[:40], b[:40])  # the return is in the text
    assert np.array_equal(a[100:], frame[100:])  # the rest of the frame is untouched


def test_bad_video_requests_are_typed_errors_naming_the_value_and_range(tmp_path):
    (tmp_path / "a-file").write_text("x")
    cases = [((tmp_path / "v", 0, 5), "--video-episodes 0 .*from 1 to the protocol's 5"),
             ((tmp_path / "v", 6, 5), "--video-episodes 6 .*from 1 to the protocol's 5"),
             ((tmp_path / "v", True, 5), "--video-episodes True"),
             ((tmp_path / "a-file", 1, 5), "a-file.*a folder \\(this is a file\\)"),
             ((tmp_path / "a-file" / "sub", 1, 5), "a-file is a file")]
    for args, match in cases:
        with pytest.raises(VideoError, match=match):
            check_video_request(*args)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


def test_gl_backend_defaults_to_osmesa_without_a_display_and_refuses_unknown_ones(monkeypatch):
    for var in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(var, raising=False)
    assert configure_gl() == "osmesa"  # libosmesa6: scripts/system_packages.sh
    assert os.environ["MUJOCO_GL"] == os.environ["PYOPENGL_PLATFORM"] == "osmesa"
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.delenv("PYOPENGL_PLATFORM")
    assert configure_gl() == "egl" and os.environ["PYOPENGL_PLATFORM"] == "egl"
    monkeypatch.setenv("MUJOCO_GL", "vulkan")
    with pytest.raises(VideoError, match="MUJOCO_GL 'vulkan'.*osmesa, egl, glfw"):
        configure_gl()


def test_cli_video_run_exits_cleanly_and_its_log_with_frames_audits(zoo, tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out, log = tmp_path / "out", tmp_path / "run.mcap"
    cli = [str(Path(sys.executable).parent / "jumpstart-eval")]
    run = subprocess.run([*cli, "run", PID, "--zoo", str(zoo), "--episodes", "2", "--num-envs", "2",
                          "--video", str(out), "--mcap", str(log)], capture_output=True, text=True,
                         env=env, cwd=ROOT, timeout=300)
    assert run.returncode == 0, run.stderr
    for bad in ("Traceback", "Exception ignored", "Error"):
        assert bad not in run.stderr, run.stderr
    assert f"video: {out / 'episode-1.mp4'}" in run.stdout.replace("\n", "")
    assert sorted(p.name for p in out.iterdir()) == ["episode-0.mp4", "episode-1.mp4", "video.json"]
    audit = subprocess.run([*cli, "audit", str(log), "--replay", "--zoo", str(zoo)],
                           capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert audit.returncode == 0 and "audit passed" in audit.stdout, audit.stderr
    assert "Traceback" not in audit.stderr and "Exception ignored" not in audit.stderr


@pytest.mark.parametrize("args, message", [
    (["--episodes", "2", "--video-episodes", "0"], "--video-episodes 0 is invalid; expected an "
                                                   "integer from 1 to the protocol's 2 episodes"),
    (["--episodes", "2", "--video-episodes", "3"], "--video-episodes 3 is invalid; expected an "
                                                   "integer from 1 to the protocol's 2 episodes"),
    (["--video-episodes", "1", "--no-video"], None),
    (["--episodes", "2", "FILE"], "(this is a file)"),
])
def test_cli_bad_video_input_is_one_line_exit_2_and_leaves_nothing(zoo, tmp_path, monkeypatch,
                                                                   capsys, args, message):
    from eval_harness import cli

    (tmp_path / "a-file").write_text("x")
    video = str(tmp_path / ("a-file" if "FILE" in args else "out"))
    args = [a for a in args if a != "FILE"]
    if "--no-video" in args:  # --video-episodes without --video
        argv, message = [a for a in args if a != "--no-video"], "to be given with --video OUT_DIR"
    else:
        argv = [*args, "--video", video]
    before = tree_snapshot(tmp_path)
    monkeypatch.setattr(sys, "argv", ["jumpstart-eval", "run", PID, "--zoo", str(zoo), *argv])
    with pytest.raises(SystemExit) as exc:
        cli.main()
    err = capsys.readouterr().err
    assert exc.value.code == 2 and message in " ".join(err.split()), err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert tree_snapshot(tmp_path) == before


def test_a_failure_after_the_episodes_leaves_no_video_and_no_folder(zoo, tmp_path, monkeypatch):
    import importlib

    ev = importlib.import_module("eval_harness.evaluate")

    def boom(*a, **k):
        raise RuntimeError("scoring failed")

    monkeypatch.setattr(ev, "minari_score", boom)
    out = tmp_path / "new" / "videos"
    with pytest.raises(RuntimeError, match="scoring failed"):
        evaluate(PID, Protocol(episodes=2), zoo=zoo, progress=False, video_dir=out,
                 mcap_path=tmp_path / "x.mcap")
    assert not (tmp_path / "new").exists() and not (tmp_path / "x.mcap").exists()
    assert not list(tmp_path.glob("*.incomplete"))


def test_info_lists_the_videos_of_a_policy_and_the_card_links_one(zoo, tmp_path, monkeypatch,
                                                                  capsys):
    from jumpstart_zoo.artifacts.model_card import render_card
    from jumpstart_zoo.cli import main
    from jumpstart_zoo.paths import policy_videos, video_link

    def info(*extra):
        monkeypatch.setattr(sys, "argv", ["jumpstart-zoo", "info", PID, "--zoo", str(zoo), *extra])
        main()
        return capsys.readouterr().out

    assert "video:" not in info() and json.loads(info("--json"))["videos"] == []
    evaluate(PID, Protocol(episodes=2), zoo=zoo, progress=False, video_dir=zoo / "videos" / PID)
    (zoo / "videos" / PID / "episode-7.mp4").symlink_to("/dev/zero")  # a link is not listed
    want = [str(zoo / "videos" / PID / f"episode-{k}.mp4") for k in (0, 1)]
    assert [str(p) for p in policy_videos(zoo, PID)] == want
    assert json.loads(info("--json"))["videos"] == want
    assert f"video: {want[0]}" in info().replace("\n", "")
    card = jz.info(PID, zoo=zoo)
    link = video_link(PID)
    text = render_card(PID, card.config, card.provenance, video=link)
    assert f"Rollout video: [{link}]({link})" in text
    assert "Rollout video" not in render_card(PID, card.config, card.provenance)
    folder = zoo / card.row["artifact_path"]
    assert (folder / link).resolve() == Path(want[0]).resolve()  # the link resolves from the card


def test_atari_frames_come_from_ales_screen_and_image_inputs_skip_the_observation_channel(
        minari_dir, tmp_path):
    from conftest import ATARI
    from mcap.reader import make_reader

    from jumpstart_zoo.train.d3rlpy_run import export_run, train

    run = train("bc", ATARI, n_steps=2, d3rlpy_kwargs={"batch_size": 4})
    [pid] = jz.publish(export_run(run, tmp_path / "run"), zoo=tmp_path / "zoo")
    proto = Protocol(episodes=2, num_envs=2, max_episode_steps=30)
    plain = evaluate(pid, proto, zoo=tmp_path / "zoo", progress=False)
    filmed = evaluate(pid, proto, zoo=tmp_path / "zoo", progress=False, video_dir=tmp_path / "v",
                      video_episodes=1, mcap_path=tmp_path / "a.mcap")
    assert filmed.returns == plain.returns and filmed.lengths == plain.lengths == [30, 30]
    codec, pix_fmt, w, h, frames, _ = _probe(tmp_path / "v" / "episode-0.mp4")
    assert (codec, pix_fmt, w, h, len(frames)) == ("h264", "yuv420p", 160, 210, 31)
    with open(tmp_path / "a.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    counts = summary.statistics.channel_message_counts
    topics = {c.topic: counts.get(c.id, 0) for c in summary.channels.values()}
    assert topics["/camera"] == 31 and topics["/episode/reward"] == 60
    assert "/episode/observation" not in topics or topics["/episode/observation"] == 0


def test_classic_control_envs_render_offscreen_through_pygame(run_dirs, tmp_path):
    """CartPole (the discrete demo) draws with pygame: offscreen SDL, same returns, real frames."""
    from conftest import DISCRETE

    z = tmp_path / "zoo"
    pid = f"bc/{DISCRETE}/seed-0"
    jz.publish([run_dirs[("bc", DISCRETE)]], zoo=z, verify=False)
    proto = Protocol(episodes=2, seed=1, num_envs=1)
    plain = evaluate(pid, proto, zoo=z, progress=False)
    out = tmp_path / "v"
    filmed = evaluate(pid, proto, zoo=z, progress=False, video_dir=out, video_episodes=1)
    assert np.array(filmed.returns).tobytes() == np.array(plain.returns).tobytes()
    codec, pix_fmt, w, h, frames, faststart = _probe(out / "episode-0.mp4")
    assert (codec, pix_fmt, faststart) == ("h264", "yuv420p", True)
    assert len(frames) == plain.lengths[0] + 1 and frames[0].std() > 5

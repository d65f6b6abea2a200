"""What rollout videos and the Foxglove channels cost, measured side by side in one process.

Part 1, per frame (``--frames`` frames of a running episode, random actions):
MuJoCo ``InvertedPendulum-v5`` (480x480, offscreen GL chosen by
:func:`eval_harness.video.configure_gl`) and ALE ``Freeway-v5`` (210x160): ``env.render()``,
the overlay, one H.264 frame encoded into the MP4 (PyAV, libx264 ``veryfast``), one JPEG for
``/camera``; and, for comparison, one ``env.step``.

Part 2, one evaluation (the runner with a BC policy trained on the demo InvertedPendulum expert
data, ``--episodes`` episodes of 1000 steps, ``--num-envs`` envs, torch at one thread), timed
from the first reset to the closed files (building the envs is not timed: the runner's clock
starts after it has built them): (a) no log, (b) ``--mcap-lite`` log, (c) the default
log (with the Foxglove channels), (d) the default log + ``--video`` of ``--video-episodes``
episodes (frames in the MP4s and on ``/camera``), (e) ``--video`` without a log. Median of
``--repeats`` runs each, the variants interleaved; every variant must give the same returns as
(a) (asserted).

Usage: python benchmarks/video_cost.py [--frames 300] [--episodes 100] [--video-episodes 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _per_frame(env_id: str, frames: int, tmp: Path) -> dict:
    import gymnasium as gym

    from eval_harness.foxglove_channels import FoxgloveChannels
    from eval_harness.video import _Mp4, close_env, overlay
    from jumpstart_zoo.env_packages import register_env_packages

    register_env_packages()
    env = gym.make(env_id, render_mode="rgb_array")
    env.action_space.seed(0)
    env.reset(seed=0)
    step_s, render_s, overlay_s, encode_s, jpeg_s = [], [], [], [], []

    class _NullWriter:  # the JPEG cost alone: the MCAP writer's share is in part 2
        def register_schema(self, *a, **k):
            return 1

        def register_channel(self, *a, **k):
            return 1

        def add_message(self, *a, **k):
            return None

    fox = FoxgloveChannels(_NullWriter(), t0_ns=0, dt_s=0.04, span_ns=10**9, camera=True)
    first = env.render()
    mp4 = _Mp4(tmp / f"{env_id.replace('/', '_')}.mp4", 30, first)
    for t in range(frames):
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        t1 = time.perf_counter()
        frame = env.render()
        t2 = time.perf_counter()
        shown = overlay(frame, 0, t, 0.0)
        t3 = time.perf_counter()
        mp4.add(shown)
        t4 = time.perf_counter()
        fox.frame(0, t, shown)
        t5 = time.perf_counter()
        step_s.append(t1 - t0)
        render_s.append(t2 - t1)
        overlay_s.append(t3 - t2)
        encode_s.append(t4 - t3)
        jpeg_s.append(t5 - t4)
        if term or trunc:
            env.reset(seed=t)
    t0 = time.perf_counter()
    mp4.close()
    flush = time.perf_counter() - t0
    close_env(env)
    size = mp4.tmp.stat().st_size
    mp4.discard()

    def ms(xs):
        return round(1000 * statistics.median(xs), 3)

    return {"env": env_id, "frame": list(first.shape), "frames": frames, "step_ms": ms(step_s),
            "render_ms": ms(render_s), "overlay_ms": ms(overlay_s), "h264_encode_ms": ms(encode_s),
            "jpeg_ms": ms(jpeg_s), "encoder_flush_s": round(flush, 3),
            "mp4_bytes_per_frame": round(size / frames, 1)}


def _evaluation(policy, variant: str, episodes: int, num_envs: int, video_episodes: int,
                tmp: Path) -> tuple[float, list[float], int]:
    """(wall s, returns, log bytes) of one run of a variant."""
    import gymnasium as gym

    from eval_harness.mcap_log import McapLogger
    from eval_harness.runner import run_episodes
    from eval_harness.video import Recorder
    from jumpstart_zoo.preprocessing import Identity

    log = tmp / f"{variant}.mcap"
    video = variant in ("video", "video-nolog")
    logger = (None if variant in ("none", "video-nolog") else
              McapLogger(log, {"policy_id": policy.policy_id}, {}, lite=variant == "lite",
                         dt_s=0.04, time_limit=1000, camera=video))
    recorder = (Recorder(tmp / f"video-{variant}", video_episodes, 0, 25.0,
                         on_frame=logger.frame if logger else None) if video else None)

    def make():
        return gym.make("InvertedPendulum-v5", render_mode="rgb_array" if video else None)

    stats = run_episodes(lambda b, r: policy.act(b, rewards=r), policy.reset,
                         recorder.wrap(make) if recorder else make, Identity(), episodes=episodes,
                         seed=0, num_envs=num_envs, sink=logger)
    t0 = time.perf_counter()
    if logger:
        logger.finish({"returns": json.dumps([e.episode_return for e in stats.episodes])})
    if recorder:
        recorder.commit(policy.policy_id, "bench")
    # the runner's own clock starts after it has built its envs (not timed here, as in
    # eval_throughput.py); finishing the log and the videos counts
    wall = stats.wall_time_s + (time.perf_counter() - t0)
    size = log.stat().st_size if logger else 0
    return wall, [e.episode_return for e in stats.episodes], size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--num-envs", type=int, default=10)
    parser.add_argument("--video-episodes", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3, help="median of this many runs")
    args = parser.parse_args()
    import torch

    from eval_harness.video import configure_gl

    print(json.dumps({"MUJOCO_GL": configure_gl()}), flush=True)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        os.environ.setdefault("JUMPSTART_ZOO_HOME", str(tmp_path / "home"))
        os.environ.setdefault("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
        for env_id in ("InvertedPendulum-v5", "ALE/Freeway-v5"):
            print(json.dumps(_per_frame(env_id, args.frames, tmp_path)), flush=True)
        from eval_throughput import _policy

        _, policy = _policy("InvertedPendulum-v5")
        variants = ("none", "lite", "default", "video", "video-nolog")
        results: dict[str, list] = {v: [] for v in variants}
        for _ in range(args.repeats):  # interleaved, so a change in the machine's load hits all
            for variant in variants:
                results[variant].append(_evaluation(policy, variant, args.episodes, args.num_envs,
                                                    args.video_episodes, tmp_path))
        rows, baseline = {}, None
        for variant in variants:
            runs = results[variant]
            wall = statistics.median(w for w, _, _ in runs)
            returns = runs[0][1]
            if baseline is None:
                baseline = (wall, returns)
            assert all(np.array(r).tobytes() == np.array(baseline[1]).tobytes() for _, r, _ in runs), \
                f"{variant} changed a return"
            steps = 1000 * args.episodes if min(returns) >= 999 else None
            rows[variant] = {"variant": variant, "wall_s": round(wall, 3),
                             "slowdown": round(wall / baseline[0], 3),
                             "log_bytes": runs[0][2],
                             "log_bytes_per_step": round(runs[0][2] / steps, 1) if steps else None,
                             "episodes": args.episodes, "num_envs": args.num_envs,
                             "video_episodes": args.video_episodes if "video" in variant else 0,
                             "repeats": args.repeats, "all_returns_1000": min(returns) >= 999}
            print(json.dumps(rows[variant]), flush=True)


if __name__ == "__main__":
    main()

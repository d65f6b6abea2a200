"""Rollout videos: the first episodes of a protocol's run rendered to browser-playable MP4.

The frames come from the very envs the scored run steps (built with ``render_mode="rgb_array"``):
:class:`Recorder` wraps the runner's env factory, and a wrapped env renders a frame after each
reset and each step of the episodes it records (episode ``k`` is the one reset with seed
``base_seed + k``). Rendering reads the simulator and never changes it, and the wrapper passes
every reset, step and action through untouched, so the returns with and without video are the
same (``tests/test_video.py`` checks them bit for bit).

Each recorded episode becomes ``<out_dir>/episode-<k>.mp4`` (H.264 in MP4 through PyAV,
``yuv420p``, even dimensions, ``+faststart`` so a browser plays it while it downloads), one
frame per env step at the env's ``render_fps``, with an overlay of the episode, the step and the
return so far. ``<out_dir>/video.json`` lists them (seed, return, length, frames). Files are
written under temporary names and renamed only when the whole evaluation has succeeded; a
failure leaves nothing behind.

MuJoCo renders through an offscreen OpenGL: :func:`configure_gl` picks ``MUJOCO_GL`` (the one
set, else ``osmesa`` when there is no display) before MuJoCo's renderer is first used. Atari
frames are ALE's own screen.

Convention: a video recorded into ``<zoo>/videos/<algorithm>/<dataset>/<selector>/`` (the
policy's id as folders) is the one ``jumpstart-zoo info`` shows for that policy.
"""

from __future__ import annotations

import ctypes.util
import gc
import json
import os
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from .errors import VideoError

__all__ = ["DEFAULT_VIDEO_EPISODES", "VIDEOS_FOLDER", "Recorder", "check_video_request",
           "close_env", "configure_gl", "env_clock", "overlay", "video_path", "zoo_video_dir"]

#: Episodes recorded when ``--video`` is given without ``--video-episodes``.
DEFAULT_VIDEO_EPISODES = 3
#: The zoo folder whose ``<algorithm>/<dataset>/<selector>/episode-0.mp4`` info shows.
VIDEOS_FOLDER = "videos"
#: Longest frame side accepted from a renderer (pixels); larger frames are refused.
MAX_FRAME_SIDE = 4096
_GL_CHOICES = ("osmesa", "egl", "glfw")


def video_path(out_dir: str | Path, episode: int) -> Path:
    """Where episode ``episode``'s MP4 goes: ``<out_dir>/episode-<episode>.mp4``."""
    return Path(out_dir) / f"episode-{episode}.mp4"


def zoo_video_dir(zoo_root: str | Path, policy_id: str) -> Path:
    """``<zoo>/videos/<algorithm>/<dataset>/<selector>``: the videos shown for a policy."""
    from jumpstart_zoo.ids import parse_policy_id

    pid = parse_policy_id(policy_id)
    return Path(zoo_root) / VIDEOS_FOLDER / pid.algorithm / pid.dataset / pid.selector


def configure_gl() -> str:
    """Choose MuJoCo's offscreen OpenGL back-end before its renderer is first created.

    ``MUJOCO_GL`` when set (``osmesa``, ``egl`` or ``glfw``); else ``glfw`` when a display is
    set, else ``osmesa`` when libOSMesa is installed, else ``egl``. ``PYOPENGL_PLATFORM`` is set
    to match when unset (PyOpenGL reads it on its first import); offscreen, SDL (pygame, which
    draws the classic-control envs) gets its ``dummy`` drivers when unset.

    Returns:
        The back-end chosen.

    Raises:
        VideoError: ``MUJOCO_GL`` names another back-end, or neither OSMesa nor EGL is
            installed on a machine without a display (``scripts/system_packages.sh`` installs
            ``libosmesa6``).
    """
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if chosen and chosen not in _GL_CHOICES:
        raise VideoError("MUJOCO_GL", chosen, "one of " + ", ".join(_GL_CHOICES))
    if not chosen:
        if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
            chosen = "glfw"
        elif ctypes.util.find_library("OSMesa"):
            chosen = "osmesa"
        elif ctypes.util.find_library("EGL"):
            chosen = "egl"
        else:
            raise VideoError("MUJOCO_GL", "(unset)", "an offscreen OpenGL: install libosmesa6 "
                             "(bash scripts/system_packages.sh) or EGL, or set MUJOCO_GL")
        os.environ["MUJOCO_GL"] = chosen
    if chosen in ("osmesa", "egl"):
        os.environ.setdefault("PYOPENGL_PLATFORM", chosen)
    if chosen != "glfw":  # classic-control envs draw with pygame/SDL: offscreen, no sound
        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    return chosen


def check_video_request(out_dir: str | Path, video_episodes: int, episodes: int) -> Path:
    """Refuse a video request before anything runs.

    Args:
        out_dir: the folder the MP4s go to (created if missing).
        video_episodes: how many of the protocol's first episodes to record.
        episodes: the protocol's episode count.

    Returns:
        ``out_dir`` as a Path.

    Raises:
        VideoError: ``video_episodes`` outside ``[1, episodes]`` (not an integer included), or
            ``out_dir`` a file, under a file, or not writable.
    """
    if isinstance(video_episodes, bool) or not isinstance(video_episodes, int) or not (
            1 <= video_episodes <= episodes):
        raise VideoError("--video-episodes", video_episodes,
                         f"an integer from 1 to the protocol's {episodes} episodes")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise VideoError("--video", str(out), "a folder (this is a file)")
    for parent in out.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise VideoError("--video", str(out), f"a folder path ({parent} is a file)")
            if not os.access(parent if not out.exists() else out, os.W_OK):
                raise VideoError("--video", str(out), "a folder this user can write")
            break
    return out


def env_clock(env: Any) -> tuple[float, float]:
    """``(dt, fps)`` of an env: seconds per step and the video frame rate.

    ``dt`` is the env's own ``unwrapped.dt`` (MuJoCo: timestep × frame_skip) when it has one,
    else ``1 / render_fps``; ``fps`` is ``metadata["render_fps"]`` (30 when absent), the rate
    Gymnasium's own video recorder uses.
    """
    fps = env.metadata.get("render_fps") if isinstance(getattr(env, "metadata", None), dict) else None
    fps = float(fps) if isinstance(fps, int | float) and 0 < fps <= 1000 else 30.0
    dt = getattr(env.unwrapped, "dt", None)
    dt = float(dt) if isinstance(dt, int | float) and 0 < dt < 3600 else 1.0 / fps
    return dt, fps


def overlay(frame: np.ndarray, episode: int, step: int, episode_return: float) -> np.ndarray:
    """A copy of an ``(H, W, 3)`` uint8 RGB frame with ``ep k  t n  R x`` drawn top left.

    White text on a dark band, scaled to the frame height (legible from 160-pixel Atari frames
    to 480-pixel MuJoCo ones).
    """
    import cv2

    out = np.ascontiguousarray(frame, dtype=np.uint8).copy()
    h = out.shape[0]
    scale = max(0.3, h / 900)
    thick = 1 if h < 400 else 2
    text = f"ep {episode}  t {step}  R {episode_return:.2f}"
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    pad = max(2, th // 3)
    band = out[: th + base + 2 * pad, : tw + 2 * pad]
    band //= 3  # darken under the text
    cv2.putText(out, text, (pad, pad + th), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255),
                thick, cv2.LINE_AA)
    return out


def _even(frame: np.ndarray) -> np.ndarray:
    """Pad an odd height or width by one edge row/column (H.264 in yuv420p needs even sides)."""
    h, w = frame.shape[:2]
    if h % 2 or w % 2:
        frame = np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    return frame


def _check_frame(frame: Any) -> np.ndarray:
    if (not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] != 3
            or frame.dtype != np.uint8 or not 0 < max(frame.shape[:2]) <= MAX_FRAME_SIDE
            or min(frame.shape[:2]) < 2):
        shape = getattr(frame, "shape", None)
        raise VideoError("render()", f"{type(frame).__name__} {shape}",
                         f"an (H, W, 3) uint8 RGB frame of sides 2..{MAX_FRAME_SIDE}")
    return frame


class _Mp4:
    """One episode's H.264 stream, written to a temporary name until :meth:`commit`."""

    def __init__(self, final: Path, fps: float, first: np.ndarray):
        import av

        self.final = final
        self.tmp = final.with_name(f".{final.name}.incomplete")
        self.frames = 0
        self._container = av.open(str(self.tmp), mode="w", format="mp4",
                                  options={"movflags": "+faststart"})
        self._stream = self._container.add_stream("libx264",
                                                  rate=Fraction(fps).limit_denominator(1001))
        h, w = _even(first).shape[:2]
        self.size = (h, w)
        self._stream.width, self._stream.height = w, h
        self._stream.pix_fmt = "yuv420p"
        self._stream.options = {"crf": "23", "preset": "veryfast"}
        self._open = True

    def add(self, frame: np.ndarray) -> None:
        import av

        frame = _even(frame)
        if frame.shape[:2] != self.size:
            raise VideoError("render()", list(frame.shape), f"frames of one size {list(self.size)}")
        vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
        for packet in self._stream.encode(vf):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        if self._open:
            self._open = False
            for packet in self._stream.encode(None):
                self._container.mux(packet)
            self._container.close()

    def discard(self) -> None:
        try:
            if self._open:
                self._open = False
                self._container.close()
        finally:
            self.tmp.unlink(missing_ok=True)


class _Episode:
    def __init__(self, index: int, seed: int):
        self.index, self.seed = index, seed
        self.t = 0
        self.ret = 0.0
        self.mp4: _Mp4 | None = None
        self.done = False


#: ``on_frame(episode, frame_index, frame)``: frame ``j`` of an episode is the state after
#: ``j`` steps (``j = 0``: after reset), an ``(H, W, 3)`` uint8 RGB array with the overlay.
FrameSink = Callable[[int, int, np.ndarray], None]


class Recorder:
    """Records the first ``episodes`` episodes of a run (see the module docstring).

    Use :meth:`wrap` on the runner's env factory, then :meth:`commit` once the evaluation has
    succeeded (or :meth:`abort`).
    """

    def __init__(self, out_dir: str | Path, episodes: int, base_seed: int, fps: float,
                 on_frame: FrameSink | None = None):
        self.out_dir = Path(out_dir)
        self.episodes = episodes
        self.base_seed = base_seed
        self.fps = fps
        self.on_frame = on_frame
        self._recorded: dict[int, _Episode] = {}
        self._created: list[Path] = []

    def wrap(self, make_env: Callable[[], Any]) -> Callable[[], Any]:
        """An env factory whose envs render the recorded episodes (everything else untouched)."""
        return lambda: _RenderingEnv(make_env(), self)

    def _begin(self, seed: Any) -> _Episode | None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
            return None
        index = int(seed) - self.base_seed
        if not 0 <= index < self.episodes or index in self._recorded:
            return None
        if not self.out_dir.exists():
            missing = [p for p in [self.out_dir, *self.out_dir.parents] if not p.exists()]
            self.out_dir.mkdir(parents=True, exist_ok=True)
            self._created += reversed(missing)
        ep = _Episode(index, int(seed))
        self._recorded[index] = ep
        return ep

    def _frame(self, ep: _Episode, frame: Any) -> None:
        shown = overlay(_check_frame(frame), ep.index, ep.t, ep.ret)
        if ep.mp4 is None:
            ep.mp4 = _Mp4(video_path(self.out_dir, ep.index), self.fps, shown)
        ep.mp4.add(shown)
        if self.on_frame is not None:
            self.on_frame(ep.index, ep.t, shown)

    def commit(self, policy_id: str | None = None, protocol_id: str | None = None) -> list[Path]:
        """Close the finished episodes' files, move them into place, write ``video.json``.

        An episode the run did not finish (``first-to-finish`` discards some) is dropped.

        Returns:
            The MP4 paths, by episode.
        """
        done: list[Path] = []
        index: list[dict[str, Any]] = []
        try:
            for k in sorted(self._recorded):
                ep = self._recorded[k]
                if ep.mp4 is None:
                    continue
                if not ep.done:
                    ep.mp4.discard()
                    continue
                ep.mp4.close()
                index.append({"episode": k, "seed": ep.seed, "return": ep.ret, "length": ep.t,
                              "frames": ep.mp4.frames, "fps": self.fps,
                              "height": ep.mp4.size[0], "width": ep.mp4.size[1],
                              "file": ep.mp4.final.name})
            doc = {"policy_id": policy_id, "protocol_id": protocol_id, "episodes": index}
            tmp = self.out_dir / ".video.json.incomplete"
            if index:
                tmp.write_text(json.dumps(doc, indent=1) + "\n")
            for k in sorted(self._recorded):
                ep = self._recorded[k]
                if ep.mp4 is not None and ep.done:
                    ep.mp4.tmp.replace(ep.mp4.final)
                    done.append(ep.mp4.final)
            if index:
                tmp.replace(self.out_dir / "video.json")
        except BaseException:
            self.abort()
            raise
        finally:
            gc.collect()  # renderers closed by the runner are freed now, not at interpreter exit
        return done

    def abort(self) -> None:
        """Remove every temporary file and the folders this recorder created."""
        for ep in self._recorded.values():
            if ep.mp4 is not None:
                ep.mp4.discard()
        (self.out_dir / ".video.json.incomplete").unlink(missing_ok=True)
        for folder in reversed(self._created):
            try:
                folder.rmdir()
            except OSError:
                break
        gc.collect()


class _RenderingEnv:
    """Passes reset/step through unchanged; renders frames of the episodes its recorder wants."""

    def __init__(self, env: Any, recorder: Recorder):
        self.env = env
        self._rec = recorder
        self._ep: _Episode | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self.env, name)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        out = self.env.reset(seed=seed, options=options)
        self._ep = self._rec._begin(seed)
        if self._ep is not None:
            self._rec._frame(self._ep, self.env.render())
        return out

    def step(self, action: Any) -> Any:
        out = self.env.step(action)
        ep = self._ep
        if ep is not None:
            ep.t += 1
            ep.ret += float(out[1])
            self._rec._frame(ep, self.env.render())
            if out[2] or out[3]:
                ep.done = True
                self._ep = None
        return out

    def close(self) -> None:
        close_env(self.env)


def close_env(env: Any) -> None:
    """``env.close()``, then :func:`_drop_renderer`: no GL traceback at interpreter exit."""
    try:
        env.close()
    finally:
        _drop_renderer(env)


def _noop() -> None:
    return None


def _drop_renderer(env: Any) -> None:
    """Make a closed MuJoCo env's GL viewers forget their (already freed) contexts.

    ``env.close()`` frees each viewer's GL context, but Gymnasium's viewer and MuJoCo's
    context free it again in ``__del__``; when that runs at interpreter exit, after the GL
    module is torn down, it prints an "Exception ignored ... OSMesaDestroyContext" traceback.
    Their ``free`` becomes a no-op once closed, and the renderer drops them.
    """
    renderer = getattr(getattr(env, "unwrapped", None), "mujoco_renderer", None)
    if renderer is None:
        return
    viewers = getattr(renderer, "_viewers", None)
    for viewer in list(viewers.values()) if isinstance(viewers, dict) else []:
        context = getattr(viewer, "opengl_context", None)
        if context is not None:
            context.free = _noop
        viewer.free = _noop
    if isinstance(viewers, dict):
        viewers.clear()
    if hasattr(renderer, "viewer"):
        renderer.viewer = None

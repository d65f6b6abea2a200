"""Home folders, read from the environment on every call (tests point them at tmp dirs)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["zoo_home", "default_zoo", "VIDEOS_FOLDER", "policy_videos", "video_link"]

#: The zoo folder holding rollout videos: ``videos/<algorithm>/<dataset>/<selector>/episode-<k>.mp4``
#: (what ``jumpstart-eval run ID --video <zoo>/videos/ID`` writes).
VIDEOS_FOLDER = "videos"
#: The most videos listed for one policy.
MAX_VIDEOS = 100


def zoo_home() -> Path:
    """``JUMPSTART_ZOO_HOME``, default ``~/.cache/jumpstart_zoo``."""
    env = os.environ.get("JUMPSTART_ZOO_HOME")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "jumpstart_zoo"


def default_zoo() -> Path:
    """The default local zoo root: ``$JUMPSTART_ZOO_HOME/zoo``."""
    return zoo_home() / "zoo"


def policy_videos(zoo_root: str | Path, policy_id: str) -> list[Path]:
    """The rollout videos of a policy in a local zoo, by episode.

    ``<zoo>/videos/<algorithm>/<dataset>/<selector>/episode-<k>.mp4`` for the id as given
    (``policy_id`` without its ``@revision``): regular files only (no links), at most
    :data:`MAX_VIDEOS`, nothing read. An ``hf://`` zoo or a missing folder has none.
    """
    import re

    from .ids import parse_policy_id

    if str(zoo_root).startswith("hf://"):
        return []
    pid = parse_policy_id(policy_id)
    folder = Path(zoo_root) / VIDEOS_FOLDER / pid.algorithm / pid.dataset / pid.selector
    if not folder.is_dir() or any(p.is_symlink() for p in (folder, *folder.parents[:3])):
        return []
    found = []
    for entry in os.scandir(folder):
        m = re.fullmatch(r"episode-(\d{1,6})\.mp4", entry.name)
        if m and entry.is_file(follow_symlinks=False):
            found.append((int(m[1]), Path(entry.path)))
        if len(found) >= MAX_VIDEOS:
            break
    return [p for _, p in sorted(found)]


def video_link(policy_id: str, episode: int = 0) -> str:
    """The relative link from a published model card to its policy's video of ``episode``.

    A card lives at ``policies/<algorithm>/<dataset>/<selector>/<digest>/README.md``.
    """
    from .ids import parse_policy_id

    pid = parse_policy_id(policy_id)
    return (f"../../../../../{VIDEOS_FOLDER}/{pid.algorithm}/{pid.dataset}/{pid.selector}/"
            f"episode-{episode}.mp4")

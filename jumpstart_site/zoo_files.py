"""Files of a zoo that its manifest does not list: MCAP audit logs and ``run --video`` rollouts.

Neither has a manifest hash, so each is found only by a path the site builds or was told, and
checked before a byte is sent: inside the zoo's (resolved) folder, no symbolic link on the way,
a regular file under a size bound, the format's magic bytes.

- MCAP logs: an evaluation row's ``mcap_path`` (absolute, or relative to the zoo).
  :func:`mcap_log` says how a page shows it — by its zoo-relative name, or by its file name
  alone when it lies outside the zoo (the server's folders are never shown).
- Rollout videos: ``<zoo>/videos/<algorithm>/<dataset>/<selector>/episode-<k>.mp4``
  (:data:`jumpstart_zoo.paths.VIDEOS_FOLDER`, what ``jumpstart-eval run ID --video
  <zoo>/videos/ID`` writes; the folder's ``video.json`` names the concrete policy the run
  loaded). A folder is a policy's when it is named for its id, or for one of its aliases and
  its ``video.json`` names the policy; a ``video.json`` naming another policy disowns the
  folder. A ``sha256`` listed for a file in ``video.json`` must match its bytes.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import stat
from collections.abc import Callable
from pathlib import Path
from typing import Any

from jumpstart_zoo.errors import IntegrityError
from jumpstart_zoo.hashing import sha256_bytes
from jumpstart_zoo.ids import PolicyId, parse_policy_id
from jumpstart_zoo.paths import VIDEOS_FOLDER

from .errors import NotFound
from .state import Site

__all__ = ["MAX_MCAP_BYTES", "MAX_VIDEO_BYTES", "MAX_VIDEOS", "shown_name", "mcap_log", "read_mcap",
           "video_name", "policy_videos", "read_video"]

#: Largest MCAP log the site sends (bytes); a larger one is listed, not served.
MAX_MCAP_BYTES = 256 << 20
#: Largest rollout video the site sends (bytes).
MAX_VIDEO_BYTES = 64 << 20
#: Most videos a policy page lists.
MAX_VIDEOS = 12
_MAX_VIDEO_JSON = 1 << 20
_MCAP_MAGIC = b"\x89MCAP0\r\n"
_VIDEO = re.compile(r"episode-(\d{1,6})\.mp4")
_NAME_CHARS = 120


def _zoo_folder(site: Site) -> Path | None:
    from jumpstart_zoo.registry.roots import LocalRoot

    root = site.registry.root
    return root.path if isinstance(root, LocalRoot) else None


def shown_name(root: Path | None, path_text: str) -> tuple[str, bool]:
    """How a page names a file it was told about: ``(name, inside the zoo)``.

    Inside the zoo's folder (after following ``..`` and links): the zoo-relative path.
    Anywhere else, or for a remote zoo: the file name alone — never the server's folders.
    """
    text = path_text.replace("\x00", "")
    name = os.path.basename(text.rstrip("/")) or "(no name)"
    if root is not None:
        given = Path(text)
        try:
            full = (given if given.is_absolute() else root / given).resolve(strict=False)
        except (OSError, RuntimeError, ValueError):
            full = None
        if full is not None and full.is_relative_to(root) and full != root:
            return str(full.relative_to(root))[-300:], True
    return name[:_NAME_CHARS], False


def _open_bounded(path: Path, limit: int) -> bytes | None:
    """The bytes of a regular file of at most ``limit`` bytes, opened without following a link."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    except OSError:
        return None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_size > limit:  # a folder, a FIFO, a device
            return None
        with os.fdopen(os.dup(fd), "rb") as f:
            data = f.read(limit + 1)
    except OSError:
        return None
    finally:
        os.close(fd)
    return data if len(data) <= limit else None


# ---------------------------------------------------------------- MCAP logs
def _mcap_file(site: Site, mcap_path: str) -> tuple[Path | None, str]:
    """The log's resolved path inside the zoo, or None and why it is not served."""
    root = _zoo_folder(site)
    if root is None:
        return None, "the zoo is not a local folder"
    if "\x00" in mcap_path or not mcap_path.endswith(".mcap"):
        return None, "not an .mcap file"
    given = Path(mcap_path)
    try:  # resolve: every symlink and '..' followed before the containment check
        path = (given if given.is_absolute() else root / given).resolve(strict=True)
    except (OSError, RuntimeError):
        return None, "no such file"
    if not path.is_relative_to(root):
        return None, "outside the zoo's folder"
    try:
        st = os.stat(path)
    except OSError:
        return None, "no such file"
    if not stat.S_ISREG(st.st_mode):
        return None, "not a regular file"
    if st.st_size > MAX_MCAP_BYTES:
        return None, f"larger than {MAX_MCAP_BYTES >> 20} MiB"
    return path, ""


def mcap_log(site: Site, mcap_path: str | None, url: str) -> dict[str, Any] | None:
    """How a policy page shows an evaluation's MCAP log: a download link, or its name as text.

    Args:
        site: the site (its zoo's folder).
        mcap_path: the evaluation row's ``mcap_path`` (absolute, or relative to the zoo).
        url: the download route of this evaluation's log.

    Returns:
        None without a log; else ``{"name", "inside_zoo", "served", "url" | None, "reason"}``:
        ``name`` is zoo-relative (or the file name alone outside the zoo, :func:`shown_name`);
        served only when the path resolves (symlinks and ``..`` followed) to a regular
        ``.mcap`` file of at most :data:`MAX_MCAP_BYTES` inside the zoo's folder.
    """
    if not mcap_path:
        return None
    name, inside = shown_name(_zoo_folder(site), mcap_path)
    path, reason = _mcap_file(site, mcap_path)
    return {"name": name, "inside_zoo": inside, "served": path is not None,
            "url": url if path else None, "reason": reason}


def read_mcap(site: Site, mcap_path: str | None) -> tuple[bytes, str]:
    """The bytes of a served MCAP log and their sha256 (hex), read within the same checks.

    The file is opened without following a symlink, must still be a regular file of at most
    :data:`MAX_MCAP_BYTES` and start with the MCAP magic.

    Raises:
        NotFound: no log, or it is not served (the reason is named, the server's path is not).
    """
    path, reason = _mcap_file(site, mcap_path) if mcap_path else (None, "no log recorded")
    if path is None:
        raise NotFound("MCAP log", "of this evaluation", reason=f"not served: {reason}")
    data = _open_bounded(path, MAX_MCAP_BYTES)
    if data is None:
        raise NotFound("MCAP log", "of this evaluation", reason="not served: not a bounded regular file")
    if not data.startswith(_MCAP_MAGIC):
        raise NotFound("MCAP log", "of this evaluation", reason="not served: not an MCAP file")
    return data, sha256_bytes(data)


# ---------------------------------------------------------------- rollout videos
def video_name(name: str) -> int:
    """The episode of a video file name ``episode-<k>.mp4`` (as the harness writes it).

    Raises:
        NotFound: any other name (leading zeros included).
    """
    m = _VIDEO.fullmatch(name)
    if m is None or name != f"episode-{int(m[1])}.mp4":
        raise NotFound("video", name[:60], reason="videos are named episode-<k>.mp4")
    return int(m[1])


def _folder(root: Path, pid: PolicyId) -> Path | None:
    """``<zoo>/videos/<algorithm>/<dataset>/<selector>`` if every part is a real folder (no link)."""
    path = root
    for part in (VIDEOS_FOLDER, pid.algorithm, pid.dataset, pid.selector):
        path = path / part
        try:
            st = os.lstat(path)
        except OSError:
            return None
        if not stat.S_ISDIR(st.st_mode):  # a symlink is not a directory to lstat
            return None
    return path


def _index(folder: Path) -> dict[str, Any] | None:
    """The folder's ``video.json`` (a bounded JSON object), ``{}`` without one, None if unreadable."""
    try:
        os.lstat(folder / "video.json")
    except FileNotFoundError:
        return {}
    except OSError:
        return None
    data = _open_bounded(folder / "video.json", _MAX_VIDEO_JSON)
    try:
        doc = json.loads(data) if data is not None else None
    except ValueError:
        return None
    return doc if isinstance(doc, dict) else None


def _owned(folder: Path, policy_id: str, by_alias: bool) -> dict[str, Any] | None:
    """The folder's ``video.json`` if the folder's videos are ``policy_id``'s, else None."""
    doc = _index(folder)
    if doc is None:
        return None
    named = doc.get("policy_id")
    if named is None:
        return None if by_alias else doc
    return doc if named == policy_id else None


def _listed_sha256(doc: dict[str, Any], name: str) -> str | None:
    episodes = doc.get("episodes")
    if not isinstance(episodes, list):
        return None
    for e in episodes[:10_000]:
        if isinstance(e, dict) and e.get("file") == name and isinstance(e.get("sha256"), str):
            return e["sha256"]
    return None


def policy_videos(site: Site, row: dict[str, Any], page_url_of: Callable[[str], str]) -> list[dict[str, Any]]:
    """The rollout videos a policy page plays: its own folder's, then its aliases' folders'.

    The aliases are the row's, and ``best`` when the policy is its algorithm and dataset's best.

    Args:
        site: the site.
        row: the policy's manifest row.
        page_url_of: ``policy id text -> page URL`` (the video URL is under it).

    Returns:
        ``[{"selector", "episode", "name", "url", "seed", "return", "length"}]`` (at most
        :data:`MAX_VIDEOS`; files are listed, not read: :func:`read_video` checks each on serve).
    """
    root = _zoo_folder(site)
    if root is None:
        return []
    policy_id = row["policy_id"]
    base = parse_policy_id(policy_id)
    selectors = [base.selector, *[a for a in (row.get("aliases") or []) if a != base.selector]]
    if "best" not in selectors:  # the implicit best: the highest-scored policy, untagged
        from jumpstart_zoo.errors import PolicyNotFound

        with contextlib.suppress(PolicyNotFound):
            if site.registry.resolve(f"{base.algorithm}/{base.dataset}/best")["policy_id"] == policy_id:
                selectors.append("best")
    out: list[dict[str, Any]] = []
    for selector in selectors:
        pid = parse_policy_id(f"{base.algorithm}/{base.dataset}/{selector}")
        folder = _folder(root, pid)
        doc = _owned(folder, policy_id, by_alias=selector != base.selector) if folder else None
        if folder is None or doc is None:
            continue
        facts = {e.get("file"): e for e in doc.get("episodes", []) if isinstance(e, dict)} \
            if isinstance(doc.get("episodes"), list) else {}
        found = []
        with os.scandir(folder) as entries:
            for entry in entries:
                if _VIDEO.fullmatch(entry.name) and entry.is_file(follow_symlinks=False):
                    try:
                        found.append((video_name(entry.name), entry.name))
                    except NotFound:
                        continue
                if len(found) >= MAX_VIDEOS:
                    break
        for episode, name in sorted(found):
            f = facts.get(name) or {}
            out.append({"selector": selector, "episode": episode, "name": f"{VIDEOS_FOLDER}/{pid}/{name}",
                        "url": f"{page_url_of(str(pid))}/videos/{name}",
                        "seed": f.get("seed") if isinstance(f.get("seed"), int) else None,
                        "return": f.get("return") if isinstance(f.get("return"), (int, float)) else None,
                        "length": f.get("length") if isinstance(f.get("length"), int) else None})
        if len(out) >= MAX_VIDEOS:
            break
    return out[:MAX_VIDEOS]


def read_video(site: Site, pid: PolicyId, policy_id: str, name: str) -> tuple[bytes, str]:
    """The checked bytes of ``<zoo>/videos/<pid>/<name>`` and their sha256, if ``policy_id``'s.

    Args:
        site: the site.
        pid: the id whose folder holds the video (as the URL named it: concrete or an alias).
        policy_id: the concrete policy ``pid`` resolves to now.
        name: ``episode-<k>.mp4``.

    Raises:
        NotFound: no such video, or it fails a check (a link on the way, outside the zoo, not a
            regular file, larger than :data:`MAX_VIDEO_BYTES`, not an MP4, another policy's
            folder); the reason is named, no path is.
        IntegrityError: the bytes differ from a sha256 the folder's ``video.json`` lists.
    """
    video_name(name)
    root = _zoo_folder(site)
    if root is None:
        raise NotFound("video", name, reason="the zoo is not a local folder")
    folder = _folder(root, pid)
    doc = _owned(folder, policy_id, by_alias=pid.kind == "alias") if folder else None
    if folder is None or doc is None:
        raise NotFound("video", name, reason=f"no rollout videos recorded for {pid}")
    path = folder / name
    try:
        if os.path.realpath(path) != str(path) or not Path(os.path.realpath(path)).is_relative_to(root):
            raise NotFound("video", name, reason="not served: a link or outside the zoo")
    except OSError:
        raise NotFound("video", name, reason="no such video") from None
    data = _open_bounded(path, MAX_VIDEO_BYTES)
    if data is None:
        raise NotFound("video", name, reason=f"not served: missing, not a regular file or larger "
                                             f"than {MAX_VIDEO_BYTES >> 20} MiB")
    if data[4:8] != b"ftyp":
        raise NotFound("video", name, reason="not served: not an MP4 file (no ftyp box)")
    digest = sha256_bytes(data)
    listed = _listed_sha256(doc, name)
    if listed is not None and listed != digest:  # refused as a changed weight file is (HTTP 500)
        raise IntegrityError(f"{VIDEOS_FOLDER}/{pid}/{name}", listed, digest)
    return data, digest

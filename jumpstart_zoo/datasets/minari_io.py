"""Loading Minari datasets by catalog name, and their content hash.

Real Minari access (``minari.load_dataset(id, download=True)``) is the path for the study's
datasets; machines without internet use the locally generated demo suite through the very same
call. The datasets root is ``MINARI_DATASETS_PATH`` when set, else ``$JUMPSTART_ZOO_HOME/minari``.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .. import catalog
from ..errors import DatasetError
from ..paths import zoo_home

#: Largest ``metadata.json`` a local dataset may have (bytes); Minari parses it whole.
MAX_METADATA_BYTES = 16 * 2**20

__all__ = ["MAX_METADATA_BYTES", "minari_root", "minari_home", "load_dataset", "content_sha256",
           "episode_returns"]


def minari_root() -> Path:
    """Folder Minari datasets are read from and written to."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else zoo_home() / "minari"


@contextlib.contextmanager
def minari_home() -> Iterator[Path]:
    """Point Minari at :func:`minari_root` for the duration (Minari reads the env var)."""
    root = minari_root()
    root.mkdir(parents=True, exist_ok=True)
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield root
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def load_dataset(name: str, *, download: bool = False) -> Any:
    """Open a catalog dataset (short name or Minari id) with Minari.

    Args:
        name: catalog short name (``hopper-expert``) or Minari id.
        download: fetch it from Minari's remote when it is not local (needs internet).

    Raises:
        DatasetNotFound: not in the catalog.
        FileNotFoundError: not available locally and ``download`` is False; the message says how
            to get it (``download=True``, or generate the demo suite).
        DatasetError: the local copy's metadata is not a regular file, is larger than
            :data:`MAX_METADATA_BYTES`, or Minari cannot parse it.
    """
    import minari

    entry = catalog.get(name)
    with minari_home() as root:
        meta = root / entry.minari_id / "data" / "metadata.json"
        local = meta.exists() or meta.is_symlink()
        if not local and not download:
            how = ("run `jumpstart-zoo demo` (or jumpstart_zoo.datasets.demo.generate_all()) to "
                   "generate it" if entry.collection == "Demo" else "pass download=True")
            raise FileNotFoundError(f"dataset {entry.minari_id} is not in {root}; {how}")
        if local:
            _check_dataset_files(entry.minari_id, meta)
        try:
            return minari.load_dataset(entry.minari_id, download=download)
        except (ValueError, TypeError, KeyError, AttributeError, OSError, AssertionError,
                RecursionError) as exc:
            root_cause = exc
            while root_cause.__cause__ is not None:  # Minari wraps the parser's own message
                root_cause = root_cause.__cause__
            text = (str(root_cause).splitlines() or [type(root_cause).__name__])[0][:300]
            raise DatasetError(entry.minari_id, str(meta), f"Minari cannot open it: {text}") from None


def _check_dataset_files(minari_id: str, path: Path) -> None:
    """Check a local dataset's files before Minari reads anything.

    Every file of ``data/`` is a regular file (no symlink, no FIFO that would hang a read) and
    ``metadata.json`` has at most :data:`MAX_METADATA_BYTES`.
    """
    import stat

    for entry in path.parent.iterdir():
        if not stat.S_ISREG(entry.lstat().st_mode):
            raise DatasetError(minari_id, str(entry), "is not a regular file (a symlink, FIFO or "
                                                      "device); dataset files are read as data only")
    st = path.lstat()
    if st.st_size > MAX_METADATA_BYTES:
        raise DatasetError(minari_id, str(path), f"metadata.json is {st.st_size} bytes, more than "
                                                 f"the {MAX_METADATA_BYTES} allowed")


def _update_array(h: Any, arr: Any) -> None:
    if isinstance(arr, dict):
        for key in sorted(arr):
            h.update(key.encode())
            _update_array(h, arr[key])
        return
    a = np.ascontiguousarray(np.asarray(arr))
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())


#: ``{(data folder, its files' (name, size, mtime_ns, inode, ctime_ns)): content sha256}`` of
#: the datasets this process has hashed (a trial hashes its dataset for provenance, then the
#: harness again for the references: 9 s of an Atari trial's 89 s before this cache).
_HASHED: dict[tuple[str, tuple[tuple[Any, ...], ...]], str] = {}


def _files_state(dataset: Any) -> tuple[str, tuple[tuple[Any, ...], ...]] | None:
    """The data folder of a local dataset and the stat of every file in it; None if unknown."""
    folder = getattr(getattr(dataset, "storage", None), "data_path", None)
    if folder is None:
        return None
    try:
        stats = tuple(sorted((e.name, st.st_size, st.st_mtime_ns, st.st_ino, st.st_ctime_ns)
                             for e in Path(folder).iterdir() for st in (e.lstat(),)))
    except OSError:
        return None
    return str(Path(folder).resolve()), stats


def content_sha256(dataset: Any) -> str:
    """sha256 over every episode's arrays, in episode order, with dtypes and shapes.

    The arrays are observations, actions, rewards, terminations and truncations.

    Independent of file format and timestamps: the same data gives the same hash. A process
    hashes a local dataset once: the result is kept under its data files' names, sizes, inodes
    and modification and change times (as ``make`` and git's index trust a file's stat), so a
    rewritten or regenerated dataset is hashed again.
    """
    key = _files_state(dataset)
    if key is not None and key in _HASHED:
        return _HASHED[key]
    digest = _content_sha256(dataset)
    if key is not None and _files_state(dataset) == key:  # unchanged while it was read
        _HASHED[key] = digest
    return digest


def _content_sha256(dataset: Any) -> str:
    h = hashlib.sha256()
    for ep in dataset.iterate_episodes():
        for field in ("observations", "actions", "rewards", "terminations", "truncations"):
            h.update(field.encode())
            _update_array(h, getattr(ep, field))
    return h.hexdigest()


def episode_returns(dataset: Any) -> np.ndarray:
    """``(n_episodes,)`` float64 undiscounted return of each episode."""
    return np.array([float(np.sum(ep.rewards)) for ep in dataset.iterate_episodes()])

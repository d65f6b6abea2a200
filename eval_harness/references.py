"""Reference returns for the study's normalized score, computed once and cached.

``normalized = (R_eval − R_random) / (R_expert − R_random)`` where ``R_expert`` is the mean
episode return of the dataset and ``R_random`` the mean return of 100 seeded random-policy
episodes in the protocol's env, or the protocol's ``expert_overrides`` entry for the dataset
(:func:`with_expert_override`), or, for a dataset whose own data is not an expert's, the mean
return of its expert sibling named in ``manifests/expert_references.json``
(:func:`with_expert_sibling`: the demo's noisy pendulum data is scored against the scripted
expert's); ``expert_reference`` says which. A data-derived ``R_expert`` only scores episodes
run under the time limit the data was recorded under (:func:`horizon_mismatch`); otherwise
there is no normalized score and ``expert_not_comparable`` says why. The cache is a JSON file
(default ``$JUMPSTART_ZOO_HOME/references.json``) keyed by ``<minari id>|<env choice>|<max
steps>|spec:<sha256 of the env spec>|<gymnasium, gymnasium-robotics, ale-py, minari versions>``
(:func:`cache_key`) and holding the dataset's content hash, so neither a regenerated dataset,
another env spec nor other library versions are ever scored against stale references.

Replay audits recompute them from scratch (:func:`compute_references`, through an empty cache)
and compare every field of :meth:`References.to_doc` with what the log claims.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from jumpstart_zoo.paths import zoo_home
from jumpstart_zoo.preprocessing import Identity

from .envs import EnvInfo, make_env_fn
from .runner import run_episodes

__all__ = ["RANDOM_EPISODES", "RANDOM_SEED", "RANDOM_NUM_ENVS", "METHOD", "KEY_PACKAGES",
           "References", "references_path", "cache_key", "get_references", "compute_references",
           "with_expert_override", "expert_sibling", "with_expert_sibling", "with_expert_reference",
           "horizon_mismatch",
           "normalized_score"]

RANDOM_EPISODES = 100
RANDOM_SEED = 1_000_000  # random-policy episode i resets with RANDOM_SEED + i
RANDOM_NUM_ENVS = 10
#: How long a process waits for another that computes the same references (s).
COMPUTE_WAIT_S = 3600.0
#: How the references are computed (logged beside them).
METHOD = (f"r_random: mean undiscounted return of {RANDOM_EPISODES} episodes of "
          f"action_space.sample() (action space seeded {RANDOM_SEED}; episode i reset with seed "
          f"{RANDOM_SEED} + i; {RANDOM_NUM_ENVS} envs stepped together); r_expert: mean "
          "undiscounted episode return of the dataset")
#: Library versions part of the cache key (a change in any recomputes the references).
KEY_PACKAGES = ("gymnasium", "gymnasium-robotics", "ale-py", "minari")


@dataclass
class References:
    """Reference returns of a (dataset, env choice, time limit).

    Attributes:
        r_random: mean return of 100 seeded random-policy episodes.
        r_expert: mean episode return of the dataset.
        random_returns: ``(100,)`` the random-policy returns, in episode order.
        dataset_sha256: content hash of the dataset they were computed from.
        minari_ref_min: Minari's ``ref_min_score`` (None if the dataset has none).
        minari_ref_max: Minari's ``ref_max_score`` (None if the dataset has none).
        random_seeds: ``(100,)`` reset seed of each random-policy episode.
        method: how they were computed (:data:`METHOD`).
        expert_reference: ``"dataset_mean"`` (``r_expert`` is the dataset's mean episode
            return), ``"override"`` (the protocol's ``expert_overrides`` entry) or
            ``"expert_sibling"`` (the mean episode return of ``expert_dataset``).
        r_expert_dataset_mean: the dataset's mean episode return (None in cache entries,
            where it is ``r_expert``).
        expert_dataset: with ``"expert_sibling"``: the catalog name of the dataset whose mean
            return ``r_expert`` is.
        expert_dataset_sha256: that dataset's content sha256.
        expert_not_comparable: why ``r_expert`` does not apply to the evaluated episodes (then
            there is no normalized score), or None: the data's episodes were recorded under
            another time limit than the one in force (:func:`horizon_mismatch`).
    """

    r_random: float
    r_expert: float
    random_returns: list[float]
    dataset_sha256: str
    minari_ref_min: float | None
    minari_ref_max: float | None
    random_seeds: list[int] = field(default_factory=list)
    method: str = METHOD
    expert_reference: str = "dataset_mean"
    r_expert_dataset_mean: float | None = None
    expert_dataset: str | None = None
    expert_dataset_sha256: str | None = None
    expert_not_comparable: str | None = None

    def to_doc(self) -> dict[str, Any]:
        """JSON-able dict of every field (what the MCAP log's ``references`` holds)."""
        return asdict(self)


def references_path() -> Path:
    """``$JUMPSTART_ZOO_HOME/references.json``."""
    return zoo_home() / "references.json"


def cache_key(info: EnvInfo) -> str:
    """``<minari id>|<choice>|<max steps>|spec:<sha256[:16] of the spec>|<pkg>=<version>,...``."""
    from jumpstart_zoo.versions import package_version

    spec = hashlib.sha256(info.spec_json.encode()).hexdigest()[:16]
    versions = ",".join(f"{p}={package_version(p)}" for p in KEY_PACKAGES)
    return (f"{info.dataset_meta.get('dataset_id')}|{info.choice}|{info.max_episode_steps}"
            f"|spec:{spec}|{versions}")


_key = cache_key


class _Blind(Identity):
    """The random policy ignores observations: feed the runner a constant placeholder."""

    def one(self, obs: Any) -> np.ndarray:
        return np.zeros(1, dtype=np.float32)


def batch_sampler(space: Any) -> Any:
    """``act(batch, rewards) -> (len(batch), *space.shape)``: one ``space.sample()`` per row.

    For a bounded float ``Box`` the rows come from one ``uniform`` call over ``(rows, size)``:
    the same numbers, in the same order, from the same generator as ``rows`` calls of
    ``Box.sample`` (which draws only its bounded coordinates' uniforms, in C order), without the
    per-call masking ``Box.sample`` does; any other space calls ``sample`` per row.
    """
    import gymnasium as gym

    if (isinstance(space, gym.spaces.Box) and space.dtype.kind == "f"
            and space.is_bounded("both")):
        low, high = space.low.reshape(-1), space.high.reshape(-1)

        def fast(batch: np.ndarray, rewards: np.ndarray) -> np.ndarray:
            draws = space.np_random.uniform(low=low, high=high, size=(len(batch), low.size))
            return draws.reshape(len(batch), *space.shape).astype(space.dtype)

        return fast

    def each(batch: np.ndarray, rewards: np.ndarray) -> np.ndarray:
        return np.stack([np.asarray(space.sample()) for _ in range(len(batch))])

    return each


def _random_returns(info: EnvInfo) -> list[float]:
    make = make_env_fn(info)
    probe = make()
    space = probe.action_space
    probe.close()
    space.seed(RANDOM_SEED)
    act = batch_sampler(space)

    stats = run_episodes(act, lambda mask: None, make, _Blind(), episodes=RANDOM_EPISODES,
                         seed=RANDOM_SEED, num_envs=RANDOM_NUM_ENVS)
    return [e.episode_return for e in stats.episodes]


def compute_references(info: EnvInfo, dataset: Any, dataset_sha256: str) -> References:
    """Compute the references from scratch (no cache): the random episodes run again."""
    from jumpstart_zoo.datasets.minari_io import episode_returns

    randoms = _random_returns(info)
    meta = info.dataset_meta
    return References(r_random=float(np.mean(randoms)),
                      r_expert=float(np.mean(episode_returns(dataset))),
                      random_returns=randoms, dataset_sha256=dataset_sha256,
                      minari_ref_min=meta.get("ref_min_score"),
                      minari_ref_max=meta.get("ref_max_score"),
                      random_seeds=[RANDOM_SEED + i for i in range(len(randoms))])


def _from_cache(hit: Any, dataset_sha256: str) -> References | None:
    """A cache entry as References, or None when stale, from an older version, or malformed."""
    names = {f.name for f in fields(References)}
    if not isinstance(hit, dict) or set(hit) != names or hit["dataset_sha256"] != dataset_sha256:
        return None
    if (hit["method"] != METHOD or not isinstance(hit["random_returns"], list)
            or hit["expert_reference"] != "dataset_mean" or hit["r_expert_dataset_mean"] is not None
            or hit["expert_dataset"] is not None or hit["expert_dataset_sha256"] is not None
            or hit["expert_not_comparable"] is not None):
        return None
    if (not _number(hit["r_random"]) or not _number(hit["r_expert"])
            or not all(_number(r) for r in hit["random_returns"])
            or not all(v is None or _number(v) for v in (hit["minari_ref_min"], hit["minari_ref_max"]))):
        return None
    return References(**hit)


def get_references(info: EnvInfo, dataset: Any, dataset_sha256: str,
                   cache: str | Path | None = None) -> References:
    """Cached references for the env in ``info`` and its dataset (computing them if needed).

    Processes that miss the same key at once (the demo's workers starting a dataset's trials
    together) compute it once: each holds that key's lock (``<cache>.locks/<key digest>.lock``)
    while it computes, and the next one finds the entry when it gets the lock. A holder that
    takes over an hour is not waited for: the waiter computes the entry itself.
    """
    from filelock import FileLock, Timeout

    path = Path(cache) if cache else references_path()
    key = _key(info)
    ref = _from_cache(_read(path).get(key), dataset_sha256)
    if ref is not None:
        return ref
    locks = path.with_name(path.name + ".locks")
    locks.mkdir(parents=True, exist_ok=True)
    computing = FileLock(str(locks / f"{hashlib.sha256(key.encode()).hexdigest()[:32]}.lock"),
                         timeout=COMPUTE_WAIT_S)
    try:
        computing.acquire()
    except Timeout:
        computing = None
    try:
        ref = _from_cache(_read(path).get(key), dataset_sha256)
        if ref is None:
            ref = compute_references(info, dataset, dataset_sha256)
            _store(path, key, ref)
    finally:
        if computing is not None:
            computing.release()
    return ref


def _store(path: Path, key: str, ref: References) -> None:
    """Write one entry into the cache table (atomically, under the table's lock)."""
    from filelock import FileLock

    path.parent.mkdir(parents=True, exist_ok=True)
    with FileLock(str(path) + ".lock", timeout=600):
        table = _read(path)
        table[key] = asdict(ref)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".incomplete")
        with os.fdopen(fd, "w") as f:
            json.dump(table, f, indent=1, sort_keys=True)
        os.replace(tmp, path)


def _read(path: Path) -> dict[str, Any]:
    """The cache table, ``{}`` when the file is missing or corrupt.

    Corrupt (not JSON, not UTF-8, nested too deeply, not an object) is a cache miss: the entry
    is recomputed and the table written back, replacing the file atomically.
    """
    if not path.exists():
        return {}
    try:
        table = json.loads(path.read_text())
    except (ValueError, RecursionError):
        return {}
    return table if isinstance(table, dict) else {}


def _number(v: Any) -> bool:
    try:
        return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    except OverflowError:
        return False


def with_expert_override(refs: References, overrides: dict[str, float],
                         minari_id: str) -> References:
    """The references with ``r_expert`` from ``overrides[minari_id]`` when there is one.

    Args:
        refs: computed references (``expert_reference == "dataset_mean"``).
        overrides: a protocol's ``expert_overrides`` (``{Minari id: R_expert}``).
        minari_id: the dataset's Minari id.

    Returns:
        ``refs`` itself when no override applies; else a copy with ``r_expert`` = the override,
        ``expert_reference = "override"`` and ``r_expert_dataset_mean`` = the dataset's mean.
    """
    if minari_id not in overrides:
        return refs
    return dataclasses.replace(refs, r_expert=float(overrides[minari_id]),
                               expert_reference="override", r_expert_dataset_mean=refs.r_expert)


#: Where the expert siblings are listed (``{"siblings": {dataset: {"expert_dataset", "why"}}}``).
EXPERT_REFERENCES_FILE = "expert_references.json"
_MAX_REFERENCES_FILE = 1024**2


def expert_sibling(dataset: str) -> str | None:
    """The catalog name of ``dataset``'s expert sibling, or None when it is scored on its own data.

    Raises:
        DatasetError: ``manifests/expert_references.json`` is not a small JSON document of
            the expected shape, or names a dataset the catalog does not have.
    """
    from jumpstart_zoo import catalog
    from jumpstart_zoo._resources import manifests_dir
    from jumpstart_zoo.errors import DatasetError, DatasetNotFound

    path = manifests_dir() / EXPERT_REFERENCES_FILE
    if not path.is_file() or path.stat().st_size > _MAX_REFERENCES_FILE:
        raise DatasetError(dataset, str(path), f"not a regular file of at most {_MAX_REFERENCES_FILE} bytes")
    try:
        doc = json.loads(path.read_text())
        table = doc["siblings"]
        entry = table.get(dataset) if isinstance(table, dict) else None
        if doc.get("schema_version") != 1 or not isinstance(table, dict):
            raise ValueError("expected schema_version 1 and a 'siblings' object")
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise DatasetError(dataset, str(path), f"not an expert-references document ({exc})") from None
    if entry is None:
        return None
    sibling = entry.get("expert_dataset") if isinstance(entry, dict) else None
    if not isinstance(sibling, str):
        raise DatasetError(dataset, str(path), "its entry names no expert_dataset")
    try:
        return catalog.get(sibling).dataset
    except DatasetNotFound:
        raise DatasetError(dataset, str(path), f"its expert sibling {sibling!r} is not a catalog "
                                               "dataset") from None


def with_expert_sibling(refs: References, dataset: str) -> References:
    """The references with ``r_expert`` = the mean return of ``dataset``'s expert sibling.

    Args:
        refs: computed references (``expert_reference == "dataset_mean"``).
        dataset: the evaluated dataset's catalog name.

    Returns:
        ``refs`` itself when the dataset has no sibling (:func:`expert_sibling`); else a copy
        with ``expert_reference = "expert_sibling"``, ``r_expert`` the sibling's mean episode
        return, ``r_expert_dataset_mean`` the dataset's own, and the sibling's name and content
        sha256.

    Raises:
        FileNotFoundError: the sibling is not available locally (the message says how to get it).
        DatasetError: as :func:`expert_sibling`, or the sibling's metadata is unreadable.
    """
    from jumpstart_zoo.datasets.minari_io import content_sha256, episode_returns, load_dataset

    sibling = expert_sibling(dataset)
    if sibling is None:
        return refs
    ds = load_dataset(sibling)
    return dataclasses.replace(refs, r_expert=float(np.mean(episode_returns(ds))),
                               expert_reference="expert_sibling", r_expert_dataset_mean=refs.r_expert,
                               expert_dataset=sibling, expert_dataset_sha256=content_sha256(ds))


def horizon_mismatch(info: EnvInfo, expert_reference: str) -> str | None:
    """Why a data-derived ``R_expert`` cannot score an evaluation on ``info``, or None.

    A dataset's mean return (its own, or its expert sibling's: the same env) sums episodes that
    ran under the recorded env's time limit. An evaluation under another limit (the study's
    10,000 steps for PointMaze, whose data was recorded under a shorter one) sums longer or
    shorter episodes, and ``(R − R_random) / (R_expert − R_random)`` then compares returns over
    different horizons: the study's PointMaze scores mix them unless an override (measured at
    the evaluation's limit) is given. A protocol's ``expert_overrides`` entry is the protocol's
    own claim about its horizon and is taken as is.

    Args:
        info: the env evaluated (``max_episode_steps`` in force, ``recorded_max_episode_steps``).
        expert_reference: where ``R_expert`` comes from (``"override"`` is never a mismatch).
    """
    recorded, used = info.recorded_max_episode_steps, info.max_episode_steps
    if expert_reference == "override" or recorded is None or used == recorded:
        return None
    return (f"R_expert is the mean return of {info.dataset}'s episodes, recorded under a "
            f"{recorded}-step time limit; this evaluation's episodes run up to "
            f"{used if used is not None else 'unlimited'} steps, so no normalized score (a "
            f"protocol expert_overrides entry measured at that limit would give one)")


def with_expert_reference(refs: References, overrides: dict[str, float], minari_id: str,
                          dataset: str, info: EnvInfo | None = None) -> References:
    """``R_expert`` by precedence: the protocol's override, the expert sibling's, the dataset's own.

    ``refs`` are the computed references (the dataset's own mean); see
    :func:`with_expert_override` and :func:`with_expert_sibling`. With ``info`` (the env
    evaluated), ``expert_not_comparable`` says when that ``R_expert`` belongs to another time
    limit (:func:`horizon_mismatch`).
    """
    if minari_id in overrides:
        out = with_expert_override(refs, overrides, minari_id)
    else:
        out = with_expert_sibling(refs, dataset)
    why = horizon_mismatch(info, out.expert_reference) if info is not None else None
    return dataclasses.replace(out, expert_not_comparable=why) if why else out


def normalized_score(mean_return: float, low: float | None, high: float | None) -> float | None:
    """``(R − low) / (high − low)``, or None when a reference is missing or degenerate."""
    if low is None or high is None or high == low:
        return None
    return (float(mean_return) - float(low)) / (float(high) - float(low))

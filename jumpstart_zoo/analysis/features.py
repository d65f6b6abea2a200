"""Dataset features for the recommender, with unknown values explicit (NaN / None).

Three sources, best first:

1. the Minari dataset itself, when it is available locally (never downloaded here): size,
   episode count, episode-length and return statistics, reward sparsity, and the spaces;
2. ``manifests/dataset_features.csv``: what the dataset's environment tells when it is rebuilt
   from the catalog's ``env_id`` (observation and action dimensions, time limit), written by
   ``scripts/build_dataset_features.py``;
3. the catalog: collection, domain, expert source, action space, the env family and the
   dataset variant (``D4RL/antmaze/large-play-v1`` → family ``antmaze``, variant ``large-play``).

:func:`known_fraction` is the share of features that are known; the recommender falls back to
the global leaderboard below 35%.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
import pandas as pd

from .. import catalog
from .._resources import manifests_dir

__all__ = ["CATEGORICAL", "NUMERIC", "FEATURES", "family", "variant", "dataset_features",
           "features_table", "known_fraction", "FEATURES_RELPATH"]

CATEGORICAL = ("collection", "domain", "expert_source", "action_space", "variant")
ENV_NUMERIC = ("obs_dim", "action_dim", "max_episode_steps")
DATA_NUMERIC = ("total_steps", "total_episodes", "episode_len_mean", "episode_len_std",
                "return_mean", "return_std", "return_min", "return_max", "reward_sparsity")
NUMERIC = ENV_NUMERIC + DATA_NUMERIC
FEATURES = CATEGORICAL + NUMERIC
FEATURES_RELPATH = "dataset_features.csv"


def family(minari_id: str) -> str:
    """The environment family: the middle part of the Minari id (``hopper``, ``antmaze``)."""
    parts = minari_id.split("/")
    return parts[1] if len(parts) >= 3 else parts[0]


def variant(minari_id: str) -> str:
    """The dataset variant: the last part without its version (``medium-replay``)."""
    return re.sub(r"-v\d+$", "", minari_id.split("/")[-1])


def _env_table() -> pd.DataFrame:
    path = manifests_dir() / FEATURES_RELPATH
    if not path.is_file():
        return pd.DataFrame(columns=["dataset", *ENV_NUMERIC])
    return pd.read_csv(path).set_index("dataset")


def _space_dim(space: Any) -> float:
    import gymnasium as gym

    if isinstance(space, gym.spaces.Discrete):
        return float(space.n)
    return float(gym.spaces.flatdim(space))


def _from_minari(name: str) -> dict[str, float] | None:
    """Statistics of the local Minari dataset, or None when it is not available here."""
    from ..datasets.minari_io import load_dataset

    try:
        ds = load_dataset(name)
    except (FileNotFoundError, OSError, ValueError, LookupError):
        return None
    lengths, returns, zeros, steps = [], [], 0, 0
    for ep in ds.iterate_episodes():
        r = np.asarray(ep.rewards, dtype=float)
        lengths.append(r.size)
        returns.append(float(r.sum()))
        zeros += int((r == 0).sum())
        steps += r.size
    lengths_a, returns_a = np.asarray(lengths, float), np.asarray(returns, float)
    spec = getattr(ds, "env_spec", None)
    limit = getattr(spec, "max_episode_steps", None)
    return {"max_episode_steps": float(limit) if limit else math.nan,
            "total_steps": float(ds.total_steps), "total_episodes": float(ds.total_episodes),
            "episode_len_mean": float(lengths_a.mean()), "episode_len_std": float(lengths_a.std()),
            "return_mean": float(returns_a.mean()), "return_std": float(returns_a.std()),
            "return_min": float(returns_a.min()), "return_max": float(returns_a.max()),
            "reward_sparsity": zeros / steps if steps else math.nan,
            "obs_dim": _space_dim(ds.observation_space), "action_dim": _space_dim(ds.action_space)}


def dataset_features(name: str, *, use_minari: bool = True) -> dict[str, Any]:
    """Features of one catalog dataset; unknown numeric values are NaN, categoricals None.

    Raises:
        DatasetNotFound: the name is not in the catalog.
    """
    e = catalog.get(name)
    out: dict[str, Any] = {"dataset": e.dataset, "family": family(e.minari_id)}
    for c in CATEGORICAL:
        value = variant(e.minari_id) if c == "variant" else getattr(e, c, None)
        out[c] = value if value not in ("", None) else None
    out.update(dict.fromkeys(NUMERIC, math.nan))
    env = _env_table()
    if e.dataset in env.index:
        for c in ENV_NUMERIC:
            out[c] = float(env.loc[e.dataset, c])
    stats = _from_minari(e.dataset) if use_minari else None
    if stats:
        out.update(stats)
    return out


def features_table(datasets: list[str], *, use_minari: bool = True) -> pd.DataFrame:
    """One row per dataset: ``dataset``, ``family`` and :data:`FEATURES`."""
    return pd.DataFrame([dataset_features(d, use_minari=use_minari) for d in datasets])


def known_fraction(row: dict[str, Any] | pd.Series) -> float:
    """Share of :data:`FEATURES` that are known (not None/NaN)."""
    def is_known(v: Any) -> bool:
        return v is not None and not (isinstance(v, float) and math.isnan(v))

    known = sum(1 for f in FEATURES if is_known(row[f]))
    return known / len(FEATURES)

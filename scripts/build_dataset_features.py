"""Write manifests/dataset_features.csv: what each catalog dataset's environment tells.

For every catalog dataset the env named by its ``env_id`` is built (Gymnasium, MuJoCo,
Gymnasium-Robotics, ALE: all pinned dependencies) and its observation dimension (flattened),
action dimension (``n`` for discrete actions) and time limit are recorded. Datasets whose env
cannot be built here are left out (their features stay unknown). Atari observations are the
raw RGB frames (210 x 160 x 3 = 100,800). Run: ``.venv/bin/python scripts/build_dataset_features.py``.
"""

from __future__ import annotations

import csv
import sys
import warnings
from pathlib import Path

import gymnasium as gym

from jumpstart_zoo import catalog
from jumpstart_zoo.env_packages import register_env_packages

OUT = Path(__file__).resolve().parents[1] / "manifests" / "dataset_features.csv"


def main() -> None:
    register_env_packages()
    warnings.filterwarnings("ignore")
    rows, cache = [], {}
    for e in catalog.entries():
        if not e.env_id:
            continue
        if e.env_id not in cache:
            try:
                env = gym.make(e.env_id)
            except Exception as exc:  # an env this machine cannot build: features stay unknown
                print(f"skip {e.dataset}: {e.env_id}: {type(exc).__name__}: {exc}", file=sys.stderr)
                cache[e.env_id] = None
                continue
            act = env.action_space
            adim = act.n if isinstance(act, gym.spaces.Discrete) else gym.spaces.flatdim(act)
            limit = env.spec.max_episode_steps if env.spec else None
            cache[e.env_id] = (gym.spaces.flatdim(env.observation_space), int(adim), limit)
            env.close()
        if cache[e.env_id] is None:
            continue
        obs, adim, limit = cache[e.env_id]
        rows.append({"dataset": e.dataset, "env_id": e.env_id, "obs_dim": obs, "action_dim": adim,
                     "max_episode_steps": "" if limit is None else limit})
    with OUT.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["dataset", "env_id", "obs_dim", "action_dim",
                                          "max_episode_steps"])
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {len(rows)} rows to {OUT}")


if __name__ == "__main__":
    main()

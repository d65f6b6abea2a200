"""Regenerate manifests/datasets.csv from the study's dataset list.

Usage: python scripts/build_catalog.py [--source DIR] [--reference FILE] [--out FILE]

The study's 114 datasets come from the reference file, by default the copy the project ships,
``manifests/reference/datasets.csv`` (``--source DIR`` reads ``DIR/datasets.csv`` instead,
``--reference FILE`` names the file itself); this script adds what the reference
does not carry (the Gymnasium env id each Minari dataset was collected on, and the normalized
`filtered` flag) and appends the project's own demo datasets (collection `Demo`), which are
generated offline by `jumpstart_zoo.datasets.demo`. The env id here is the catalog's
expectation; evaluation always rebuilds the env from the dataset's own stored `env_spec`.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# Gymnasium / Gymnasium-Robotics env ids of the Minari datasets (Minari's own metadata).
_MAZE = {
    "umaze": "AntMaze_UMaze-v4",
    "umaze-diverse": "AntMaze_UMaze-v4",
    "medium-play": "AntMaze_Medium_Diverse_GR-v4",
    "medium-diverse": "AntMaze_Medium_Diverse_GR-v4",
    "large-play": "AntMaze_Large_Diverse_GR-v4",
    "large-diverse": "AntMaze_Large_Diverse_GR-v4",
}
_POINTMAZE = {
    "open": "PointMaze_Open-v3",
    "umaze": "PointMaze_UMaze-v3",
    "medium": "PointMaze_Medium-v3",
    "large": "PointMaze_Large-v3",
}
_ADROIT = {
    "door": "AdroitHandDoor-v1",
    "hammer": "AdroitHandHammer-v1",
    "pen": "AdroitHandPen-v1",
    "relocate": "AdroitHandRelocate-v1",
}
_MUJOCO = {
    "ant": "Ant-v5",
    "halfcheetah": "HalfCheetah-v5",
    "hopper": "Hopper-v5",
    "humanoid": "Humanoid-v5",
    "humanoidstandup": "HumanoidStandup-v5",
    "inverteddoublependulum": "InvertedDoublePendulum-v5",
    "invertedpendulum": "InvertedPendulum-v5",
    "pusher": "Pusher-v5",
    "reacher": "Reacher-v5",
    "swimmer": "Swimmer-v5",
    "walker2d": "Walker2d-v5",
}

# The project's own offline demo suite (namespace jumpstart-demo, never mistaken for study data).
DEMO = [
    # dataset, minari_id, expert_source, action_space, env_id
    ("demo-invertedpendulum-expert", "jumpstart-demo/invertedpendulum/expert-v0", "scripted",
     "continuous", "InvertedPendulum-v5"),
    ("demo-invertedpendulum-medium", "jumpstart-demo/invertedpendulum/medium-v0", "scripted",
     "continuous", "InvertedPendulum-v5"),
    ("demo-cartpole-scripted", "jumpstart-demo/cartpole/scripted-v0", "scripted",
     "discrete", "CartPole-v1"),
    ("demo-pointmaze-umaze", "jumpstart-demo/pointmaze/umaze-v0", "scripted", "continuous",
     "PointMaze_UMaze-v3"),
    ("demo-pointmaze-umaze-dense", "jumpstart-demo/pointmaze/umaze-dense-v0", "scripted",
     "continuous", "PointMaze_UMazeDense-v3"),
    ("demo-atari-breakout", "jumpstart-demo/breakout/scripted-v0", "scripted",
     "discrete", "ALE/Breakout-v5"),
    ("demo-atari-freeway", "jumpstart-demo/freeway/scripted-v0", "scripted", "discrete",
     "ALE/Freeway-v5"),
]

FIELDS = ["dataset", "minari_id", "collection", "domain", "expert_source", "action_space",
          "env_id", "ale_env", "paper_name", "in_study", "filtered"]


def domain_of(collection: str, env_id: str) -> str:
    """The env family that decides env and preprocessing recipes (Demo data included)."""
    if collection != "Demo":
        return collection
    if env_id.startswith("ALE/"):
        return "Atari"
    for prefix, domain in (("PointMaze_", "PointMaze"), ("AntMaze_", "AntMaze"),
                           ("AdroitHand", "Adroit"), ("FrankaKitchen", "Kitchen")):
        if env_id.startswith(prefix):
            return domain
    return "Classic" if env_id in ("CartPole-v1", "Acrobot-v1", "MountainCar-v0") else "MuJoCo"


def env_id_for(minari_id: str, collection: str, ale_env: str) -> str:
    """The env id a study dataset was collected on."""
    _, domain, rest = minari_id.split("/")
    variant = rest.rsplit("-v", 1)[0]
    if collection == "Atari":
        return ale_env
    if collection == "AntMaze":
        return _MAZE[variant]
    if collection == "PointMaze":
        base = _POINTMAZE[variant.removesuffix("-dense")]
        return base.replace("-v3", "Dense-v3") if variant.endswith("-dense") else base
    if collection == "Adroit":
        return _ADROIT[domain]
    if collection == "Kitchen":
        return "FrankaKitchen-v1"
    if collection == "MuJoCo":
        return _MUJOCO[domain]
    raise ValueError(f"no env id rule for {minari_id} ({collection})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--source", type=Path, default=ROOT / "manifests" / "reference",
                        help="folder holding the study's datasets.csv (default: the shipped copy)")
    parser.add_argument("--reference", type=Path, default=None,
                        help="the study's dataset list itself (default: SOURCE/datasets.csv)")
    parser.add_argument("--out", type=Path, default=ROOT / "manifests" / "datasets.csv")
    args = parser.parse_args()
    reference = args.reference or args.source / "datasets.csv"
    rows = []
    with reference.open(newline="") as f:
        for r in csv.DictReader(f):
            rows.append({
                "dataset": r["dataset"],
                "minari_id": r["minari_id"],
                "collection": r["collection"],
                "domain": r["collection"],
                "expert_source": r["expert_source"],
                "action_space": r["action_space"],
                "env_id": env_id_for(r["minari_id"], r["collection"], r["ale_env"]),
                "ale_env": r["ale_env"],
                "paper_name": r["paper_name"],
                "in_study": "true",
                "filtered": "false" if r["in_paper_table"].strip() == "yes" else "true",
            })
    for name, mid, source, space, env_id in DEMO:
        rows.append({"dataset": name, "minari_id": mid, "collection": "Demo",
                     "domain": domain_of("Demo", env_id), "expert_source": source, "action_space": space, "env_id": env_id,
                     "ale_env": env_id if env_id.startswith("ALE/") else "", "paper_name": "", "in_study": "false", "filtered": "false"})
    with args.out.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=FIELDS, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {len(rows)} datasets to {args.out}")


if __name__ == "__main__":
    main()

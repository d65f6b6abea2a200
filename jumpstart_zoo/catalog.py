"""The dataset catalog: the study's 114 Minari datasets plus the project's demo suite.

The data lives in ``manifests/datasets.csv`` (regenerate with ``scripts/build_catalog.py``);
this module reads it once and maps short names (the ``dataset`` part of a policy id, e.g.
``antmaze-large-play``) to Minari ids (``D4RL/antmaze/large-play-v1``) and back.
"""

from __future__ import annotations

import csv
import functools
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Literal

from ._resources import manifests_dir
from .errors import DatasetNotFound

if TYPE_CHECKING:
    import pandas as pd

__all__ = [
    "COLLECTIONS",
    "EXPERT_SOURCES",
    "DatasetEntry",
    "entries",
    "names",
    "get",
    "minari_id",
    "short_name",
    "as_dataframe",
]

COLLECTIONS = ("AntMaze", "Adroit", "Kitchen", "PointMaze", "MuJoCo", "Atari", "Demo")
EXPERT_SOURCES = ("human", "cloned", "RL", "RL+planner", "scripted")


@dataclass(frozen=True)
class DatasetEntry:
    """One row of the catalog.

    Attributes:
        dataset: short name, lower-case, used in policy ids.
        minari_id: the Minari dataset id (``namespace/name-vN``).
        collection: one of :data:`COLLECTIONS`.
        domain: the env family (``Atari``, ``AntMaze``, ``PointMaze``, ``Adroit``, ``Kitchen``,
            ``MuJoCo``, ``Classic``): the collection for study data, derived from the env for
            demo data; env and preprocessing recipes are keyed by it.
        expert_source: one of :data:`EXPERT_SOURCES` (the study's five groups).
        action_space: ``"continuous"`` or ``"discrete"``.
        env_id: the Gymnasium env id the data was collected on (the catalog's expectation;
            evaluation rebuilds the env from the dataset's stored spec).
        ale_env: the ALE env id for Atari datasets, else ``""``.
        paper_name: the game's name in the paper's tables (Atari), else ``""``.
        in_study: whether the JumpStart study trained on it (False for the demo suite).
        filtered: whether the study filtered it out of its analyses.
    """

    dataset: str
    minari_id: str
    collection: str
    domain: str
    expert_source: str
    action_space: Literal["continuous", "discrete"]
    env_id: str
    ale_env: str
    paper_name: str
    in_study: bool
    filtered: bool


@functools.lru_cache(maxsize=1)
def _load() -> tuple[dict[str, DatasetEntry], dict[str, str]]:
    by_name: dict[str, DatasetEntry] = {}
    by_minari: dict[str, str] = {}
    path = manifests_dir() / "datasets.csv"
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            entry = DatasetEntry(
                dataset=row["dataset"],
                minari_id=row["minari_id"],
                collection=row["collection"],
                domain=row["domain"],
                expert_source=row["expert_source"],
                action_space=row["action_space"],  # type: ignore[arg-type]
                env_id=row["env_id"],
                ale_env=row["ale_env"],
                paper_name=row["paper_name"],
                in_study=row["in_study"] == "true",
                filtered=row["filtered"] == "true",
            )
            by_name[entry.dataset] = entry
            by_minari[entry.minari_id] = entry.dataset
    return by_name, by_minari


def entries() -> list[DatasetEntry]:
    """All catalog rows, in file order."""
    return list(_load()[0].values())


def names() -> list[str]:
    """All short names, in file order."""
    return list(_load()[0])


def get(name_or_id: str) -> DatasetEntry:
    """Look a dataset up by short name or by Minari id.

    Raises:
        DatasetNotFound: neither a short name nor a Minari id in the catalog; the message
            names the closest short names.
    """
    by_name, by_minari = _load()
    if name_or_id in by_name:
        return by_name[name_or_id]
    if name_or_id in by_minari:
        return by_name[by_minari[name_or_id]]
    raise DatasetNotFound(name_or_id, list(by_name))


def minari_id(short: str) -> str:
    """Short name → Minari id (``antmaze-large-play`` → ``D4RL/antmaze/large-play-v1``)."""
    return get(short).minari_id


def short_name(minari_dataset_id: str) -> str:
    """Minari id → short name (``mujoco/hopper/expert-v0`` → ``hopper-expert``)."""
    by_name, by_minari = _load()
    if minari_dataset_id not in by_minari:
        raise DatasetNotFound(minari_dataset_id, list(by_minari))
    return by_minari[minari_dataset_id]


def as_dataframe() -> pd.DataFrame:
    """The catalog as a pandas DataFrame, one row per dataset."""
    import pandas as pd

    return pd.DataFrame([asdict(e) for e in entries()])

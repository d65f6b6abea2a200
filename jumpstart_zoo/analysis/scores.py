"""Dataset-level score tables: read and validate, or build from a zoo's trials.

The format is the one of the paper's table, shipped as
``manifests/reference/paper_continuous_scores.csv``: columns ``collection, dataset, algorithm,
score`` (+ optional ``ci95_halfwidth``). Grouping columns missing from a file (``collection``,
``expert_source``) are filled from the dataset catalog. The name ``"paper"`` (:data:`PAPER`)
stands for that shipped table wherever a scores file is read (``--scores paper``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .. import catalog
from .._resources import manifests_dir
from ..artifacts.model_card import ALGORITHM_NAMES as ALGORITHM_DISPLAY
from ..errors import DatasetNotFound, JumpStartZooError, UnknownAlgorithm

__all__ = ["ScoresError", "REQUIRED_COLUMNS", "PAPER", "paper_scores_path", "read_scores",
           "validate_scores", "dataset_scores", "zoo_scores", "select_algorithms"]

REQUIRED_COLUMNS = ("dataset", "algorithm", "score")

PAPER = "paper"
"""The name that :func:`read_scores` (and every ``--scores`` option) reads as the paper's table."""


def paper_scores_path() -> Path:
    """The shipped copy of the paper's continuous-control score table (see its folder's README)."""
    return manifests_dir() / "reference" / "paper_continuous_scores.csv"


class ScoresError(JumpStartZooError, ValueError):
    """A scores table is malformed; the message names the row or column."""


def _algorithm_key(name: str) -> str | None:
    """Study algorithm id (``iql``) of a name as files spell it (``IQL``, ``VQ-BeT``, ``Diffusion``)."""
    key = str(name).strip().lower()
    for short, display in ALGORITHM_DISPLAY.items():
        d = display.lower()
        if key in (short, d, d.replace("-", ""), d.removesuffix(" policy")):
            return short
    return None


def validate_scores(df: pd.DataFrame, source: str = "scores") -> pd.DataFrame:
    """Check and normalize a scores table; returns a copy with catalog grouping columns.

    Raises:
        ScoresError: missing columns, unknown datasets or algorithms, non-numeric or non-finite
            scores, or duplicate (dataset, algorithm) rows — naming the first offending row.
    """
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise ScoresError(f"{source}: missing column(s) {missing}; a scores table has "
                          f"{list(REQUIRED_COLUMNS)} (+ collection, ci95_halfwidth)")
    out = df.copy()
    for i, row in out.iterrows():
        try:
            entry = catalog.get(str(row["dataset"]))
        except DatasetNotFound as exc:
            raise ScoresError(f"{source}, row {i + 2}: {exc}") from None
        out.at[i, "dataset"] = entry.dataset
        algo = _algorithm_key(row["algorithm"])
        if algo is None:
            raise ScoresError(f"{source}, row {i + 2}: unknown algorithm {row['algorithm']!r}; valid: "
                              + ", ".join(ALGORITHM_DISPLAY))
        out.at[i, "algorithm"] = algo
        try:
            value = float(row["score"])
        except (TypeError, ValueError):
            raise ScoresError(f"{source}, row {i + 2}: score {row['score']!r} is not a number") from None
        if not np.isfinite(value):
            raise ScoresError(f"{source}, row {i + 2}: score {row['score']!r} is not finite")
        out.at[i, "score"] = value
    out["score"] = out["score"].astype(float)
    dupes = out[out.duplicated(["dataset", "algorithm"], keep=False)]
    if len(dupes):
        first = dupes.iloc[0]
        raise ScoresError(f"{source}: duplicate rows for ({first['dataset']}, {first['algorithm']}) "
                          f"at rows {[int(i) + 2 for i in dupes.index[:4]]}")
    entries = {e.dataset: e for e in catalog.entries()}
    if "collection" not in out.columns:
        out["collection"] = [entries[d].collection for d in out["dataset"]]
    out["expert_source"] = [entries[d].expert_source for d in out["dataset"]]
    out["action_space"] = [entries[d].action_space for d in out["dataset"]]
    return out.reset_index(drop=True)


def read_scores(path: str | Path) -> pd.DataFrame:
    """Read and validate a scores CSV.

    Args:
        path: a CSV file, or the string ``"paper"`` (:data:`PAPER`) for the paper's table shipped
            with the project. Only the plain string is special: a file that is named ``paper``
            is read as ``./paper`` or as a :class:`~pathlib.Path`.

    Raises:
        ScoresError: unreadable file or any :func:`validate_scores` problem.
    """
    if isinstance(path, str) and path == PAPER:
        path = paper_scores_path()
    try:
        df = pd.read_csv(path)
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
        raise ScoresError(f"{path}: unreadable scores file: {exc}") from None
    return validate_scores(df, str(path))


def dataset_scores(trials: pd.DataFrame, top_fraction: float = 0.25) -> pd.DataFrame:
    """The study's dataset-level score: mean normalized score of the top 25% of trials.

    Args:
        trials: rows with ``algorithm``, ``dataset``, ``normalized_score`` (e.g. a zoo's
            ``list_policies`` of trials).
        top_fraction: fraction of trials kept per (algorithm, dataset) (at least one).

    Returns:
        A validated scores table with ``n_trials``.
    """
    rows = []
    for (algo, ds), g in trials.dropna(subset=["normalized_score"]).groupby(["algorithm", "dataset"]):
        s = np.sort(g["normalized_score"].to_numpy())[::-1]
        k = max(1, int(np.ceil(top_fraction * len(s))))
        rows.append({"dataset": ds, "algorithm": algo, "score": float(s[:k].mean()),
                     "n_trials": len(s)})
    if not rows:
        raise ScoresError("no evaluated trials to aggregate")
    return validate_scores(pd.DataFrame(rows), "trials")


def zoo_scores(zoo: str | Path | None = None, top_fraction: float = 0.25) -> pd.DataFrame:
    """Dataset-level scores of a zoo's sweep trials, as :func:`dataset_scores`.

    Only ``trial-<n>`` rows count: retrained seeds and failed trials are left out.
    """
    from ..api import list_policies

    trials = list_policies(zoo=zoo, columns=["algorithm", "dataset", "trial", "normalized_score"],
                           sort=None)
    return dataset_scores(trials[trials["trial"].notna()], top_fraction)


def select_algorithms(scores: pd.DataFrame, names: list[str] | None) -> pd.DataFrame:
    """The rows of ``scores`` whose algorithm is one of ``names`` (all rows when None or empty).

    Names are read as :func:`validate_scores` reads them (``IQL``, ``iql``, ``VQ-BeT``).

    Raises:
        UnknownAlgorithm: a name is not an algorithm of the table; the message lists the table's.
    """
    if not names:
        return scores
    present = sorted(scores["algorithm"].unique())
    keep = []
    for name in names:
        key = _algorithm_key(name)
        if key is None or key not in present:
            reason = ("unknown algorithm" if key is None
                      else "no scores in this table for algorithm")
            raise UnknownAlgorithm(str(name), present, reason=reason, list_all=True)
        keep.append(key)
    return scores[scores["algorithm"].isin(keep)].reset_index(drop=True)

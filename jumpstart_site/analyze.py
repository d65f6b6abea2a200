"""The analyze page: the paper's published table beside what this zoo has measured.

The paper's dataset-level scores ship as ``manifests/reference/paper_continuous_scores.csv``
(:data:`jumpstart_zoo.analysis.scores.PAPER`); its leaderboard is computed with the same
analysis functions and seed as the zoo's, and every (dataset, algorithm) both have is listed with
the difference, so divergences are visible.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import pandas as pd

from jumpstart_zoo.analysis.leaderboard import leaderboard
from jumpstart_zoo.analysis.scores import PAPER, read_scores

from .state import Site
from .summary import BOOTSTRAP_REPS, BOOTSTRAP_SEED, records

__all__ = ["paper_scores", "paper_board", "analyze"]


@functools.lru_cache(maxsize=1)
def paper_scores() -> pd.DataFrame:
    """The paper's table, validated (read once per process)."""
    return read_scores(PAPER)


@functools.lru_cache(maxsize=8)
def paper_board(group: str, reps: int = BOOTSTRAP_REPS) -> pd.DataFrame:
    """The paper's leaderboard grouped by ``group``, as the zoo's is computed (cached)."""
    return leaderboard(paper_scores(), np.random.default_rng(BOOTSTRAP_SEED), by=group, reps=reps)


def analyze(site: Site, group: str) -> dict[str, Any]:
    """Both leaderboards, and the (dataset, algorithm) scores both tables hold, with differences."""
    paper = paper_scores()
    zoo = site.summary().scores
    both: list[dict[str, Any]] = []
    if zoo is not None:
        merged = paper.merge(zoo, on=["dataset", "algorithm"], suffixes=("_paper", "_zoo"))
        for r in merged.to_dict(orient="records"):
            both.append({"dataset": r["dataset"], "algorithm": r["algorithm"],
                         "paper": float(r["score_paper"]), "zoo": float(r["score_zoo"]),
                         "difference": float(r["score_zoo"] - r["score_paper"]),
                         "zoo_trials": int(r["n_trials"])})
    return {"group": group, "paper_source": "manifests/reference/paper_continuous_scores.csv",
            "paper_leaderboard": records(paper_board(group, site.bootstrap_reps)),
            "zoo_leaderboard": records(site.summary().board(group)), "both": both,
            "paper_rows": len(paper), "zoo_rows": 0 if zoo is None else len(zoo)}

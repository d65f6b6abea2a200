"""What the home and analyze pages show, computed once per manifest: counts, leaderboards, plots.

The index of datasets and algorithms the home page links is :class:`~jumpstart_site.hub.ZooHub`.

Dataset-level scores are the study's (mean of the top 25% of a dataset's sweep trials,
:func:`jumpstart_zoo.analysis.scores.dataset_scores`); leaderboards are
:func:`jumpstart_zoo.analysis.leaderboard.leaderboard` (IQM and optimality gap with 95%
stratified-bootstrap CIs, seeded, so a page shows the same interval on every load); the plot is
the analysis library's :func:`~jumpstart_zoo.analysis.plots.plot_leaderboard`, written as SVG.
"""

from __future__ import annotations

import math
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from jumpstart_zoo.analysis.leaderboard import leaderboard
from jumpstart_zoo.analysis.scores import ScoresError, dataset_scores

from .hub import ZooHub

__all__ = ["BOOTSTRAP_REPS", "BOOTSTRAP_SEED", "ZooSummary", "records"]

BOOTSTRAP_REPS = 1000
BOOTSTRAP_SEED = 0
_PLOT_LOCK = threading.Lock()  # pyplot keeps global state: one figure at a time per process


def records(df: pd.DataFrame) -> list[dict[str, Any]]:
    """DataFrame rows as JSON-able dicts (NaN → None)."""
    out = []
    for r in df.to_dict(orient="records"):
        out.append({k: (None if isinstance(v, float) and not math.isfinite(v) else
                        v.item() if isinstance(v, np.generic) else v) for k, v in r.items()})
    return out


class ZooSummary:
    """Counts, dataset-level scores, leaderboards and their plots of one manifest table.

    Args:
        table: the validated manifest.
        n_evaluations: rows of the zoo's ``evaluations.parquet``.
        reps: bootstrap replicates of every interval.
    """

    def __init__(self, table: pa.Table, n_evaluations: int, reps: int = BOOTSTRAP_REPS):
        self.reps = reps
        published = table.filter(pc.equal(table.column("status"), "published"))
        scored = pc.sum(pc.is_valid(published.column("normalized_score"))).as_py() or 0
        self.counts = {
            "policies": published.num_rows,
            "datasets": len(pc.unique(published.column("dataset"))),
            "algorithms": len(pc.unique(published.column("algorithm"))),
            "evaluated_policies": int(scored),
            "recorded_evaluations": int(n_evaluations),
            "failed_trials": table.num_rows - published.num_rows,
        }
        trials = published.filter(pc.equal(published.column("selector_kind"), "trial"))
        frame = trials.select(["algorithm", "dataset", "normalized_score"]).to_pandas()
        try:
            self.scores: pd.DataFrame | None = dataset_scores(frame)
        except ScoresError:  # no evaluated trials yet
            self.scores = None
        self._published = published
        self._hub: ZooHub | None = None
        self._boards: dict[str, pd.DataFrame] = {}
        self._plots: dict[str, bytes] = {}
        self._lock = threading.Lock()

    def hub(self) -> ZooHub:
        """The index of datasets and algorithms with their rankings (built once, cached)."""
        with self._lock:
            if self._hub is None:
                self._hub = ZooHub(self._published, self.scores)
            return self._hub

    def board(self, group: str) -> pd.DataFrame:
        """The leaderboard grouped by ``group`` (a catalog column), cached."""
        with self._lock:
            if group not in self._boards:
                if self.scores is None:
                    from jumpstart_zoo.analysis.leaderboard import LEADERBOARD_COLUMNS

                    self._boards[group] = pd.DataFrame(columns=LEADERBOARD_COLUMNS)
                else:
                    self._boards[group] = leaderboard(self.scores, np.random.default_rng(BOOTSTRAP_SEED),
                                                      by=group, reps=self.reps)
            return self._boards[group]

    def plot_svg(self, group: str) -> bytes | None:
        """The leaderboard of ``group`` drawn by the analysis library, as SVG (None: no scores)."""
        board = self.board(group)
        if board.empty:
            return None
        with _PLOT_LOCK:
            if group not in self._plots:
                from jumpstart_zoo.analysis.plots import plot_leaderboard

                with tempfile.TemporaryDirectory(prefix="jumpstart-site-") as tmp:
                    _, svg = plot_leaderboard(board, Path(tmp) / "leaderboard.svg")
                    self._plots[group] = svg.read_bytes()
            return self._plots[group]

    def dataset_scores_of(self, dataset: str) -> dict[str, dict[str, Any]]:
        """``{algorithm: {"score", "n_trials"}}`` of one dataset's top-25% scores."""
        if self.scores is None:
            return {}
        sub = self.scores[self.scores["dataset"] == dataset]
        return {r["algorithm"]: {"score": float(r["score"]), "n_trials": int(r["n_trials"])}
                for r in sub.to_dict(orient="records")}

"""``jumpstart-zoo recommend``: a dataset-conditioned top-3, and the recommender's evaluation."""

from __future__ import annotations

import json
import sys
from typing import Annotated

import numpy as np
import typer
from rich.console import Console

__all__ = ["recommend_cmd", "register"]

DEFAULT_SCORES = "the default zoo's dataset scores"


def _scores(scores: str | None, zoo: str | None):
    from ..analysis.scores import ScoresError, read_scores, zoo_scores

    if scores is not None and zoo is not None:
        raise ScoresError("give --scores FILE|paper or --zoo ZOO, not both")
    return read_scores(scores) if scores is not None else zoo_scores(zoo)


def recommend_cmd(
    dataset: Annotated[str | None, typer.Option("--dataset", "-d",
                                                help="The dataset to recommend for.")] = None,
    scores: Annotated[str | None, typer.Option("--scores", help="Training scores CSV, or 'paper' for "
                                               "the paper's table (default: " + DEFAULT_SCORES
                                               + ").")] = None,
    zoo: Annotated[str | None, typer.Option("--zoo", help="Train on a zoo's dataset scores.")] = None,
    evaluate: Annotated[bool, typer.Option("--evaluate", help="Leave-one-family-out evaluation of "
                                           "the models instead of a recommendation.")] = False,
    reps: Annotated[int, typer.Option("--reps")] = 1000,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Top-3 algorithms for a dataset from its features (forest ensemble; global fallback).

    Example: jumpstart-zoo recommend --dataset hopper-medium --scores paper
    """
    from ..analysis.recommender import evaluate_recommenders, recommend
    from ..analysis.scores import ScoresError

    table = _scores(scores, zoo)
    if evaluate:
        from .progress import progress

        with progress("recommend --evaluate") as report:
            out = evaluate_recommenders(table, np.random.default_rng(seed), reps=reps, seed=seed,
                                        progress=report)
        if not as_json:
            out.pop("per_dataset")
        sys.stdout.write(json.dumps(out, indent=1) + "\n")
        return
    if dataset is None:
        raise ScoresError("give --dataset D (or --evaluate)")
    rec = recommend(table, dataset, seed=seed)
    if as_json:
        sys.stdout.write(json.dumps({"dataset": rec.dataset, "method": rec.method,
                                     "known_fraction": rec.known_fraction, "reason": rec.reason,
                                     "top3": [{"algorithm": a, "predicted_score": s, "confidence": c}
                                              for a, s, c in rec.top3]}) + "\n")
        return
    console = Console()
    how = ("forest ensemble" if rec.method == "ensemble" else f"global leaderboard ({rec.reason})")
    console.print(f"{rec.dataset}: {rec.known_fraction:.0%} of features known; {how}")
    for k, (a, s, c) in enumerate(rec.top3, 1):
        conf = f", agreement {c:.0%}" if rec.method == "ensemble" else ""
        console.print(f"  {k}. {a}  predicted score {s:.3f}{conf}")


def register(app: typer.Typer) -> None:
    """Add ``recommend`` to the main app."""
    app.command("recommend")(recommend_cmd)

"""``jumpstart-zoo analyze sensitivity|defaults``: hyperparameter analyses over sweep trials.

Trials come from a zoo (its ``trial-<n>`` rows) or a CSV with columns ``algorithm, dataset,
normalized_score, hyperparameters`` (a JSON object per row).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from .analyze import PLOT_FORMS, analyze_app, check_plot

__all__ = ["load_trials"]


def load_trials(trials: Path | None, zoo: str | None):
    """A trials table from ``--trials FILE`` or ``--zoo`` (default zoo when neither)."""
    import pandas as pd

    from ..analysis.scores import ScoresError

    if trials is not None and zoo is not None:
        raise ScoresError("give --trials FILE or --zoo ZOO, not both")
    if trials is not None:
        try:
            return pd.read_csv(trials)
        except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError) as exc:
            raise ScoresError(f"{trials}: unreadable trials file: {exc}") from None
    from ..api import list_policies

    df = list_policies(zoo=zoo, columns=["algorithm", "dataset", "trial", "normalized_score",
                                         "hyperparameters"], sort=None)
    return df[df["trial"].notna()]


TrialsOpt = Annotated[Path | None, typer.Option("--trials", help="Trials CSV (algorithm, dataset, "
                                                "normalized_score, hyperparameters JSON).")]
ZooOpt = Annotated[str | None, typer.Option("--zoo", help="A zoo's sweep trials (default zoo).")]


@analyze_app.command("sensitivity")
def sensitivity_cmd(
    trials: TrialsOpt = None,
    zoo: ZooOpt = None,
    min_trials: Annotated[int, typer.Option("--min-trials")] = 5,
    top_k: Annotated[int, typer.Option("--top-k")] = 3,
    plot: Annotated[Path | None, typer.Option("--plot", help="Heatmap, needs --algorithm ("
                                              + PLOT_FORMS + ").")] = None,
    bars: Annotated[Path | None, typer.Option("--bars", help="Bars of each parameter's median "
                                              "share per algorithm (all, or --algorithm) ("
                                              + PLOT_FORMS + ").")] = None,
    algorithm: Annotated[str | None, typer.Option("--algorithm", "-a",
                                                  help="The heatmap's (and bars') algorithm.")] = None,
) -> None:
    """Spearman |rho| shares of each hyperparameter per sweep, medians, top-k cumulative share.

    Example: jumpstart-zoo analyze sensitivity --zoo ~/.cache/jumpstart_zoo/zoo --bars sensitivity
    """
    from ..analysis.sensitivity import hyperparameter_sensitivity
    from ..errors import InvalidOption

    check_plot(plot)
    check_plot(bars)
    out = hyperparameter_sensitivity(load_trials(trials, zoo), min_trials=min_trials, top_k=top_k)
    if plot is not None:
        if algorithm not in out["summary"]:
            raise InvalidOption("--algorithm", algorithm, sorted(out["summary"]),
                                reason="the heatmap needs an algorithm with analysed sweeps")
        from ..analysis.plots import plot_sensitivity

        plot_sensitivity(out, algorithm, plot)
    if bars is not None:
        from ..analysis.figures import plot_sensitivity_bars

        plot_sensitivity_bars(out, bars, algorithms=[algorithm] if algorithm else None)
    sys.stdout.write(json.dumps(out, indent=1) + "\n")


@analyze_app.command("defaults")
def defaults_cmd(
    algorithm: Annotated[str, typer.Option("--algorithm", "-a")],
    trials: TrialsOpt = None,
    zoo: ZooOpt = None,
    action_space: Annotated[str, typer.Option("--action-space", help="continuous | discrete")] = "continuous",
    top_fraction: Annotated[float, typer.Option("--top-fraction")] = 0.10,
    folds: Annotated[int, typer.Option("--folds", help="k of the held-out evaluation (0: none).")] = 0,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    out: Annotated[Path | None, typer.Option("--out", help="Write the config file here "
                                             "(what `train --config` reads).")] = None,
    folds_dir: Annotated[Path | None, typer.Option("--folds-dir", help="Write each fold's "
                                                   "config here, to train on its held-out datasets.")] = None,
) -> None:
    """Median-transfer defaults of one algorithm, optionally with k-fold held-out evaluation.

    Example: jumpstart-zoo analyze defaults -a iql --zoo Z --folds 5 --out iql-defaults.json
    """
    from ..analysis.defaults import defaults_cv, median_defaults, write_config
    from ..errors import InvalidOption

    if action_space not in ("continuous", "discrete"):
        raise InvalidOption("--action-space", action_space, ["continuous", "discrete"])
    table = load_trials(trials, zoo)
    doc = {"defaults": median_defaults(table, algorithm, action_space, top_fraction=top_fraction)}
    if folds:
        doc["cv"] = defaults_cv(table, algorithm, np.random.default_rng(seed),
                                action_kind=action_space, folds=folds, top_fraction=top_fraction)
        if folds_dir is not None:
            for f in doc["cv"]["folds"]:
                write_config(f["config"], folds_dir / f"{algorithm}-fold-{f['fold']}.json")
    if out is not None:
        write_config(doc["defaults"], out)
    sys.stdout.write(json.dumps(doc, indent=1) + "\n")

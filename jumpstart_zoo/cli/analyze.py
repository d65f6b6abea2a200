"""``jumpstart-zoo analyze``: leaderboards and ranking fragility from a scores file or a zoo."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

__all__ = ["analyze_app"]

analyze_app = typer.Typer(no_args_is_help=True, help="The study's analyses (IQM, optimality gap, "
                                                     "subset sensitivity).")


def _scores(scores: Path | None, zoo: str | None):
    from ..analysis.scores import ScoresError, dataset_scores, read_scores

    if (scores is None) == (zoo is None):
        raise ScoresError("give exactly one of --scores FILE or --zoo ZOO")
    if scores is not None:
        return read_scores(scores)
    from ..api import list_policies

    trials = list_policies(zoo=zoo, columns=["algorithm", "dataset", "normalized_score"], sort=None)
    return dataset_scores(trials)


def _format(df, fmt: str) -> str:
    from ..analysis.scores import ScoresError

    if fmt == "csv":
        return df.to_csv(index=False)
    if fmt == "json":
        return json.dumps(df.to_dict(orient="records"), indent=1) + "\n"
    if fmt in ("md", "latex"):
        best_iqm = df.groupby("group")["iqm"].transform("max")
        best_og = df.groupby("group")["optimality_gap"].transform("min")
        lines = []
        for r, bi, bo in zip(df.itertuples(index=False), best_iqm, best_og, strict=True):
            iqm = f"{r.iqm:.3f} ± {(r.iqm_high - r.iqm_low) / 2:.3f}"
            og = f"{r.optimality_gap:.3f} ± {(r.og_high - r.og_low) / 2:.3f}"
            if fmt == "md":
                iqm = f"**{iqm}**" if r.iqm == bi else iqm
                og = f"**{og}**" if r.optimality_gap == bo else og
                lines.append(f"| {r.group} | {r.algorithm} | {r.n_datasets} | {iqm} | {og} |")
            else:
                iqm = iqm.replace("±", r"$\pm$")
                og = og.replace("±", r"$\pm$")
                iqm = rf"\textbf{{{iqm}}}" if r.iqm == bi else iqm
                og = rf"\textbf{{{og}}}" if r.optimality_gap == bo else og
                lines.append(f"{r.group} & {r.algorithm} & {r.n_datasets} & {iqm} & {og} \\\\")
        if fmt == "md":
            head = ("| group | algorithm | datasets | IQM (95% CI ±) | optimality gap (95% CI ±) |\n"
                    "|---|---|---|---|---|")
            return head + "\n" + "\n".join(lines) + "\n"
        return ("\\begin{tabular}{llrcc}\n\\toprule\ngroup & algorithm & datasets & IQM & OG \\\\\n"
                "\\midrule\n" + "\n".join(lines) + "\n\\bottomrule\n\\end{tabular}\n")
    raise ScoresError(f"unknown format '{fmt}'; valid: md, csv, latex, json")


@analyze_app.command("leaderboard")
def leaderboard_cmd(
    scores: Annotated[Path | None, typer.Option("--scores", help="Scores CSV (collection, "
                                                "dataset, algorithm, score).")] = None,
    zoo: Annotated[str | None, typer.Option("--zoo", help="Aggregate a zoo's trials (top 25%).")] = None,
    by: Annotated[str, typer.Option("--by", help="collection | expert_source | none")] = "collection",
    fmt: Annotated[str, typer.Option("--format", help="md | csv | latex | json")] = "md",
    seed: Annotated[int, typer.Option("--seed")] = 0,
    reps: Annotated[int, typer.Option("--reps", help="Bootstrap replicates.")] = 2000,
    plot: Annotated[Path | None, typer.Option("--plot", help="Also write an interval plot (PNG).")] = None,
) -> None:
    """IQM and optimality gap per algorithm with 95% stratified-bootstrap CIs.

    Example: jumpstart-zoo analyze leaderboard --scores paper_continuous_scores.csv --format md
    """
    from ..analysis.leaderboard import leaderboard
    from ..analysis.scores import ScoresError

    if by not in ("collection", "expert_source", "none"):
        raise ScoresError(f"--by must be collection, expert_source or none, not '{by}'")
    df = leaderboard(_scores(scores, zoo), np.random.default_rng(seed),
                     by=None if by == "none" else by, reps=reps)
    sys.stdout.write(_format(df, fmt))
    if plot is not None:
        from ..analysis.plots import plot_leaderboard

        plot_leaderboard(df, plot)


@analyze_app.command("subsets")
def subsets_cmd(
    scores: Annotated[Path | None, typer.Option("--scores")] = None,
    zoo: Annotated[str | None, typer.Option("--zoo")] = None,
    sizes: Annotated[str, typer.Option("--sizes")] = "10,12,15,20,25",
    samples: Annotated[int, typer.Option("--samples")] = 2000,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    crown: Annotated[str | None, typer.Option("--crown", help="Also search the subset that puts "
                                              "this algorithm first by the largest margin.")] = None,
    crown_size: Annotated[int, typer.Option("--crown-size")] = 10,
) -> None:
    """Ranking fragility: Kendall's tau to the full suite and conflicting winners per subset size.

    Example: jumpstart-zoo analyze subsets --scores s.csv --sizes 10,12,15,20 --samples 2000 --seed 0
    """
    from ..analysis.scores import ScoresError
    from ..analysis.subsets import best_subset_for, subset_sensitivity

    try:
        size_list = [int(s) for s in sizes.split(",") if s.strip()]
    except ValueError:
        raise ScoresError(f"--sizes must be comma-separated integers, got '{sizes}'") from None
    table = _scores(scores, zoo)
    rng = np.random.default_rng(seed)
    out = subset_sensitivity(table, size_list, samples, rng)
    if crown:
        out["crown"] = best_subset_for(table, crown, crown_size, rng)
    sys.stdout.write(json.dumps(out, indent=1) + "\n")

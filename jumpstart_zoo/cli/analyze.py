"""``jumpstart-zoo analyze``: leaderboards, profiles, ranking fragility and transfer.

Scores come from a file or a zoo; ``--scores paper`` reads the paper's table shipped with the
project (``manifests/reference/``). Every ``--plot``-like option takes ``OUT``, ``OUT.png`` or
``OUT.svg`` and writes both ``OUT.png`` and ``OUT.svg``; the path is checked before any work.
Long computations report progress on stderr (:mod:`.progress`).

The hyperparameter analyses (``sensitivity``, ``defaults``) live in :mod:`.hparams`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

__all__ = ["analyze_app", "check_plot"]

analyze_app = typer.Typer(no_args_is_help=True, help="The study's analyses (IQM, optimality gap, "
                                                     "subset sensitivity).")


BY_CHOICES = ("collection", "expert_source", "action_space", "none")


SCORES_HELP = ("Scores CSV (collection, dataset, algorithm, score), or 'paper' for the paper's "
               "table shipped in manifests/reference/.")


PLOT_FORMS = "OUT, OUT.png or OUT.svg: writes OUT.png and OUT.svg"
ALGORITHMS_HELP = "Only these algorithms, comma-separated (e.g. iql,cql,act)."


def _scores(scores: str | None, zoo: str | None, algorithms: str | None = None):
    from ..analysis.scores import ScoresError, read_scores, select_algorithms, zoo_scores

    if (scores is None) == (zoo is None):
        raise ScoresError("give exactly one of --scores FILE|paper or --zoo ZOO")
    table = read_scores(scores) if scores is not None else zoo_scores(zoo)
    names = [a.strip() for a in (algorithms or "").split(",") if a.strip()]
    return select_algorithms(table, names)


def check_plot(path: Path | None) -> None:
    """Fail on an unusable figure path before the analysis runs (see ``figure_paths``)."""
    if path is not None:
        from ..analysis.figures import figure_paths

        figure_paths(path)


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
    scores: Annotated[str | None, typer.Option("--scores", help=SCORES_HELP)] = None,
    zoo: Annotated[str | None, typer.Option("--zoo", help="Aggregate a zoo's trials (top 25%).")] = None,
    by: Annotated[str, typer.Option("--by", help="collection | expert_source | action_space | "
                                    "none")] = "collection",
    fmt: Annotated[str, typer.Option("--format", help="md | csv | latex | json")] = "md",
    seed: Annotated[int, typer.Option("--seed")] = 0,
    reps: Annotated[int, typer.Option("--reps", help="Bootstrap replicates.")] = 2000,
    plot: Annotated[Path | None, typer.Option("--plot", help="Also draw the intervals ("
                                              + PLOT_FORMS + ").")] = None,
    algorithms: Annotated[str | None, typer.Option("--algorithms", help=ALGORITHMS_HELP)] = None,
) -> None:
    """IQM and optimality gap per algorithm with 95% stratified-bootstrap CIs.

    Example: jumpstart-zoo analyze leaderboard --scores paper --format md
    """
    from ..analysis.leaderboard import leaderboard
    from ..errors import InvalidOption

    if by not in BY_CHOICES:
        raise InvalidOption("--by", by, BY_CHOICES)
    check_plot(plot)
    df = leaderboard(_scores(scores, zoo, algorithms), np.random.default_rng(seed),
                     by=None if by == "none" else by, reps=reps)
    sys.stdout.write(_format(df, fmt))
    if plot is not None:
        from ..analysis.plots import plot_leaderboard

        plot_leaderboard(df, plot)


@analyze_app.command("profiles")
def profiles_cmd(
    scores: Annotated[str | None, typer.Option("--scores", help=SCORES_HELP)] = None,
    zoo: Annotated[str | None, typer.Option("--zoo")] = None,
    algorithms: Annotated[str | None, typer.Option("--algorithms", help=ALGORITHMS_HELP)] = None,
    points: Annotated[int, typer.Option("--points", help="Thresholds tau, from 0 to max(1, "
                                        "98th percentile of the scores).")] = 101,
    reps: Annotated[int, typer.Option("--reps", help="Bootstrap replicates.")] = 2000,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    plot: Annotated[Path | None, typer.Option("--plot", help="Draw the profiles with their bands ("
                                              + PLOT_FORMS + ").")] = None,
) -> None:
    """Performance profiles: fraction of datasets scoring above tau, with bootstrap bands.

    Example: jumpstart-zoo analyze profiles --scores paper --plot profiles
    """
    from ..analysis.leaderboard import default_taus, performance_profiles
    from ..analysis.scores import ScoresError
    from .progress import progress

    if points < 2 or reps < 1:
        raise ScoresError(f"--points must be >= 2 and --reps >= 1, got {points} and {reps}")
    check_plot(plot)
    table = _scores(scores, zoo, algorithms)
    with progress("analyze profiles") as report:
        out = performance_profiles(table, np.random.default_rng(seed),
                                   taus=default_taus(table, points), reps=reps, progress=report)
    if plot is not None:
        from ..analysis.figures import plot_profiles

        plot_profiles(out, plot)
    sys.stdout.write(json.dumps(out, indent=1) + "\n")


@analyze_app.command("subsets")
def subsets_cmd(
    scores: Annotated[str | None, typer.Option("--scores", help=SCORES_HELP)] = None,
    zoo: Annotated[str | None, typer.Option("--zoo")] = None,
    sizes: Annotated[str, typer.Option("--sizes")] = "10,12,15,20,25",
    samples: Annotated[int, typer.Option("--samples")] = 2000,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    algorithms: Annotated[str | None, typer.Option("--algorithms", help=ALGORITHMS_HELP)] = None,
    crown: Annotated[str | None, typer.Option("--crown", help="Also search the subset that puts "
                                              "this algorithm first by the largest margin.")] = None,
    crown_size: Annotated[int, typer.Option("--crown-size")] = 10,
    plot: Annotated[Path | None, typer.Option("--plot", help="Draw Kendall's tau to the full suite "
                                              "against n, with the band of 95% of subsets ("
                                              + PLOT_FORMS + ").")] = None,
    winners_plot: Annotated[Path | None, typer.Option(
        "--winners-plot", help="Draw the chance that two random subsets of n datasets pick "
        "different winners against n, with a bootstrap band (" + PLOT_FORMS + ").")] = None,
) -> None:
    """Ranking fragility: Kendall's tau to the full suite and conflicting winners per subset size.

    Example: jumpstart-zoo analyze subsets --scores paper --plot tau --winners-plot winners
    """
    from ..analysis.scores import ScoresError
    from ..analysis.subsets import best_subset_for, subset_draws, summarize_draws
    from .progress import progress

    try:
        size_list = [int(s) for s in sizes.split(",") if s.strip()]
    except ValueError:
        raise ScoresError(f"--sizes must be comma-separated integers, got '{sizes}'") from None
    check_plot(plot)
    check_plot(winners_plot)
    table = _scores(scores, zoo, algorithms)
    rng = np.random.default_rng(seed)
    with progress("analyze subsets") as report:
        draws = subset_draws(table, size_list, samples, rng, progress=report)
    out = summarize_draws(draws)
    if crown:
        out["crown"] = best_subset_for(table, crown, crown_size, rng)
    if plot is not None:
        from ..analysis.figures import plot_subset_tau

        plot_subset_tau(out, plot)
    if winners_plot is not None:
        from ..analysis.figures import plot_winner_disagreement
        from ..analysis.subsets import winner_disagreement

        plot_winner_disagreement(winner_disagreement(draws, seed=seed), winners_plot,
                                 n_datasets=out["n_datasets"], samples=samples)
    sys.stdout.write(json.dumps(out, indent=1) + "\n")


@analyze_app.command("transfer")
def transfer_cmd(
    scores: Annotated[str | None, typer.Option("--scores", help=SCORES_HELP)] = None,
    zoo: Annotated[str | None, typer.Option("--zoo")] = None,
    groups: Annotated[str, typer.Option("--groups", help="expert_source | collection | "
                                        "action_space")] = "expert_source",
    reps: Annotated[int, typer.Option("--reps", help="Random regroupings of the baseline.")] = 1000,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    fmt: Annotated[str, typer.Option("--format", help="json")] = "json",
    plot: Annotated[Path | None, typer.Option("--plot", help="Also draw the tau matrices ("
                                              + PLOT_FORMS + ").")] = None,
    algorithms: Annotated[str | None, typer.Option("--algorithms", help=ALGORITHMS_HELP)] = None,
) -> None:
    """Do rankings transfer across groups? Pairwise Kendall's tau and a size-matched baseline.

    Example: jumpstart-zoo analyze transfer --scores s.csv --groups expert_source --format json
    """
    from ..analysis.transfer import group_transfer
    from ..errors import InvalidOption
    from .progress import progress

    if fmt != "json":
        raise InvalidOption("--format", fmt, ["json"])
    if groups not in BY_CHOICES[:-1]:
        raise InvalidOption("--groups", groups, BY_CHOICES[:-1])
    check_plot(plot)
    table = _scores(scores, zoo, algorithms)
    with progress("analyze transfer") as report:
        out = group_transfer(table, groups, np.random.default_rng(seed), reps=reps, progress=report)
    if plot is not None:
        from ..analysis.plots import plot_transfer

        plot_transfer(out, plot)
    sys.stdout.write(json.dumps(out, indent=1) + "\n")

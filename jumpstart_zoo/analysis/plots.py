"""The analysis figures (matplotlib, Agg backend): each written as a PNG + SVG pair.

Leaderboard intervals, sensitivity heatmaps, transfer τ matrices; the paths follow
:func:`~jumpstart_zoo.analysis.figures.figure_paths` (``OUT``, ``OUT.png`` or ``OUT.svg`` write
``OUT.png`` and ``OUT.svg``). The other figures (performance profiles, subset curves,
sensitivity bars) are in :mod:`.figures`.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from ..errors import UnknownAlgorithm
from .figures import pyplot, save_figure

__all__ = ["plot_leaderboard", "plot_sensitivity", "plot_transfer"]


def plot_sensitivity(result: dict, algorithm: str, path: str | Path) -> tuple[Path, Path]:
    """Heatmap of hyperparameter shares (datasets × parameters) of one algorithm.

    Args:
        result: the output of :func:`~jumpstart_zoo.analysis.sensitivity.hyperparameter_sensitivity`.
        algorithm: whose sweeps to draw.
        path: the figure path (``OUT``, ``OUT.png`` or ``OUT.svg``).
    """
    plt = pyplot()
    per = pd.DataFrame(result["per_dataset"])
    per = per[per["algorithm"] == algorithm]
    if per.empty:
        raise UnknownAlgorithm(algorithm, sorted(result["summary"]),
                               reason="no analysed sweeps for algorithm", list_all=True)
    order = [r["param"] for r in result["summary"][algorithm]]
    wide = per.pivot(index="dataset", columns="param", values="share").reindex(columns=order)
    fig, ax = plt.subplots(figsize=(2.5 + 0.7 * len(order), 1.5 + 0.35 * len(wide)),
                           layout="constrained")
    im = ax.imshow(wide.to_numpy(dtype=float), cmap="viridis", vmin=0, aspect="auto")
    ax.set_xticks(range(len(order)), order, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(len(wide)), list(wide.index), fontsize=8)
    ax.set_title(f"{algorithm}: share |ρ_h| / Σ|ρ_j|", fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.04)
    return save_figure(fig, path)


def plot_transfer(result: dict, path: str | Path) -> tuple[Path, Path]:
    """The pairwise Kendall's τ matrices (IQM, optimality gap) between groups.

    Args:
        result: the output of :func:`~jumpstart_zoo.analysis.transfer.group_transfer`.
        path: the figure path (``OUT``, ``OUT.png`` or ``OUT.svg``).
    """
    plt = pyplot()
    names = [g["group"] for g in result["groups"]]
    fig, axes = plt.subplots(1, 2, figsize=(1.5 + 1.6 * len(names), 1.2 + 0.6 * len(names)),
                             layout="constrained")
    for ax, key, label in ((axes[0], "tau_iqm", "IQM"), (axes[1], "tau_og", "optimality gap")):
        m = result[key]
        im = ax.imshow(m, cmap="coolwarm", vmin=-1, vmax=1)
        for i, row in enumerate(m):
            for j, v in enumerate(row):
                ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7)
        ax.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=8)
        ax.set_yticks(range(len(names)), names, fontsize=8)
        ax.set_title(f"Kendall's τ by {result['by']} ({label})", fontsize=9)
    fig.colorbar(im, ax=list(axes), shrink=0.8)
    return save_figure(fig, path)


def plot_leaderboard(board: pd.DataFrame, path: str | Path) -> tuple[Path, Path]:
    """One panel per group and metric: point estimate with its 95% CI per algorithm.

    Args:
        board: rows of :func:`~jumpstart_zoo.analysis.leaderboard.leaderboard`.
        path: the figure path (``OUT``, ``OUT.png`` or ``OUT.svg``).
    """
    plt = pyplot()
    groups = list(dict.fromkeys(board["group"]))
    height = 0.35 * board["algorithm"].nunique() * len(groups) + 1.5
    fig, axes = plt.subplots(len(groups), 2, figsize=(9, height), squeeze=False)
    for row, group in enumerate(groups):
        g = board[board["group"] == group].sort_values("iqm")
        for col, (metric, lo, hi, label) in enumerate((("iqm", "iqm_low", "iqm_high", "IQM"),
                                                        ("optimality_gap", "og_low", "og_high",
                                                         "Optimality gap"))):
            ax = axes[row][col]
            y = range(len(g))
            ax.hlines(list(y), g[lo], g[hi], color="tab:blue", linewidth=6, alpha=0.5)
            ax.plot(g[metric], list(y), "k|", markersize=12)
            ax.set_yticks(list(y), g["algorithm"])
            ax.set_title(f"{group}: {label}", fontsize=9)
            ax.grid(axis="x", alpha=0.3)
    return save_figure(fig, path)

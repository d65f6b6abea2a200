"""Interval plots of leaderboards, in the style of the study's leaderboard figures."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

__all__ = ["plot_leaderboard"]


def plot_leaderboard(board: pd.DataFrame, path: str | Path) -> Path:
    """One panel per group and metric: point estimate with its 95% CI per algorithm.

    Args:
        board: rows of :func:`~jumpstart_zoo.analysis.leaderboard.leaderboard`.
        path: the PNG to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out

"""The analysis figures (matplotlib, Agg backend, PNG).

Leaderboard intervals, subset-fragility curves, sensitivity heatmaps, transfer τ matrices.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

__all__ = ["plot_leaderboard", "plot_subsets", "plot_sensitivity", "plot_transfer"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | Path) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    if fig.get_layout_engine() is None:
        fig.tight_layout()
    fig.savefig(out, dpi=120)
    fig.clf()
    _pyplot().close(fig)
    return out


def plot_subsets(result: dict, path: str | Path) -> Path:
    """Mean ± std Kendall's τ to the full suite, and the conflicting-winner rate, against n.

    Args:
        result: the output of :func:`~jumpstart_zoo.analysis.subsets.subset_sensitivity`.
        path: the PNG to write.
    """
    plt = _pyplot()
    sizes = result["sizes"]
    n = [s["n"] for s in sizes]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
    for key, label in (("iqm", "IQM"), ("og", "optimality gap")):
        mean = [s[f"mean_tau_{key}"] for s in sizes]
        std = [s[f"std_tau_{key}"] for s in sizes]
        a.errorbar(n, mean, yerr=std, marker="o", capsize=3, label=label)
    a.set_xlabel("datasets in the subset (n)")
    a.set_ylabel("Kendall's τ to the full suite")
    a.legend(fontsize=8)
    a.grid(alpha=0.3)
    b.plot(n, [s["conflicting_winner_rate"] for s in sizes], marker="o", color="tab:red")
    b.set_xlabel("datasets in the subset (n)")
    b.set_ylabel("another winner under both metrics")
    b.grid(alpha=0.3)
    return _save(fig, path)


def plot_sensitivity(result: dict, algorithm: str, path: str | Path) -> Path:
    """Heatmap of hyperparameter shares (datasets × parameters) of one algorithm.

    Args:
        result: the output of :func:`~jumpstart_zoo.analysis.sensitivity.hyperparameter_sensitivity`.
        algorithm: whose sweeps to draw.
        path: the PNG to write.
    """
    plt = _pyplot()
    per = pd.DataFrame(result["per_dataset"])
    per = per[per["algorithm"] == algorithm]
    if per.empty:
        raise ValueError(f"no sensitivity rows for '{algorithm}'")
    order = [r["param"] for r in result["summary"][algorithm]]
    wide = per.pivot(index="dataset", columns="param", values="share").reindex(columns=order)
    fig, ax = plt.subplots(figsize=(2.5 + 0.7 * len(order), 1.5 + 0.35 * len(wide)),
                           layout="constrained")
    im = ax.imshow(wide.to_numpy(dtype=float), cmap="viridis", vmin=0, aspect="auto")
    ax.set_xticks(range(len(order)), order, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(len(wide)), list(wide.index), fontsize=8)
    ax.set_title(f"{algorithm}: share |ρ_h| / Σ|ρ_j|", fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.04)
    return _save(fig, path)


def plot_transfer(result: dict, path: str | Path) -> Path:
    """The pairwise Kendall's τ matrices (IQM, optimality gap) between groups.

    Args:
        result: the output of :func:`~jumpstart_zoo.analysis.transfer.group_transfer`.
        path: the PNG to write.
    """
    plt = _pyplot()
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
    return _save(fig, path)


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

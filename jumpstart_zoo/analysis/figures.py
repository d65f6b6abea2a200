"""The study's figures as PNG + SVG pairs, written atomically (matplotlib, Agg backend).

Output paths: every figure is written twice from one ``OUT``: ``OUT``, ``OUT.png`` and
``OUT.svg`` all mean the pair ``OUT.png`` + ``OUT.svg`` (:func:`figure_paths`); any other
suffix is an :class:`~jumpstart_zoo.errors.InvalidOutputPath`. Both files are rendered to
temporary files in the target folder and renamed into place only when both rendered, so a
failure leaves neither (nor any folder it created). SVG text stays text (``svg.fonttype:
none``) and every plotted series carries an ``id`` (``profile-iql``, ``tau-iqm``, ...), so
the SVG can be searched and styled; the SVG has no timestamp, so the same seed gives the same
bytes.

Figures: performance profiles (:func:`plot_profiles`), Kendall's τ against the subset size
(:func:`plot_subset_tau`), the chance that two random subsets pick different winners
(:func:`plot_winner_disagreement`), hyperparameter-sensitivity bars
(:func:`plot_sensitivity_bars`).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import InvalidOutputPath, UnknownAlgorithm

__all__ = ["FIGURE_SUFFIXES", "figure_paths", "save_figure", "plot_profiles", "plot_subset_tau",
           "plot_winner_disagreement", "plot_sensitivity_bars"]

#: What a figure path may end with; each writes the same PNG + SVG pair.
FIGURE_SUFFIXES = ("", ".png", ".svg")
_FORMS = ("OUT", "OUT.png", "OUT.svg (each writes OUT.png and OUT.svg)")
_RC = {"svg.fonttype": "none", "svg.hashsalt": "jumpstart-zoo"}


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure_paths(out: str | Path) -> tuple[Path, Path]:
    """``(OUT.png, OUT.svg)`` for ``OUT``, ``OUT.png`` or ``OUT.svg``, checked before any work.

    Raises:
        InvalidOutputPath: an unknown suffix, no file name, a target that is a folder, a
            parent that is a file, or a folder that cannot be written.
    """
    text = str(out)
    if not text.strip() or text.endswith(("/", os.sep)) or Path(text).name in ("", ".", ".."):
        raise InvalidOutputPath(out, "not a file name", _FORMS)
    if any(ord(c) < 0x20 or ord(c) == 0x7F for c in text):
        raise InvalidOutputPath(out, "control characters in the path", _FORMS)
    path = Path(text).expanduser()
    suffix = path.suffix.lower()
    if suffix not in FIGURE_SUFFIXES:
        raise InvalidOutputPath(out, f"unknown suffix {path.suffix!r}", _FORMS)
    stem = path.with_suffix("") if suffix else path
    pair = (stem.with_name(stem.name + ".png"), stem.with_name(stem.name + ".svg"))
    for p in pair:
        if p.is_dir():
            raise InvalidOutputPath(out, f"{p} is a folder", _FORMS)
    parent = stem.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InvalidOutputPath(out, f"{parent} is not a folder", _FORMS)
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InvalidOutputPath(out, f"folder {parent} is not writable", _FORMS)
    return pair


def save_figure(fig: Any, out: str | Path, *, dpi: int = 120) -> tuple[Path, Path]:
    """Write ``fig`` as the PNG + SVG pair of ``out`` (see :func:`figure_paths`); close it.

    Returns:
        ``(png, svg)`` paths.

    Raises:
        InvalidOutputPath: the path is not usable, or writing failed (nothing is left behind).
    """
    plt = pyplot()
    try:
        png, svg = figure_paths(out)
        if fig.get_layout_engine() is None:
            fig.tight_layout()
        created: list[Path] = []
        for d in reversed([png.parent, *png.parent.parents]):
            if not d.exists():
                created.append(d)
        temps: list[Path] = []
        try:
            png.parent.mkdir(parents=True, exist_ok=True)
            for path, fmt in ((png, "png"), (svg, "svg")):
                fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
                temps.append(Path(tmp))
                os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 -> what open() would give
                with os.fdopen(fd, "wb") as fh, plt.rc_context(_RC):
                    fig.savefig(fh, format=fmt, dpi=dpi,
                                metadata={"Date": None} if fmt == "svg" else None)
            os.replace(temps[0], png)
            try:
                os.replace(temps[1], svg)
            except OSError:
                png.unlink(missing_ok=True)
                raise
        except BaseException as exc:
            for t in temps:
                t.unlink(missing_ok=True)
            for d in reversed(created):
                try:
                    d.rmdir()
                except OSError:
                    pass
            if isinstance(exc, OSError):
                raise InvalidOutputPath(out, exc.strerror or str(exc), _FORMS) from None
            raise
        return png, svg
    finally:
        plt.close(fig)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _colors(n: int) -> list:
    plt = pyplot()
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(n)]


def plot_profiles(result: dict[str, Any], out: str | Path) -> tuple[Path, Path]:
    """Performance profiles: fraction of datasets with normalized score > τ, per algorithm.

    Args:
        result: :func:`~jumpstart_zoo.analysis.leaderboard.performance_profiles` output (``T``
            thresholds; per algorithm ``T`` fractions and their bootstrap band).
        out: the figure path (see :func:`figure_paths`).

    Returns:
        ``(png, svg)``. Series ids: ``profile-<algorithm>`` (line), ``band-<algorithm>`` (band).
    """
    plt = pyplot()
    taus = np.asarray(result["taus"], dtype=float)
    algos = result["algorithms"]
    # legend order: the best profile (largest area under it) first
    order = sorted(algos, key=lambda a: -float(np.trapezoid(algos[a]["profile"], taus)))
    fig, ax = plt.subplots(figsize=(7.5, 4.6), layout="constrained")
    for algo, color in zip(order, _colors(len(order)), strict=True):
        a = algos[algo]
        band = ax.fill_between(taus, a["low"], a["high"], color=color, alpha=0.18, linewidth=0)
        band.set_gid(f"band-{algo}")
        (line,) = ax.plot(taus, a["profile"], color=color, linewidth=1.8,
                          label=f"{algo} ({a['n_datasets']})")
        line.set_gid(f"profile-{algo}")
    if taus[0] <= 1.0 <= taus[-1]:
        ax.axvline(1.0, color="0.4", linestyle=":", linewidth=1)  # the expert's score
    ax.set_xlim(taus[0], taus[-1])
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("normalized score τ")
    ax.set_ylabel("fraction of datasets with score > τ")
    pct = round(100 * result.get("confidence", 0.95))
    ax.set_title(f"Performance profiles ({pct}% bootstrap bands, {result.get('reps', '?')} "
                 "replicates)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, title="algorithm (datasets)", title_fontsize=8, loc="upper right")
    return save_figure(fig, out)


def plot_subset_tau(result: dict[str, Any], out: str | Path) -> tuple[Path, Path]:
    """Kendall's τ of subset rankings to the full suite against the subset size ``n``.

    Args:
        result: :func:`~jumpstart_zoo.analysis.subsets.subset_sensitivity` output: per size the
            mean τ and the 2.5–97.5% quantiles over the random subsets, for IQM and optimality gap.
        out: the figure path (see :func:`figure_paths`).

    Returns:
        ``(png, svg)``. Series ids: ``tau-iqm``, ``tau-og`` (mean), ``tau-iqm-band``,
        ``tau-og-band`` (95% of subsets).
    """
    plt = pyplot()
    sizes = result["sizes"]
    n = [s["n"] for s in sizes]
    fig, ax = plt.subplots(figsize=(6.5, 4.2), layout="constrained")
    for key, label, color in (("iqm", "IQM", "tab:blue"), ("og", "optimality gap", "tab:orange")):
        band = ax.fill_between(n, [s[f"tau_{key}_low"] for s in sizes],
                               [s[f"tau_{key}_high"] for s in sizes], color=color, alpha=0.2,
                               linewidth=0, label=f"{label}: 95% of subsets")
        band.set_gid(f"tau-{key}-band")
        (line,) = ax.plot(n, [s[f"mean_tau_{key}"] for s in sizes], marker="o", color=color,
                          label=f"{label}: mean τ")
        line.set_gid(f"tau-{key}")
    ax.set_xticks(n, [str(v) for v in n])
    ax.set_ylim(min(-0.05, ax.get_ylim()[0]), 1.02)
    ax.set_xlabel("datasets in the subset (n)")
    ax.set_ylabel("Kendall's τ to the full-suite ranking")
    ax.set_title(f"Ranking agreement of random subsets ({result['n_datasets']} datasets, "
                 f"{result['samples']} subsets per n)", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return save_figure(fig, out)


def plot_winner_disagreement(rows: list[dict[str, Any]], out: str | Path, *,
                             n_datasets: int | None = None,
                             samples: int | None = None) -> tuple[Path, Path]:
    """The chance that two random subsets of size ``n`` pick different winners, against ``n``.

    Args:
        rows: :func:`~jumpstart_zoo.analysis.subsets.winner_disagreement` output (per size a
            probability in [0, 1] and its bootstrap band, for IQM and optimality gap).
        out: the figure path (see :func:`figure_paths`).
        n_datasets: datasets in the full suite (for the title).
        samples: subsets drawn per size (for the title).

    Returns:
        ``(png, svg)``. Series ids: ``winners-iqm``, ``winners-og``, ``winners-iqm-band``,
        ``winners-og-band``.
    """
    plt = pyplot()
    n = [r["n"] for r in rows]
    fig, ax = plt.subplots(figsize=(6.5, 4.2), layout="constrained")
    for key, label, color in (("iqm", "IQM winner", "tab:red"),
                              ("og", "optimality-gap winner", "tab:purple")):
        band = ax.fill_between(n, [r[f"p_{key}_low"] for r in rows],
                               [r[f"p_{key}_high"] for r in rows], color=color, alpha=0.2,
                               linewidth=0)
        band.set_gid(f"winners-{key}-band")
        (line,) = ax.plot(n, [r[f"p_{key}"] for r in rows], marker="o", color=color, label=label)
        line.set_gid(f"winners-{key}")
    ax.set_xticks(n, [str(v) for v in n])
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("datasets in each subset (n)")
    ax.set_ylabel("P(two random subsets pick different winners)")
    about = ", ".join(x for x in (f"{n_datasets} datasets" if n_datasets else "",
                                  f"{samples} subsets per n" if samples else "") if x)
    ax.set_title("Conflicting winners" + (f" ({about})" if about else ""), fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    return save_figure(fig, out)


def plot_sensitivity_bars(result: dict[str, Any], out: str | Path, *,
                          algorithms: list[str] | None = None) -> tuple[Path, Path]:
    """Per algorithm, the median share ``|ρ_h| / Σ|ρ_j|`` of each hyperparameter, as bars.

    Whiskers span the 25–75% quantiles of the share over the algorithm's sweeps (datasets).

    Args:
        result: :func:`~jumpstart_zoo.analysis.sensitivity.hyperparameter_sensitivity` output.
        out: the figure path (see :func:`figure_paths`).
        algorithms: the panels to draw (default: every analysed algorithm).

    Returns:
        ``(png, svg)``. One bar per (algorithm, parameter), id ``bar-<algorithm>-<param>``.

    Raises:
        UnknownAlgorithm: an algorithm with no analysed sweep (the message lists those with one).
    """
    from .scores import ScoresError

    summary = result["summary"]
    if not summary:
        raise ScoresError("no sweep was analysed (too few scored trials?): nothing to draw")
    algos = list(algorithms) if algorithms else sorted(summary)
    for a in algos:
        if a not in summary:
            raise UnknownAlgorithm(a, sorted(summary), reason="no analysed sweeps for algorithm",
                                   list_all=True)
    per = pd.DataFrame(result["per_dataset"])
    plt = pyplot()
    cols = min(3, len(algos))
    rows = -(-len(algos) // cols)
    tallest = max(len(summary[a]) for a in algos)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 0.9 + (0.32 * tallest + 0.9) * rows),
                             squeeze=False, layout="constrained")
    for ax in axes.flat[len(algos):]:
        ax.set_visible(False)
    for ax, algo in zip(axes.flat, algos, strict=False):
        params = [r["param"] for r in summary[algo]][::-1]  # most important on top
        med = [r["median_share"] for r in summary[algo]][::-1]
        mine = per[per["algorithm"] == algo]
        q = mine.groupby("param")["share"].quantile([0.25, 0.75]).unstack()
        err = np.array([[m - q.loc[p, 0.25], q.loc[p, 0.75] - m] for p, m in zip(params, med,
                                                                                   strict=True)])
        bars = ax.barh(params, med, xerr=err.T.clip(min=0), color="tab:green", alpha=0.8,
                       error_kw={"elinewidth": 1, "capsize": 2, "ecolor": "0.3"})
        for bar, p in zip(bars, params, strict=True):
            bar.set_gid(f"bar-{algo}-{p}")
        n_ds = int(mine["dataset"].nunique())
        share = result["top_k_share"].get(algo)
        top = f", top-{result['top_k']} {share:.0%}" if share is not None else ""
        ax.set_title(f"{algo} ({n_ds} sweeps{top})", fontsize=9)
        ax.set_xlim(0, 1)
        ax.tick_params(labelsize=8)
        ax.grid(axis="x", alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("median share of |Spearman ρ|", fontsize=8)
    fig.suptitle("Hyperparameter sensitivity (whiskers: 25–75% of sweeps)", fontsize=10)
    return save_figure(fig, out)

"""The SVG figures the site serves as images: drawn on the server with matplotlib, no script.

Each function takes data already validated and read from the zoo and returns the bytes of one
standalone SVG document. Figures are built with matplotlib's object API
(:class:`matplotlib.figure.Figure`), so no pyplot global state is touched and requests may draw
in parallel; the leaderboard of a subset reuses the analysis library's
:func:`~jumpstart_zoo.analysis.plots.plot_leaderboard` (pyplot, under the site's plot lock).

Every data mark is one matplotlib line of markers whose SVG group carries a known ``id``
(:data:`TRIALS_GID` + algorithm, :data:`EPISODES_GID`), one ``<use>`` element per marker, so a
test (or a reader of the file) can count the trials or episodes drawn.
"""

from __future__ import annotations

import io
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

__all__ = ["TRIALS_GID", "EPISODES_GID", "trial_scores_svg", "episode_returns_svg",
           "leaderboard_svg"]

#: SVG ``id`` prefix of an algorithm's trial markers on a dataset's distribution plot.
TRIALS_GID = "trials-"
#: SVG ``id`` of the per-episode return markers of one evaluation.
EPISODES_GID = "episodes"
_MAX_ROWS = 40  # algorithms on one distribution plot (the study has 10)


def _svg(fig: Figure) -> bytes:
    """The figure as an SVG document (no creation date, so equal data gives equal bytes)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="svg", metadata={"Date": None})
    return buf.getvalue()


def trial_scores_svg(scores: Mapping[str, Sequence[float]], dataset: str) -> bytes:
    """Each algorithm's trial-score distribution on one dataset: a box and one marker per trial.

    Args:
        scores: ``{algorithm: normalized scores of its evaluated sweep trials}`` (unitless,
            0 = random, 1 = expert); each list non-empty, every value finite. Drawn in the
            mapping's order from the top (the dataset page's ranking order).
        dataset: the dataset's short name (the title).

    Returns:
        An SVG document; algorithm ``a``'s markers are the ``<use>`` elements of the group
        ``id="trials-a"``, one per trial. Markers are jittered vertically by a fixed seed.

    Raises:
        ValueError: no algorithm, an empty or non-finite list, or more than 40 algorithms.
    """
    names = list(scores)
    if not names or len(names) > _MAX_ROWS:
        raise ValueError(f"expected 1..{_MAX_ROWS} algorithms, got {len(names)}")
    data = [np.asarray(scores[a], dtype=float) for a in names]
    for a, x in zip(names, data, strict=True):
        if x.size == 0 or not np.all(np.isfinite(x)):
            raise ValueError(f"trial scores of {a!r} are empty or not finite")
    fig = Figure(figsize=(7.5, 1.3 + 0.55 * len(names)), layout="constrained")
    ax = fig.add_subplot()
    ax.boxplot(data, orientation="horizontal", positions=list(range(len(names))), widths=0.55,
               showfliers=False, medianprops={"color": "tab:orange"})
    rng = np.random.default_rng(0)
    for i, (a, x) in enumerate(zip(names, data, strict=True)):
        y = i + rng.uniform(-0.18, 0.18, size=x.size)
        (line,) = ax.plot(x, y, "o", color="tab:blue", alpha=0.6, markersize=4, linestyle="none")
        line.set_gid(f"{TRIALS_GID}{a}")
    ax.set_yticks(list(range(len(names))), [f"{a} ({x.size})" for a, x in zip(names, data, strict=True)])
    ax.invert_yaxis()  # the first algorithm on top, as in the page's table
    ax.set_xlabel("normalized score of a trial (0 = random, 1 = expert)")
    ax.set_title(f"{dataset}: trial scores per algorithm", fontsize=10)
    ax.grid(axis="x", alpha=0.3)
    return _svg(fig)


def episode_returns_svg(returns: Sequence[float], seeds: Sequence[int], title: str) -> bytes:
    """The per-episode returns of one evaluation, in episode order, with their mean ± std.

    Args:
        returns: ``(n_episodes,)`` undiscounted episode returns (the environment's reward units).
        seeds: ``(n_episodes,)`` the reset seed of each episode (shown on the x axis when few).
        title: the figure's title (policy id and protocol id).

    Returns:
        An SVG document; the markers are the ``<use>`` elements of the group ``id="episodes"``,
        one per episode.

    Raises:
        ValueError: no episode, lengths that differ, or a non-finite return.
    """
    y = np.asarray(returns, dtype=float)
    if y.size == 0 or len(seeds) != y.size or not np.all(np.isfinite(y)):
        raise ValueError("expected as many finite returns as seeds, at least one")
    x = np.arange(y.size)
    fig = Figure(figsize=(7.5, 3.2), layout="constrained")
    ax = fig.add_subplot()
    mean, std = float(y.mean()), float(y.std())
    ax.axhspan(mean - std, mean + std, color="tab:blue", alpha=0.12, label="mean ± std")
    ax.axhline(mean, color="tab:blue", linewidth=1)
    (line,) = ax.plot(x, y, "o", color="tab:blue", markersize=4, linestyle="none",
                      label="one episode")
    line.set_gid(EPISODES_GID)
    if y.size <= 20:
        ax.set_xticks(list(x), [str(int(s)) for s in seeds])
        ax.set_xlabel("episode (reset seed)")
    else:
        ax.set_xlabel("episode (in seed order)")
    ax.set_ylabel("episode return")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8, loc="best")
    ax.grid(alpha=0.3)
    return _svg(fig)


def leaderboard_svg(board: pd.DataFrame) -> bytes:
    """A leaderboard (IQM and optimality gap with 95% CIs) drawn by the analysis library.

    Args:
        board: rows of :func:`~jumpstart_zoo.analysis.leaderboard.leaderboard` (non-empty).

    Returns:
        The SVG written by :func:`~jumpstart_zoo.analysis.plots.plot_leaderboard`.
    """
    from jumpstart_zoo.analysis.plots import plot_leaderboard

    from .summary import _PLOT_LOCK

    if board.empty:
        raise ValueError("an empty leaderboard has nothing to draw")
    with _PLOT_LOCK, tempfile.TemporaryDirectory(prefix="jumpstart-site-") as tmp:
        _, svg = plot_leaderboard(board, Path(tmp) / "leaderboard.svg")  # (PNG, SVG) written
        return svg.read_bytes()

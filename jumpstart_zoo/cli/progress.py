"""Progress of long analysis commands, on stderr (stdout stays the command's JSON or table).

On a terminal: a transient rich bar (description, bar, done/total, elapsed), as the other
long commands (``import-jumpstart``, ``sweep``, ``demo``) show theirs. Elsewhere (a pipe, a
log file, CI): a ``started`` line, then a plain line for each further tenth of the work (at
most one a second) and one at the end, e.g. ``recommend --evaluate: 6/15 (40%), 12 s``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.console import Console

__all__ = ["Reporter", "progress"]

#: ``(done, total)`` of the work so far.
Reporter = Callable[[int, int], None]


@contextmanager
def progress(description: str, *, console: Console | None = None,
             min_interval: float = 1.0) -> Iterator[Reporter]:
    """A ``(done, total)`` callback that shows progress on ``console`` (default: stderr).

    Off a terminal, a line is printed at most every ``min_interval`` seconds, for each new
    tenth of the work, and once when it completes.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    if console is None:
        from .app import err_console as console
    if console.is_terminal:
        with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), console=console, transient=True) as bar:
            task = bar.add_task(description, total=None)
            yield lambda done, total: bar.update(task, completed=done, total=total)
        return
    start = time.monotonic()
    last = {"tenth": -1, "at": start}
    console.print(f"{description}: started", markup=False, highlight=False, soft_wrap=True)

    def report(done: int, total: int) -> None:
        tenth = min(10, 10 * done // total) if total > 0 else 10
        now = time.monotonic()
        if last["tenth"] >= 10 or tenth <= last["tenth"]:
            return
        if tenth < 10 and now - last["at"] < min_interval:
            return
        last["tenth"], last["at"] = tenth, now
        pct = min(100, 100 * done // total) if total > 0 else 100
        console.print(f"{description}: {done}/{total} ({pct}%), {now - start:.0f} s",
                      markup=False, highlight=False, soft_wrap=True)

    yield report

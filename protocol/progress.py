"""How long work still takes, estimated and said one way by every role and command.

The learner's update (``learner/update_progress.py``), the launcher's status line and the
commands' progress bars (:func:`progress_bar`) all estimate what is left from what is
done so far at the pace so far, and write it as ``about 4 min left``. The bars (rich)
show only to a person at a terminal (:func:`bars_wanted`).
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")


def time_left(elapsed_s: float, done: float, total: float) -> float | None:
    """Seconds left at the pace so far (``elapsed_s`` for ``done`` of ``total``); None before any is done."""
    if done <= 0 or total <= 0:
        return None
    return max(elapsed_s / done * max(total - done, 0.0), 0.0)


def duration(seconds: float) -> str:
    """'40 s', '4 min', '1 h 5 min': rounded as an estimate deserves."""
    seconds = max(float(seconds), 0.0)
    if seconds < 10:
        return f"{seconds:.0f} s"
    if seconds < 90:
        return f"{5 * round(seconds / 5):.0f} s"
    minutes = round(seconds / 60)
    if minutes < 90:
        return f"{minutes} min"
    return f"{minutes // 60} h {minutes % 60} min"


def about_left(seconds: float | None) -> str:
    """'about 4 min left', or 'time left not known yet' before anything is done."""
    return "time left not known yet" if seconds is None else f"about {duration(seconds)} left"


# --- progress bars of the commands that take minutes -----------------------------------------
def bars_wanted(json_output: bool = False, streams: tuple[Any, ...] | None = None) -> bool:
    """Bars only for a person at a terminal: never with ``--json``, nor when stdout or stderr
    is a pipe or a file (a log, a test, another program reading the output)."""
    if json_output:
        return False
    for stream in streams if streams is not None else (sys.stdout, sys.stderr):
        try:
            if not stream.isatty():
                return False
        except (AttributeError, ValueError):  # closed, or no file behind it
            return False
    return True


class Bar:
    """One command's progress: ``advance()`` / ``update(done, total)``; does nothing when off."""

    def __init__(self, progress: Any = None, task: Any = None) -> None:
        self._progress, self._task = progress, task

    @property
    def on(self) -> bool:
        return self._progress is not None

    def advance(self, n: float = 1) -> None:
        if self._progress is not None:
            self._progress.advance(self._task, n)

    def update(self, done: float | None = None, total: float | None = None, note: str | None = None) -> None:
        if self._progress is not None:
            self._progress.update(self._task, completed=done, total=total,
                                  **({} if note is None else {"note": note}))


@contextlib.contextmanager
def progress_bar(description: str, total: float | None, enabled: bool, console: Any = None) -> Iterator[Bar]:
    """A rich bar on stderr (``description``, done/total, elapsed, 'about 4 min left' at the pace
    so far) while inside; what the command prints meanwhile shows above it. Off: a Bar that does
    nothing, and the command's output is what it was. ``console``: rich's, stderr's by default."""
    if not enabled:
        yield Bar()
        return
    from rich import progress as rp
    from rich.console import Console
    from rich.text import Text

    class LeftColumn(rp.ProgressColumn):
        def render(self, task: Any) -> Text:
            if task.finished:
                return Text("done")
            left = time_left(task.elapsed or 0.0, task.completed, task.total or 0.0)
            return Text(about_left(left) if left is not None else "")

    progress = rp.Progress(rp.TextColumn("{task.description}"), rp.BarColumn(), rp.MofNCompleteColumn(),
                           rp.TimeElapsedColumn(), LeftColumn(), rp.TextColumn("{task.fields[note]}"),
                           console=console or Console(stderr=True), redirect_stdout=True, redirect_stderr=False)
    with progress:
        yield Bar(progress, progress.add_task(description, total=total, note=""))


def track(items: Iterable[T], description: str, total: int, enabled: bool) -> Iterator[T]:
    """``items`` with a bar that moves on as each is done (when the loop asks for the next)."""
    with progress_bar(description, total, enabled) as bar:
        for item in items:
            yield item
            bar.advance()

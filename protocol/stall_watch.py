"""A role's main loop that stops coming round is reported, with where it stands.

Each role's loop calls :meth:`StallWatch.came_round` once a turn. A side thread of the
:class:`~protocol.role.RoleHarness` asks :meth:`StallWatch.check` every second; once the
loop has been quiet for ``run.stall_warn_s`` it logs a warning with the loop thread's
Python stack (a put held by Zenoh, a backend that never returns: the line it waits on),
and the harness publishes the role's stats with the status ``stalled N s in ...``, so a
live view and a stats probe see it too. The warning comes again every ``stall_warn_s``
while the stall lasts, and an info line says when the loop moves again.

A wait the role means (an actor paused for the learner, a learner's minutes-long update)
comes round too: those loops call :meth:`came_round` while they wait. Work that is only
slow (a detector's batch on a CPU) raises the limit to three times the longest turn seen
(:meth:`expect`), so a backend that never returns is still told from one that is slow.

``SIGUSR1`` dumps every thread's stack of any role to its log at any time
(:func:`faulthandler.register`), even while the loop holds the interpreter in C code.
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class Stall:
    quiet_s: float
    where: str  # the innermost frame: "file.py:123 in function"
    stack: str  # the whole stack of the loop's thread, outermost first

    def status(self, loop: str) -> str:
        """The role's Stats status while it lasts: 'stalled 31 s in <loop>: <where>' (read back by
        :func:`stalled_where`)."""
        return f"{STALLED} {self.quiet_s:.0f} s in {loop}: {self.where}"


STALLED = "stalled"


def stalled_where(status: str) -> str:
    """The ``where`` of a :meth:`Stall.status` ('file.py:12 in f, in ...'), or '' for any other status."""
    return status.split(": ", 1)[1] if status.startswith(STALLED) and ": " in status else ""


class StallWatch:
    """When one loop (on ``thread``) last came round, and whether that is too long ago."""

    def __init__(self, loop: str, after_s: float, thread: threading.Thread | None = None,
                 clock: Callable[[], float] = time.monotonic, log: logging.Logger | None = None) -> None:
        self.loop, self.after_s, self.clock = loop, after_s, clock
        self.thread = thread or threading.current_thread()
        self.log = log or logging.getLogger("gcrl")
        self.stalls = 0  # stalls seen so far (each counted once, however long)
        self._last = clock()
        self._reported_at: float | None = None  # quiet_s of the last warning in the current stall
        self._stalled_from = 0.0  # when the loop last came round before the current stall

    def came_round(self) -> None:
        self._last = self.clock()

    @property
    def held(self) -> bool:
        """Quiet for its limit now (``check`` also reports it; this only looks)."""
        return bool(self.after_s) and self.clock() - self._last >= self.after_s

    def expect(self, turn_s: float) -> None:
        """A turn took ``turn_s`` doing its work (a detector's batch on a CPU): from now on warn
        only past three times that, if that is longer than ``after_s``."""
        if self.after_s:
            self.after_s = max(self.after_s, 3 * turn_s)

    def check(self) -> Stall | None:
        """The current stall (warned of now, or again every ``after_s``), or None when the loop moves."""
        last = self._last
        quiet = self.clock() - last
        if self._reported_at is not None and last != self._stalled_from:  # it came round since
            self.log.info("%s moves again, after %.0f s", self.loop, last - self._stalled_from)
            self._reported_at = None
        if not self.after_s or quiet < self.after_s:
            return None
        stall = Stall(quiet, *self._where())
        if self._reported_at is None:
            self.stalls += 1
            self._stalled_from = last
        if self._reported_at is None or quiet - self._reported_at >= self.after_s:
            self._reported_at = quiet
            self.log.warning("%s has not come round for %.0f s; it is in %s:\n%s", self.loop, quiet,
                             stall.where, stall.stack)
        return stall

    def _where(self) -> tuple[str, str]:
        frame = sys._current_frames().get(self.thread.ident or -1)
        if frame is None:
            return "a thread that has ended", ""
        frames = traceback.extract_stack(frame)
        return where_in([(f.filename, f.lineno or 0, f.name) for f in reversed(frames)]), "".join(frames.format())


PROJECT_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def where_in(frames: list[tuple[str, int, str]]) -> str:
    """'exchange.py:180 in wait, in threading.py:331 in wait' of a stack given innermost first:
    the innermost frame of this project's code (the call a reader can look up), then the
    library frame it waits in, when that is another."""
    if not frames:
        return "an empty stack"

    def said(frame: tuple[str, int, str]) -> str:
        return f"{os.path.basename(frame[0])}:{frame[1]} in {frame[2]}"

    ours = next((f for f in frames if f[0].startswith(PROJECT_ROOT + os.sep) and "site-packages" not in f[0]), None)
    if ours is None or ours == frames[0]:
        return said(frames[0])
    return f"{said(ours)}, in {said(frames[0])}"

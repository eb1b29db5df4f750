"""The launcher's watch on processes that live but make no progress.

A role process can be alive (its pid runs, its liveliness token is present) and still do
nothing: its loop held in a call that does not return. Two signs show it to the launcher:

* **the role says so**: its own stall watch (``protocol/stall_watch.py``) publishes the
  status ``stalled N s in <loop>: <file:line in function>`` once its loop has not come round
  for ``run.stall_warn_s``;
* **the role says nothing**: no Stats for ``silent_after_s`` while its token is present (its
  stall watch cannot publish either: the whole process is held). The launcher then sends
  SIGUSR1, which makes the role write every thread's stack to its log
  (``faulthandler``), and reads from there the call the main thread is in.

Either way the launcher says once, by name, what the process is blocked in, and shows it
in the status line. Past ``restart_after_s`` of the same stall it kills the process, and the
launcher's crash handling restarts it (within ``actors.restart_limit``), as for a crash. A
wait a role means (an actor paused behind the learner, a learner's minutes-long update)
comes round or keeps publishing, so it is never taken for a stall.
"""

from __future__ import annotations

import os
import re
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from protocol.stall_watch import stalled_where, where_in

FAULTHANDLER_THREAD = re.compile(r"^(?:Current thread|Thread) 0x[0-9a-f]+ \(most recent call first\):$")
FAULTHANDLER_FRAME = re.compile(r'^\s+File "(?P<file>[^"]+)", line (?P<line>\d+) in (?P<name>\S+)')


@dataclass
class Held:
    since: float  # when the launcher first saw this stall
    where: str
    said: bool = False
    dumped_at_size: int = -1  # the log's size when SIGUSR1 went (the dump comes after it)
    silent: bool = False  # no Stats at all (else the role's own stall report says where)


def blocked_call(log_text: str) -> str:
    """Where the last thread of the last faulthandler dump in ``log_text`` is held
    (``protocol.stall_watch.where_in``), or '' when there is no dump. faulthandler lists the
    main thread last."""
    blocks: list[list[tuple[str, int, str]]] = []
    for line in log_text.splitlines():
        if FAULTHANDLER_THREAD.match(line):
            blocks.append([])
        elif blocks and (frame := FAULTHANDLER_FRAME.match(line)):
            blocks[-1].append((frame["file"], int(frame["line"]), frame["name"]))
    for frames in reversed(blocks):
        if frames:
            return where_in(frames)
    return ""


class StallWatchdog:
    def __init__(self, restart_after_s: float, silent_after_s: float, say: Callable[[str], None],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.restart_after_s, self.silent_after_s = restart_after_s, silent_after_s
        self.say, self.clock = say, clock
        self.held: dict[str, Held] = {}
        self.restarted = 0
        self.killed: set[int] = set()  # pids killed here: going, whatever their last stats say

    def check(self, processes: list[Any], monitor: Any) -> None:
        """One look at every process (the launcher's loop calls it a few times a second)."""
        now = self.clock()
        for proc in processes:
            key = (proc.role, proc.name)
            with monitor.lock:
                stats = monitor.stats.get(key)
                heard_at = monitor.received_at.get(key)
                token = monitor.alive.get(key)
            if (not proc.alive or token is not True or heard_at is None or heard_at < proc.started
                    or proc.process.pid in self.killed):
                self.held.pop(proc.name, None)  # not up yet, gone, or its token went: _kill_hung's case
                continue
            where = stalled_where(stats.status) if stats is not None else ""
            silent = now - heard_at > self.silent_after_s
            if not where and not silent:
                if proc.name in self.held:
                    self.say(f"{proc.name} moves again")
                self.held.pop(proc.name, None)
                continue
            held = self.held.setdefault(proc.name, Held(since=now, where=where))
            held.silent = silent and not where
            if where:
                held.where = where
            elif held.dumped_at_size < 0:
                held.dumped_at_size = self._ask_for_stacks(proc)
            elif not held.where:
                held.where = blocked_call(self._log_since(proc, held.dumped_at_size))
            if held.where and not held.said:
                held.said = True
                why = (f"has published nothing for {now - heard_at:.0f} s" if silent
                       else f"says its loop has not come round ({stats.status.split(':', 1)[0]})")
                limit = (f"it is restarted if still held after {self.restart_after_s:.0f} s "
                         "(run.restart_stalled_after_s)" if self.restart_after_s else
                         "run.restart_stalled_after_s = 0: it is left running")
                self.say(f"{proc.name} (pid {proc.process.pid}) is alive but {why}: blocked in {held.where}; "
                         f"its stacks are in its log (kill -USR1 {proc.process.pid} writes them again); {limit}")
            if self.restart_after_s and now - held.since >= self.restart_after_s:
                self.say(f"{proc.name} (pid {proc.process.pid}) still blocked in {held.where or 'an unknown call'} "
                         f"after {now - held.since:.0f} s: killing it to restart")
                self.held.pop(proc.name, None)
                self.restarted += 1
                self.killed.add(proc.process.pid)
                proc.process.kill()
                proc.process.join(5.0)

    def describe(self) -> str:
        """'  SILENT actor0 (41 s, blocked in exchange.py:176 in wait)' for the status line, for
        each process held without a word (a role's own stall report is shown as it says it), or ''."""
        now = self.clock()
        return "".join(f"  SILENT {name} ({now - held.since:.0f} s, blocked in {held.where or '?'})"
                       for name, held in self.held.items() if held.said and held.silent)

    @staticmethod
    def _ask_for_stacks(proc: Any) -> int:
        try:
            size = os.path.getsize(proc.log_path)
        except OSError:
            size = 0
        try:
            os.kill(proc.process.pid, signal.SIGUSR1)
        except ProcessLookupError:
            pass
        return size

    @staticmethod
    def _log_since(proc: Any, offset: int) -> str:
        try:
            with open(proc.log_path, errors="replace") as f:
                f.seek(offset)
                return f.read()
        except OSError:
            return ""

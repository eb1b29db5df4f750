"""Every role's Stats of one run, as they arrive over Zenoh: what a watcher of the run reads.

The live view, the benchmarks and the tests all watch a run the same way: subscribe to
``keys.stats(run, "*", "*")``, decode each sample with :class:`protocol.messages.Stats`, and
keep the latest per role and name. A restarted role is a new process with the same name, so
each process (its pid) also keeps its first and latest figures: how far a counter moved in
one incarnation, or summed over all of them, is then a subtraction. Samples that do not
decode are counted, not raised (a fuzzer may send garbage on the key).
"""

from __future__ import annotations

import threading
import time
from typing import Any

from protocol import keys
from protocol.messages import Stats
from protocol.session import subscribe


class StatsWatch:
    """Subscribes to every role's Stats of ``run_id`` on ``session``; callbacks only store.

    ``role`` and ``name`` narrow the subscription ("*" for all); ``keep_history`` also keeps
    every Stats received, in arrival order (for figures over a window of time)."""

    def __init__(self, session: Any, run_id: str, role: str = "*", name: str = "*",
                 keep_history: bool = False) -> None:
        self.lock = threading.Lock()
        self.latest: dict[tuple[str, str], Stats] = {}
        self.received_at: dict[tuple[str, str], float] = {}  # time.monotonic() of the latest
        self.first_of_process: dict[tuple[str, str, int], Stats] = {}
        self.latest_of_process: dict[tuple[str, str, int], Stats] = {}
        self.history: list[Stats] | None = [] if keep_history else None
        self.undecodable = 0
        self._sub = subscribe(session, keys.stats(run_id, role, name), self._on_stats)

    def _on_stats(self, sample: Any) -> None:
        try:
            stats = Stats.decode(sample.payload.to_bytes())
        except ValueError:
            with self.lock:
                self.undecodable += 1
            return
        role_name, process = (stats.role, stats.name), (stats.role, stats.name, stats.pid)
        with self.lock:
            self.latest[role_name] = stats
            self.received_at[role_name] = time.monotonic()
            self.first_of_process.setdefault(process, stats)
            self.latest_of_process[process] = stats
            if self.history is not None:
                self.history.append(stats)

    def latest_stats(self, role: str, name: str) -> Stats | None:
        with self.lock:
            return self.latest.get((role, name))

    def figures(self, role: str, name: str) -> dict[str, float]:
        """The latest figures of ``role``/``name`` (a copy; empty before its first Stats)."""
        stats = self.latest_stats(role, name)
        return dict(stats.figures) if stats else {}

    def figure(self, role: str, name: str, key: str, default: float = 0.0, pid: int | None = None) -> float:
        """One figure of the latest Stats of ``role``/``name``, or of its process ``pid``."""
        with self.lock:
            stats = self.latest.get((role, name)) if pid is None else self.latest_of_process.get((role, name, pid))
        return float(stats.figures.get(key, default)) if stats else default

    def names(self, role: str) -> list[str]:
        with self.lock:
            return sorted(n for r, n in self.latest if r == role)

    def silent_for(self, role: str, name: str) -> float | None:
        """Seconds since ``role``/``name`` last reported; None before its first Stats."""
        with self.lock:
            at = self.received_at.get((role, name))
        return None if at is None else time.monotonic() - at

    def _processes(self, role: str, name: str) -> list[tuple[Stats, Stats]]:
        with self.lock:
            return [(self.first_of_process[k], s) for k, s in self.latest_of_process.items()
                    if k[0] == role and k[1] == name]

    def summed(self, role: str, name: str, key: str) -> float:
        """``key``'s latest value summed over every process that has been ``role``/``name``."""
        return sum(latest.figures.get(key, 0.0) for _, latest in self._processes(role, name))

    def progress(self, role: str, name: str, key: str) -> float:
        """How far ``key`` moved, summed over processes, each from its first Stats: the work
        done while watched, even by a counter a restarted role resumes from a checkpoint."""
        return sum(latest.figures.get(key, 0.0) - first.figures.get(key, 0.0)
                   for first, latest in self._processes(role, name))

    def largest(self, role: str, name: str, key: str) -> float:
        return max((latest.figures.get(key, 0.0) for _, latest in self._processes(role, name)), default=0.0)

    def close(self) -> None:
        self._sub.undeclare()

"""Where an actor's CPU goes: its main thread per part of a step, and its other threads.

The main thread's parts are the env's step (physics, render, GT boxes), the policy's
forward, the masks (exchange with the detector service, tracking), sending chunks
(encoding and the Zenoh put) and archiving (what the step costs the main thread; the
writer's own thread counts with the others). The other threads are Zenoh's, the archive
writer's and the software renderer's (llvmpipe rasterises on worker threads: about 0.1 ms
a step at 64 px) together. ``benchmarks/system/system_throughput.py`` prints the split.
"""

from __future__ import annotations

import time
from typing import Any

from protocol.metric_names import Actor as A

PARTS = ("env", "policy", "masks", "send", "archive")


class _Part:
    """One timed stretch of the main thread. A plain class: with ``contextlib.contextmanager``'s
    generator a part cost 4.5 us, now 3.2, of which the two ``thread_time`` calls are 2.3."""

    __slots__ = ("seconds", "name", "start")

    def __init__(self, seconds: dict[str, float], name: str) -> None:
        self.seconds, self.name = seconds, name

    def __enter__(self) -> None:
        self.start = time.thread_time()

    def __exit__(self, *_: Any) -> None:
        self.seconds[self.name] += time.thread_time() - self.start


class CpuBreakdown:
    def __init__(self) -> None:
        self.seconds = dict.fromkeys(PARTS, 0.0)
        self._thread_start = time.thread_time()
        self._process_start = time.process_time()

    def part(self, name: str) -> _Part:
        """``with cpu.part("env"): ...`` adds the main thread's CPU in the block to ``name``."""
        if name not in self.seconds:
            raise KeyError(f"{name!r} is not a part of an actor's step (one of {', '.join(PARTS)})")
        return _Part(self.seconds, name)

    def figures(self) -> dict[str, float]:
        """``cpu/<part>_s`` for each part, ``cpu/main_rest_s`` (the loop's own bookkeeping) and
        ``cpu/other_threads_s``: CPU seconds since the actor started."""
        main = time.thread_time() - self._thread_start
        process = time.process_time() - self._process_start
        figures = {A.cpu(name): seconds for name, seconds in self.seconds.items()}
        figures[A.CPU_MAIN_REST_S] = max(main - sum(self.seconds.values()), 0.0)
        figures[A.CPU_OTHER_THREADS_S] = max(process - main, 0.0)
        return figures

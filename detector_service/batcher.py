"""The batching queue: bounded, FIFO, batches by size or by the oldest request's wait.

One producer (the service's intake thread) ``put``s requests as they arrive; one
consumer (the batch worker) ``take``s batches. A batch is released as soon as it holds
``max_batch`` requests, or when the oldest queued request has waited ``max_wait_s``
(the same two knobs as Triton, Ray Serve, TorchServe). Requests that have waited past
``deadline_s`` are handed back separately, to be refused rather than run. Nothing here
knows about Zenoh, so the policy is tested on its own.

With ``gather`` on, a batch is also released early: as soon as every source that is
expected (each env of each actor sends one request at a time) has a request queued, since
waiting longer can add nobody. That lets ``max_wait_s`` be long enough to gather the
next requests of every client a reply just went to (so two actors share one backend call
instead of taking turns) without costing that wait when everyone is already there. A
source is expected until it has been missing from ``forget_after`` batches in a row, so
a client that stopped costs at most that many waits, and nothing here reads a clock.
Sources are ``(group, member)`` pairs (actor, env): a source is not waited for while its
group has a request that was left behind in the queue when the last batch went (more than
``max_batch`` were queued), since a group may wait for all its answers before any member
asks again (``mask_sync = "block"``). Requests a group sends after a release are gathered
as any others.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Pending:
    item: Any
    arrived_s: float
    source: Hashable = None
    left_behind: bool = False  # still queued when a batch was released without it


@dataclass
class Batch:
    ready: list[Pending] = field(default_factory=list)
    expired: list[Pending] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.ready or self.expired)


class Batcher:
    def __init__(
        self,
        max_batch: int,
        max_wait_s: float,
        capacity: int,
        deadline_s: float = float("inf"),
        clock: Callable[[], float] = time.monotonic,
        gather: bool = False,
        forget_after: int = 2,
    ):
        if max_batch < 1 or capacity < 1:
            raise ValueError(f"max_batch ({max_batch}) and capacity ({capacity}) must be at least 1")
        self.max_batch = max_batch
        self.max_wait_s = max(0.0, max_wait_s)
        self.capacity = capacity
        self.deadline_s = deadline_s
        self.clock = clock
        self.gather = gather
        self.forget_after = max(1, forget_after)
        self._missed: dict[Hashable, int] = {}  # expected source -> batches in a row released without it
        self._queue: deque[Pending] = deque()
        self._cond = threading.Condition()
        self._closed = False

    def __len__(self) -> int:
        with self._cond:
            return len(self._queue)

    def put(self, item: Any, arrived_s: float | None = None, source: Hashable = None) -> bool:
        """Queue ``item`` (from ``source``, for ``gather``); False (nothing queued) when full or closed."""
        with self._cond:
            if self._closed or len(self._queue) >= self.capacity:
                return False
            self._queue.append(Pending(item, self.clock() if arrived_s is None else arrived_s, source))
            if source is not None:
                self._missed[source] = 0
            self._cond.notify()
            return True

    @property
    def expected_sources(self) -> int:
        with self._cond:
            return len(self._missed)

    def close(self) -> list[Pending]:
        """Stop accepting; wake the consumer; return what was still queued."""
        with self._cond:
            self._closed = True
            left = list(self._queue)
            self._queue.clear()
            self._cond.notify_all()
            return left

    @property
    def closed(self) -> bool:
        return self._closed

    def take(self, timeout_s: float | None = None) -> Batch:
        """Wait for a batch (or ``timeout_s``, or close); an empty Batch means none came."""
        give_up = None if timeout_s is None else self.clock() + timeout_s
        with self._cond:
            while not self._closed:
                batch = Batch(expired=self._pop_expired())
                if self._queue:
                    due = self._queue[0].arrived_s + self.max_wait_s
                    if len(self._queue) >= self.max_batch or self.clock() >= due or self._everyone_queued():
                        n = min(self.max_batch, len(self._queue))
                        batch.ready = [self._queue.popleft() for _ in range(n)]
                        self._count_missing(batch.ready)
                        return batch
                    wake = due if give_up is None else min(due, give_up)
                else:
                    wake = give_up
                if batch.expired:
                    return batch
                now = self.clock()
                if give_up is not None and now >= give_up:
                    return batch
                self._cond.wait(None if wake is None else max(0.0, wake - now))
            return Batch()

    def _everyone_queued(self) -> bool:
        if not self.gather:
            return False
        queued = {p.source for p in self._queue}
        blocked_groups = {_group(p.source) for p in self._queue if p.left_behind}
        return all(source in queued or _group(source) in blocked_groups for source in self._missed)

    def _count_missing(self, released: list[Pending]) -> None:
        for pending in self._queue:
            pending.left_behind = True
        present = {p.source for p in released} | {p.source for p in self._queue}
        for source in list(self._missed):
            if source in present:
                continue
            self._missed[source] += 1
            if self._missed[source] >= self.forget_after:
                del self._missed[source]

    def _pop_expired(self) -> list[Pending]:
        now = self.clock()
        expired = []
        # FIFO: the oldest requests sit at the front, so expiry only ever trims the front.
        while self._queue and now - self._queue[0].arrived_s > self.deadline_s:
            expired.append(self._queue.popleft())
        return expired


def _group(source: Hashable) -> Hashable:
    """The group of a ``(group, member)`` source; any other source is a group of its own."""
    return source[0] if isinstance(source, tuple) and source else source

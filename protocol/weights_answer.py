"""Answering ``keys.latest_weights`` queries: the learner's (late actors, restarted links) and
evaluation's (one checkpoint for every shard) share this one answerer.

Zenoh callbacks must not call Zenoh (it can deadlock), so the queries are taken from the
queryables and answered on the answerer's own thread.
"""

from __future__ import annotations

import functools
import queue
import threading
from collections.abc import Callable
from typing import Any

from protocol import keys
from protocol.session import declare_queryable


class LatestWeights:
    """Answers ``keys.latest_weights(run)`` for each of ``run_ids`` with the payload last :meth:`set`.

    ``skip(parameters, version)``, when given, says that an asker already holds ``version``
    (a :func:`keys.newer_weights` ask): it gets no reply, so asking costs a few bytes.
    Nothing is answered for a run before its first :meth:`set`.

    The queryables' callbacks only put each query in an inbox; the answerer's thread blocks on
    it, so it wakes once a query, not a hundred times a second to look.
    """

    def __init__(self, session: Any, run_ids: list[str], *, name: str = "latest-weights",
                 skip: Callable[[Any, int], bool] | None = None) -> None:
        self.skip = skip
        self.lock = threading.Lock()
        self.latest: dict[str, tuple[bytes, int]] = {run: (b"", -1) for run in run_ids}
        self.inbox: queue.SimpleQueue[tuple[str, Any] | None] = queue.SimpleQueue()
        self.queryables = {run: declare_queryable(session, keys.latest_weights(run),
                                                  functools.partial(self._take, run), complete=True)
                           for run in run_ids}
        self.thread = threading.Thread(target=self._answer, name=name, daemon=True)
        self.thread.start()

    def set(self, run_id: str, payload: bytes, version: int) -> None:
        """From now on ``run_id``'s askers get ``payload`` (an encoded PolicyWeights of ``version``)."""
        with self.lock:
            self.latest[run_id] = (payload, version)

    def _take(self, run_id: str, query: Any) -> None:
        self.inbox.put((run_id, query))

    def _answer(self) -> None:
        while (item := self.inbox.get()) is not None:
            run_id, query = item
            with query:  # a query must always be dropped, or its asker waits for the timeout
                with self.lock:
                    payload, version = self.latest[run_id]
                if payload and not (self.skip is not None and self.skip(query.parameters, version)):
                    query.reply(keys.latest_weights(run_id), payload)

    def close(self) -> None:
        for queryable in self.queryables.values():
            queryable.undeclare()
        self.inbox.put(None)
        self.thread.join(timeout=5)
        while True:  # queries taken after the last answer: dropped now, so their askers hear at once
            try:
                item = self.inbox.get_nowait()
            except queue.Empty:
                return
            if item is not None:
                item[1].drop()

"""What a chunk taken in is worth: the one place that decides it.

Every chunk the inbox (``learner/exchange.py``) validated comes through
:meth:`ChunkIntake.take_in`, in arrival order, on the training thread:

- a **duplicate** (an actor resent a chunk this learner, or the one whose checkpoint it
  resumed, already took in) is dropped and counted, and acknowledged as done;
- samples more than ``max_policy_lag`` versions behind the learner are **stale**: left
  out of the batch, counted (``samples_dropped_stale``); a chunk with no fresh sample is
  dropped whole (``chunks_dropped``) though its episodes count, they happened;
- the rest join the batch, with a mask of the samples to train on, until
  ``steps_per_update`` fresh steps are there.

The intake also keeps, per actor, the sequence number up to which every chunk of that
actor process is *done* (trained on, stale or duplicate): the learner acknowledges it
(``ChunkAck.trained_through``), the actor forgets those chunks, and the checkpoint keeps
it, so a restarted learner knows what it already trained on. Chunks of an actor arrive in
its order (the actor addresses them to one learner and resends in order), so "done
through N" is exact: a chunk waiting in the batch holds its actor's mark below it.
"""

from __future__ import annotations

import collections
from typing import Any

import numpy as np

Mark = tuple[str, int]  # (the actor process's sender_id, a sequence number)


class ChunkIntake:
    def __init__(self, max_policy_lag: int, steps_per_update: int, done: dict[int, Mark] | None = None,
                 ledger: Any = None) -> None:
        """``ledger``: a ``protocol.ledger.LedgerWriter`` that keeps each chunk's fate (or None)."""
        self.max_policy_lag, self.steps_per_update = max_policy_lag, steps_per_update
        self.ledger = ledger
        self.done: dict[int, Mark] = dict(done or {})
        self.taken: dict[int, Mark] = dict(self.done)  # done, or waiting in the batch
        self.chunks: list[Any] = []
        self.keep: list[np.ndarray] = []
        self.fresh_steps = 0
        self.late_episodes: list[Any] = []  # of chunks dropped whole as stale
        self.received = collections.Counter[int]()  # taken in, duplicates excluded
        self.resent = collections.Counter[int]()
        self.duplicates = collections.Counter[int]()
        self.used = collections.Counter[int]()
        self.dropped = collections.Counter[int]()
        self.samples_dropped = 0

    def take_in(self, chunks: list[Any], learner_version: int) -> None:
        for chunk in chunks:
            actor = chunk.actor_id
            if self._seen_before(chunk):
                self.duplicates[actor] += 1
                self._record("duplicate", [chunk])
                self._settle(actor)
                continue
            self._record("received", [chunk])
            if chunk.sender_id:
                self.taken[actor] = (chunk.sender_id, chunk.sequence)
            self.received[actor] += 1
            self.resent[actor] += int(chunk.resent)
            fresh = (learner_version - chunk.policy_versions) <= self.max_policy_lag
            self.samples_dropped += int((~fresh).sum())
            if not fresh.any():
                self.dropped[actor] += 1
                self._record("stale", [chunk])
                self.late_episodes.extend(chunk.episodes)
                self._settle(actor)
                continue
            self.chunks.append(chunk)
            self.keep.append(fresh)
            self.fresh_steps += int(fresh.sum())

    @property
    def batch_full(self) -> bool:
        return self.fresh_steps >= self.steps_per_update

    def episodes(self) -> list[Any]:
        """Episodes that ended in the batch's chunks and in the stale chunks dropped since the last."""
        return self.late_episodes + [e for c in self.chunks for e in c.episodes]

    def trained(self, version: int) -> None:
        """The batch went into the update that made ``version``: its chunks are done; gather the next."""
        self.used.update(c.actor_id for c in self.chunks)
        self._record("used", self.chunks, version)
        actors = {c.actor_id for c in self.chunks}
        self.chunks, self.keep, self.fresh_steps, self.late_episodes = [], [], 0, []
        for actor in actors:
            self._settle(actor)

    def _record(self, event: str, chunks: list[Any], version: int | None = None) -> None:
        if self.ledger is not None:
            self.ledger.write(event, chunks, version)

    def waiting(self) -> int:
        return len(self.chunks)

    def _seen_before(self, chunk: Any) -> bool:
        mark = self.taken.get(chunk.actor_id)
        return bool(chunk.sender_id) and mark is not None and mark[0] == chunk.sender_id \
            and chunk.sequence <= mark[1]

    def _settle(self, actor: int) -> None:
        """Everything of ``actor`` taken in is done unless a chunk of it still waits in the batch."""
        if actor in self.taken and not any(c.actor_id == actor for c in self.chunks):
            self.done[actor] = self.taken[actor]


def marks_to_checkpoint(marks: dict[int, Mark]) -> dict[str, dict[str, Any]]:
    return {str(actor): {"sender": sender, "through": int(through)} for actor, (sender, through) in marks.items()}


def marks_from_checkpoint(content: dict[str, Any]) -> dict[int, Mark]:
    """The checkpoint's ``chunks_done`` (absent in checkpoints written before it: nothing known)."""
    return {int(actor): (str(m["sender"]), int(m["through"])) for actor, m in content.get("chunks_done", {}).items()}

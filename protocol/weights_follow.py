"""Following the learner's weights from a role that acts on them: an actor's learner link
(``actors/learner_link.py``) and the inference service.

Three ways in: the ``keys.weights`` subscription, an ask of ``keys.latest_weights`` at start,
and an ask of :func:`keys.newer_weights` (answered only when the learner holds something
newer), which recovers a version the subscription missed. That ask goes out every
``check_every_s``, and sooner when the learner has named a version newer than ours (an
actor hears it in its chunk acks, :meth:`WeightsFollower.learner_has`) whose weights have not
come within ``NAMED_VERSION_GRACE_S``. A restarted learner (a new ``learner_id``) may count
from an older version: its weights replace ours whatever their number, and
``on_new_learner`` hears of it. Zenoh's threads only record what came;
:meth:`WeightsFollower.swap` loads it on the caller's thread, the one that runs the policy.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from protocol import keys
from protocol.messages import PolicyWeights
from protocol.role import should_log
from protocol.session import get as session_get
from protocol.session import subscribe

NAMED_VERSION_GRACE_S = 1.0  # an ack may outrun the weights it names; after this long they were lost


class WeightsFollower:
    """The newest weights of run ``run_id``'s learner, loaded into ``policy`` by :meth:`swap`.

    ``doing`` words the log line of a swap ("now serving policy version 3"); ``on_new_learner(weights)``
    runs on the caller's thread when weights of a learner not followed before have loaded (the
    first learner too), with ``learner_id`` already set to it.
    """

    def __init__(self, session: Any, run_id: str, policy: Any, count_bad: Callable[[str], None], *,
                 check_every_s: float = 5.0, log: logging.Logger | None = None, name: str = "",
                 doing: str = "serving", on_new_learner: Callable[[PolicyWeights], None] | None = None) -> None:
        self.session, self.run_id, self.policy, self.count_bad = session, run_id, policy, count_bad
        self.check_every_s, self.name, self.doing = check_every_s, name, doing
        self.on_new_learner = on_new_learner
        self.log = log or logging.getLogger("gcrl")
        self.version = -1
        self.learner_id: str | None = None
        self.swaps = 0  # versions loaded
        self.learner_restarts = 0
        self.caught_up = 0  # versions the subscription missed and an ask brought
        self._pending: PolicyWeights | None = None  # set by Zenoh's threads, taken by swap
        self._asked: PolicyWeights | None = None  # the last weights an ask (not the subscription) brought
        self.named_version = -1  # the newest version the current learner said it holds (learner_has)
        self._behind_since: float | None = None  # when it first named a version we lack
        self._checked_at = time.monotonic()
        self._sub = subscribe(session, keys.weights(run_id), lambda sample: self._take(sample.payload))

    # --- what came (on Zenoh's threads too) ---------------------------------------------------
    def decode(self, payload: Any) -> PolicyWeights | None:
        """A received payload's weights; None (counted as a bad message) when they are not this run's."""
        try:
            weights = PolicyWeights.decode(payload.to_bytes())
        except ValueError:
            self.count_bad("weights")
            return None
        if weights.run_id != self.run_id:
            self.count_bad("weights_wrong_run")
            return None
        return weights

    def offer(self, weights: PolicyWeights, asked: bool = False) -> None:
        """Take ``weights`` for the next :meth:`swap` if newer than those waiting, or a new learner's."""
        pending = self._pending
        if pending is None or weights.version > pending.version or weights.learner_id != pending.learner_id:
            self._pending = weights
            if asked:
                self._asked = weights

    def _take(self, payload: Any, asked: bool = False) -> None:
        weights = self.decode(payload)
        if weights is not None:
            self.offer(weights, asked)

    def learner_has(self, version: int) -> None:
        """The current learner says it holds ``version`` (an actor's chunk acks say so)."""
        self.named_version = max(self.named_version, version)

    # --- on the caller's thread ---------------------------------------------------------------
    def query_latest(self, timeout_s: float) -> PolicyWeights | None:
        """Ask for the learner's newest weights and wait for them; None when none answers in time."""
        latest = None
        for reply in self.session.get(keys.latest_weights(self.run_id), timeout=timeout_s):
            if reply.ok is not None:
                latest = self.decode(reply.ok.payload) or latest
        return latest

    def fetch_initial(self, stop: Any, on_wait: Callable[[float], None], timeout_s: float = 600.0) -> bool:
        """Ask for the learner's newest weights until they load (``on_wait`` while none come)."""
        start = time.monotonic()
        while not stop.is_set() and time.monotonic() - start < timeout_s:
            latest = self.query_latest(2.0)
            if latest is not None:
                self.offer(latest)
            if self.swap():
                return True
            on_wait(time.monotonic() - start)
            stop.wait(0.5)
        return False

    def swap(self) -> bool:
        """Load the newest weights that came, if newer (or a new learner's); True when the policy changed."""
        self.ask_for_newer()
        weights, self._pending = self._pending, None
        if weights is None:
            return False
        new_learner = weights.learner_id != self.learner_id
        if not new_learner and weights.version <= self.version:
            return False
        from protocol.policy import load_state_bytes

        try:
            load_state_bytes(self.policy, weights.state)
        except Exception as exc:  # a well-formed envelope around unloadable tensors: keep the weights we have
            self.count_bad("weights_state")
            self.log.warning("%s ignored weights version %d that do not load: %s", self.name, weights.version, exc)
            return False
        if new_learner:
            if self.learner_id is not None:
                self.learner_restarts += 1
                self.log.warning("%s: learner restarted (%s); taking its weights, version %d",
                                 self.name, weights.learner_id, weights.version)
            self.learner_id = weights.learner_id
            self.named_version, self._behind_since = -1, None  # versions the old learner named
            if self.on_new_learner is not None:
                self.on_new_learner(weights)
        elif weights is self._asked:
            self.caught_up += 1
            self.log.info("%s caught up on weights version %d, which its subscription missed", self.name, weights.version)
        self.swaps += 1
        # Every update brings one (2-3 a second in a small run): the first ten, then 1 in 1000.
        self.log.log(logging.INFO if should_log(self.swaps) else logging.DEBUG,
                     "%s now %s policy version %d (was %d)", self.name, self.doing, weights.version, self.version)
        self.version = weights.version
        return True

    def ask_for_newer(self) -> None:
        """Ask (without waiting) for weights newer than ours: every ``check_every_s``, and as soon
        as the learner has named a newer version for ``NAMED_VERSION_GRACE_S`` without its weights arriving."""
        now = time.monotonic()
        if not self.check_every_s or self.learner_id is None:
            return
        if self.named_version <= self.version:
            self._behind_since = None
        elif self._behind_since is None:
            self._behind_since = now
        overdue = self._behind_since is not None and now - self._behind_since > NAMED_VERSION_GRACE_S
        since_last = now - self._checked_at
        if not (since_last >= self.check_every_s or (overdue and since_last >= NAMED_VERSION_GRACE_S)):
            return
        self._checked_at = now
        session_get(self.session, keys.newer_weights(self.run_id, self.learner_id, self.version),
                    self._on_newer, timeout=max(1.0, self.check_every_s))

    def _on_newer(self, reply: Any) -> None:
        if reply.ok is not None:
            self._take(reply.ok.payload, asked=True)

    def close(self) -> None:
        self._sub.undeclare()

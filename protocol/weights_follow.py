"""Following the learner's weights from a role that only acts on them (the inference service).

The same three ways in as an actor's (``actors/learner_link.py``): the ``keys.weights``
subscription, an ask of ``keys.latest_weights`` at start, and every ``check_every_s`` an
ask of :func:`keys.newer_weights` (answered only when the learner holds something newer),
which recovers a version the subscription missed. A restarted learner (a new
``learner_id``) may count from an older version: its weights replace ours whatever their
number. Zenoh's threads only record what came; :meth:`WeightsFollower.swap` loads it on the
caller's thread, the one that runs the policy.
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


class WeightsFollower:
    def __init__(self, session: Any, run_id: str, policy: Any, count_bad: Callable[[str], None], *,
                 check_every_s: float = 5.0, log: logging.Logger | None = None, name: str = "") -> None:
        self.session, self.run_id, self.policy, self.count_bad = session, run_id, policy, count_bad
        self.check_every_s, self.name = check_every_s, name
        self.log = log or logging.getLogger("gcrl")
        self.version = -1
        self.learner_id: str | None = None
        self.swaps = 0
        self._pending: PolicyWeights | None = None  # set by Zenoh's threads
        self._checked_at = time.monotonic()
        self._sub = subscribe(session, keys.weights(run_id), lambda sample: self._take(sample.payload))

    def _take(self, payload: Any) -> None:
        try:
            weights = PolicyWeights.decode(payload.to_bytes())
        except ValueError:
            self.count_bad("weights")
            return
        if weights.run_id != self.run_id:
            self.count_bad("weights_wrong_run")
            return
        pending = self._pending
        if pending is None or weights.version > pending.version or weights.learner_id != pending.learner_id:
            self._pending = weights

    def fetch_initial(self, stop: Any, on_wait: Callable[[float], None], timeout_s: float = 600.0) -> bool:
        """Ask for the learner's newest weights until they load (``on_wait`` while none come)."""
        start = time.monotonic()
        while not stop.is_set() and time.monotonic() - start < timeout_s:
            for reply in self.session.get(keys.latest_weights(self.run_id), timeout=2.0):
                if reply.ok is not None:
                    self._take(reply.ok.payload)
            if self.swap():
                return True
            on_wait(time.monotonic() - start)
            stop.wait(0.5)
        return False

    def swap(self) -> bool:
        """Load the newest weights that came, if newer (or a new learner's); True when the policy changed."""
        self._ask_for_newer()
        weights, self._pending = self._pending, None
        if weights is None or (weights.learner_id == self.learner_id and weights.version <= self.version):
            return False
        from protocol.policy import load_state_bytes

        try:
            load_state_bytes(self.policy, weights.state)
        except Exception as exc:  # a well-formed envelope around unloadable tensors: keep the weights we have
            self.count_bad("weights_state")
            self.log.warning("%s ignored weights version %d that do not load: %s", self.name, weights.version, exc)
            return False
        if self.learner_id is not None and weights.learner_id != self.learner_id:
            self.log.warning("%s: learner restarted (%s); taking its weights, version %d",
                             self.name, weights.learner_id, weights.version)
        self.swaps += 1
        self.log.log(logging.INFO if should_log(self.swaps) else logging.DEBUG,
                     "%s now serving policy version %d (was %d)", self.name, weights.version, self.version)
        self.learner_id, self.version = weights.learner_id, weights.version
        return True

    def _ask_for_newer(self) -> None:
        now = time.monotonic()
        if not self.check_every_s or self.learner_id is None or now - self._checked_at < self.check_every_s:
            return
        self._checked_at = now
        session_get(self.session, keys.newer_weights(self.run_id, self.learner_id, self.version),
                    self._on_newer, timeout=max(1.0, self.check_every_s))

    def _on_newer(self, reply: Any) -> None:
        if reply.ok is not None:
            self._take(reply.ok.payload)

    def close(self) -> None:
        self._sub.undeclare()

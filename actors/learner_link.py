"""An actor's line to the learner: weights in, chunks out, acknowledgements for flow control.

The learner acknowledges every chunk it takes in; an actor with more than
``actors.max_chunks_in_flight`` unacknowledged chunks pauses (bounded memory). A
restarted learner (a new ``learner_id``) resumes from its checkpoint, so its versions
may be older than ours and it counts our chunks from zero: its weights replace ours and
the counts start afresh. Chunks sent while a learner was out of reach (a cut link) will
never be acknowledged: once it is back and serving weights they are written off, and
counted.

A published version can miss an actor (dropped under ``learner.weights_congestion =
"drop"``, or sent while its link was down), so the link also asks the learner for weights
newer than its own (answered only when there are some) every ``actors.weights_check_s``,
and sooner when an ack names a version whose weights have not come within a second. Such
catch-ups are counted (``weights_caught_up``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from protocol import keys
from protocol.messages import ChunkAck, PolicyWeights

log = logging.getLogger("gcrl.actor")
ACK_GRACE_S = 1.0  # an ack may outrun the weights it mentions; after this long they were lost


class LearnerLink:
    def __init__(self, session: Any, run_id: str, actor_id: int, name: str, policy: Any,
                 count_bad: Callable[[str], None], check_every_s: float = 5.0) -> None:
        import zenoh

        self.session, self.run_id, self.name = session, run_id, name
        self.policy, self.count_bad = policy, count_bad
        self.version = -1
        self.learner_id: str | None = None
        self.chunks_sent = 0
        self.learner_restarts = 0
        self.chunks_written_off = 0
        self.weights_caught_up = 0
        self.check_every_s = check_every_s
        self._last_check = time.monotonic()
        self._learner_version = -1  # the newest version the learner's acks mention
        self._behind_since: float | None = None  # when an ack first showed a version we lack
        self._pending: PolicyWeights | None = None  # set by Zenoh's thread, taken by the actor's
        self._asked: PolicyWeights | None = None  # the last weights an ask (not the subscription) brought
        self._acked = 0
        self._sent_before_learner = 0  # chunks sent to earlier learner processes
        self._present: bool | None = None
        self._back = False
        self._checked = 0.0
        self.chunk_pub = session.declare_publisher(
            keys.trajectories(run_id, actor_id), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._subs = [
            session.declare_subscriber(keys.weights(run_id), self._on_weights),
            session.declare_subscriber(keys.chunk_acks(run_id, actor_id), self._on_ack),
            session.liveliness().declare_subscriber(keys.liveliness(run_id, "learner", "*"),
                                                    self._on_liveliness, history=True),
        ]

    # --- Zenoh callbacks: they only record ------------------------------------------------
    def _decode_weights(self, payload: Any) -> PolicyWeights | None:
        try:
            return PolicyWeights.decode(payload.to_bytes())
        except ValueError:
            self.count_bad("weights")
            return None

    def _on_weights(self, sample: Any) -> None:
        weights = self._decode_weights(sample.payload)
        if weights is None:
            return
        if weights.run_id == self.run_id:
            self._pending = weights
        else:
            self.count_bad("weights_wrong_run")

    def _on_ack(self, sample: Any) -> None:
        try:
            ack = ChunkAck.decode(sample.payload.to_bytes())
        except ValueError:
            self.count_bad("ack")
            return
        if ack.learner_id == self.learner_id:  # acks of a learner that has gone are void
            self._acked = max(self._acked, ack.chunks_received)
            self._learner_version = max(self._learner_version, ack.policy_version)

    def _on_newer(self, reply: Any) -> None:
        weights = None if reply.ok is None else self._decode_weights(reply.ok.payload)
        if weights is None:
            return
        pending = self._pending
        if weights.run_id == self.run_id and (pending is None or weights.version > pending.version
                                              or weights.learner_id != pending.learner_id):
            self._asked = self._pending = weights

    def _on_liveliness(self, sample: Any) -> None:
        import zenoh

        present = sample.kind == zenoh.SampleKind.PUT
        if present and self._present is False:
            self._back = True
        self._present = present

    # --- on the actor's thread -----------------------------------------------------------
    def _query_latest(self, timeout_s: float) -> PolicyWeights | None:
        latest = None
        for reply in self.session.get(keys.latest_weights(self.run_id), timeout=timeout_s):
            if reply.ok is not None:
                latest = self._decode_weights(reply.ok.payload) or latest
        return latest

    def fetch_initial_weights(self, stop: Any, on_wait: Callable[[float], None], timeout_s: float = 600.0) -> bool:
        """Ask the learner for its newest weights until it answers (``on_wait`` while it does not)."""
        start = time.monotonic()
        while not stop.is_set() and time.monotonic() - start < timeout_s:
            self._pending = self._query_latest(2.0) or self._pending
            if self.swap_weights():
                return True
            if self._pending is None:
                on_wait(time.monotonic() - start)
                time.sleep(0.5)
        return False

    def ask_for_newer(self) -> None:
        """Ask (without waiting) for weights newer than ours: every ``check_every_s``, and as
        soon as the acks have named a newer version for a second without its weights arriving."""
        now = time.monotonic()
        if not self.check_every_s or self.learner_id is None:
            return
        if self._learner_version <= self.version:
            self._behind_since = None
        elif self._behind_since is None:
            self._behind_since = now
        overdue = self._behind_since is not None and now - self._behind_since > ACK_GRACE_S
        since_last = now - self._last_check
        if not (since_last >= self.check_every_s or (overdue and since_last >= ACK_GRACE_S)):
            return
        self._last_check = now
        self.session.get(keys.newer_weights(self.run_id, self.learner_id, self.version),
                         handler=self._on_newer, timeout=max(1.0, self.check_every_s))

    def swap_weights(self) -> bool:
        """Load the newest published weights into the policy, if any; True when it changed."""
        self.ask_for_newer()
        weights, self._pending = self._pending, None
        caught_up = weights is not None and weights is self._asked
        if weights is None:
            return False
        new_learner = weights.learner_id != self.learner_id
        if not new_learner and weights.version <= self.version:
            return False
        from protocol.policy import load_state_bytes

        try:
            load_state_bytes(self.policy, weights.state)
        except Exception as exc:  # a well-formed envelope around unloadable tensors: keep acting as before
            self.count_bad("weights_state")
            log.warning("%s ignored weights version %d that do not load: %s", self.name, weights.version, exc)
            return False
        if new_learner:
            if self.learner_id is not None:
                self.learner_restarts += 1
                log.warning("%s: learner restarted (%s); taking its weights, version %d",
                            self.name, weights.learner_id, weights.version)
            self.learner_id = weights.learner_id
            self._sent_before_learner = self.chunks_sent
            self._acked = 0
            self._learner_version, self._behind_since = -1, None
        if caught_up and not new_learner:
            self.weights_caught_up += 1
            log.info("%s caught up on weights version %d, which its subscription missed", self.name, weights.version)
        log.info("%s now acting with policy version %d (was %d)", self.name, weights.version, self.version)
        self.version = weights.version
        return True

    def send(self, payload: bytes) -> None:
        self.chunk_pub.put(payload)
        self.chunks_sent += 1

    def unacknowledged(self) -> int:
        self._write_off_lost_chunks()
        return self.chunks_sent - self._sent_before_learner - self._acked

    def _write_off_lost_chunks(self) -> None:
        if not self._back or time.monotonic() - self._checked < 0.5:
            return
        self._checked = time.monotonic()
        latest = self._query_latest(1.0)
        if latest is None:
            return  # its token is back but it does not serve weights yet: still starting
        self._back = False
        if latest.learner_id != self.learner_id:
            self._pending = latest  # a new learner: swap_weights resets the counts
            return
        lost = max(self.chunks_sent - self._sent_before_learner - self._acked, 0)
        if lost:
            self.chunks_written_off += lost
            self._sent_before_learner += lost
            log.warning("%s: the learner is back in reach; %d chunks sent meanwhile were lost", self.name, lost)

    def figures(self) -> dict[str, float]:
        return {
            "chunks_sent": float(self.chunks_sent), "chunks_acked": float(self._acked),
            "policy_version": float(self.version), "learner_restarts": float(self.learner_restarts),
            "chunks_unacknowledged": float(self.chunks_sent - self._sent_before_learner - self._acked),
            "chunks_written_off": float(self.chunks_written_off),
            "weights_caught_up": float(self.weights_caught_up),
        }

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()

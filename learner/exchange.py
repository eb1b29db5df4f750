"""The learner's side of the wire: chunks in (validated, counted, acknowledged), weights out.

Zenoh callbacks here only queue payloads (calling Zenoh inside a callback can deadlock);
each class does its Zenoh calls from its own thread, so actors are acknowledged and late
actors get the newest weights while the learner's main thread is busy in an update.
"""

from __future__ import annotations

import collections
import logging
import queue
import threading
import time
from typing import Any

from protocol import keys
from protocol.role import should_log
from protocol.session import subscribe

log = logging.getLogger("gcrl.learner")
POLL_S = 0.05
ACK_REPEAT_S = 1.0  # every actor's acks again, unchanged: a lost one must not hold an actor paused
GAP_GIVE_UP_S = 60.0  # a gap the actor has not filled in this long it cannot fill (it gave those chunks up)


class ChunkInbox:
    """Receives, validates, counts and acknowledges chunks, off the training thread.

    Receipt (``ChunkAck.chunks_received``, flow control) is acknowledged on arrival while
    fewer than ``backlog_steps`` steps wait to be taken by the trainer; past that, acks wait
    until the trainer takes chunks, which is what makes actors pause instead of filling
    the learner's memory. What is done (``ChunkAck.trained_through``, set by the trainer
    through :meth:`settle`) is acknowledged whenever it moves: only then may an actor
    forget a chunk. A chunk addressed to another learner (sent before the actor noticed
    this one) is ignored and counted: the actor resends it, addressed to this learner.
    Both counts are of one actor process (``TrajectoryChunk.sender_id``): a restarted actor
    starts from 0, so its predecessor's count cannot hide its own lost sends.

    An actor process's chunks reach one learner process in sequence order (it addresses
    them, and resends in order), so a sequence number past the next one expected means the
    ones between were lost on the way (a cut link drops what was in flight). Such a chunk is
    dropped, as if lost too, and the ack says where the gap starts (``ChunkAck.missing_from``)
    until the actor has resent from there. Taken in, it would move the "done through" mark
    past chunks never trained on, and the actor would forget them: lost without a trace.

    Acks go out once when they change, and again every ``ACK_REPEAT_S`` for every actor
    (the same counts: a receipt held back for the backlog stays held). They say where things
    stand, not what happened, so a repeat is harmless; and a lost ack would otherwise stay
    lost: acks travel on Zenoh's DROP congestion control, and a router holding a dead
    link's traffic drops them. An actor paused on its last acks, beside a learner waiting
    for that actor's chunks to fill its batch, was a deadlock (seen in
    ``tests/test_multihost_netns.py`` under load).
    """

    def __init__(self, session: Any, run_id: str, backlog_steps: int,
                 obs_shapes: dict[str, tuple[int, ...]], action_dim: int, learner_id: str = "") -> None:
        self.session, self.run_id, self.backlog_steps = session, run_id, backlog_steps
        self.learner_id = learner_id
        self.obs_shapes, self.action_dim = obs_shapes, action_dim
        self.raw: queue.Queue[bytes] = queue.Queue()
        self.lock = threading.Lock()
        self.pending: list[Any] = []
        self.pending_steps = 0
        self.received: collections.Counter[int] = collections.Counter()
        self.acked: collections.Counter[int] = collections.Counter()
        self.rejected: collections.Counter[str] = collections.Counter()
        self.for_another_learner = 0
        self.done: dict[int, tuple[str, int]] = {}  # per actor: (sender_id, trained_through)
        self.done_sent: dict[int, tuple[str, int]] = {}
        self.sender: dict[int, str] = {}  # per actor: the process whose chunks came last
        self.senders_seen: dict[int, set[str]] = {}
        self.shared_ids = 0  # chunks from a replaced process of an actor id: two share the id
        self.expected: dict[tuple[int, str], int] = {}  # per actor process: the next sequence number due
        self.missing: dict[tuple[int, str], tuple[int, float]] = {}  # per actor process: its gap's start, since when
        self.gap_give_up_s = GAP_GIVE_UP_S
        self.out_of_order = 0  # chunks dropped for arriving past a gap
        self.steps_received = 0
        self.last_arrival = time.monotonic()
        self.acks_repeated_at = time.monotonic()
        self.version = 0  # the learner's, sent back with each ack
        self.phase = "collecting"  # the learner's (set by its training thread), sent with each ack
        self.closing = threading.Event()
        self.subscriber = subscribe(session, keys.trajectories(run_id), lambda sample: self.raw.put(sample.payload.to_bytes()))
        self.thread = threading.Thread(target=self._loop, name="chunk-inbox", daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        while not self.closing.is_set():
            try:
                self._take(self.raw.get(timeout=POLL_S))
            except queue.Empty:
                pass
            self._send_acks()

    def _take(self, payload: bytes) -> None:
        from protocol.codec import ProtocolError
        from protocol.messages import TrajectoryChunk

        try:
            chunk = TrajectoryChunk.decode(payload)
            if chunk.run_id != self.run_id:
                raise ProtocolError(f"chunk of run {chunk.run_id!r} on run {self.run_id!r}'s key")
            if chunk.steps == 0:
                raise ProtocolError("chunk has no steps")
            self._check_shapes(chunk)
        except ProtocolError as exc:
            reason = "wrong_run" if "chunk of run" in str(exc) else (
                "empty" if "no steps" in str(exc) else
                "wrong_shape" if "config" in str(exc) else "malformed")
            with self.lock:
                self.rejected[reason] += 1
            total = sum(self.rejected.values())
            if total <= 10 or total % 1000 == 0:  # a flood of garbage must not fill the disk with logs
                log.warning("rejected a trajectory payload (%d bytes; %d rejected so far): %s",
                            len(payload), total, exc)
            return
        if chunk.to_learner and chunk.to_learner != self.learner_id:
            with self.lock:
                self.for_another_learner += 1
            return
        with self.lock:
            self._note_sender(chunk.actor_id, chunk.sender_id)
            if self._past_a_gap(chunk):
                return
            self.pending.append(chunk)
            self.pending_steps += chunk.steps
            self.received[chunk.actor_id] += 1
            self.steps_received += chunk.steps
            self.last_arrival = time.monotonic()

    def _note_sender(self, actor: int, sender: str) -> None:
        """Receipt is counted per actor process: a restarted actor (a new ``sender_id``) starts
        from 0, as its own count of sends does (under ``self.lock``)."""
        if not sender or self.sender.get(actor) == sender:
            return
        earlier = self.senders_seen.setdefault(actor, set())
        if sender in earlier:  # back to one that was replaced: both are alive
            self.shared_ids += 1
            if should_log(self.shared_ids):
                log.warning("two actor processes send as actor %d (%s and %s): give each `gcrl actor` its "
                            "own --id; their chunks mix and their flow control is lost", actor, sender,
                            self.sender[actor])
        elif actor in self.sender:
            log.info("actor %d is a new process (%s, was %s): its receipt count starts again",
                     actor, sender, self.sender[actor])
        earlier.add(sender)
        self.sender[actor] = sender
        self.received[actor] = self.acked[actor] = 0

    def _past_a_gap(self, chunk: Any) -> bool:
        """Whether ``chunk`` came past chunks of its process that never arrived (under ``self.lock``).
        An earlier sequence number (a resend of one that came) passes: the intake drops duplicates."""
        if not chunk.sender_id:
            return False
        process = (chunk.actor_id, chunk.sender_id)
        due = self.expected.get(process)
        if due is not None and chunk.sequence > due:
            now = time.monotonic()
            start, since = self.missing.get(process, (None, now))
            if start != due:
                self.missing[process] = (due, now)
                log.warning("actor %d's chunk %d came before its chunks %d-%d, lost on the way: dropped it, "
                            "and the acks ask for a resend from %d", chunk.actor_id, chunk.sequence, due,
                            chunk.sequence - 1, due)
            elif now - since >= self.gap_give_up_s:
                # An actor resends all it holds; one it gave up (chunks_written_off) never comes.
                log.error("actor %d's chunks from %d never came in %.0f s of asking (given up by the actor, "
                          "or lost): taking its chunk %d and going on without them", chunk.actor_id, due,
                          now - since, chunk.sequence)
                del self.missing[process]
                self.expected[process] = chunk.sequence + 1
                return False
            self.out_of_order += 1
            return True
        if due is None or chunk.sequence == due:
            self.expected[process] = chunk.sequence + 1
            if self.missing.pop(process, None) is not None:
                log.info("actor %d resent from its chunk %d: the gap is filled", chunk.actor_id, chunk.sequence)
        return False

    def _check_shapes(self, chunk: Any) -> None:
        from protocol.codec import ProtocolError

        shapes = {k: tuple(v.shape[1:]) for k, v in chunk.obs.items()}
        if shapes != self.obs_shapes or chunk.actions.shape[1] != self.action_dim:
            raise ProtocolError(
                f"chunk from actor {chunk.actor_id} has obs {shapes} and {chunk.actions.shape[1]} action "
                f"dims; this learner's env config gives {self.obs_shapes} and {self.action_dim}: "
                "start actors and learner with the same config"
            )

    def _send_acks(self) -> None:
        now = time.monotonic()
        with self.lock:
            received = {} if self.pending_steps > self.backlog_steps else {
                a: n for a, n in self.received.items() if n > self.acked[a]}
            self.acked.update({a: n - self.acked[a] for a, n in received.items()})
            settled = {a: mark for a, mark in self.done.items() if self.done_sent.get(a) != mark}
            self.done_sent.update(settled)
            actors = set(received) | set(settled)
            if now - self.acks_repeated_at >= ACK_REPEAT_S:  # (a new phase reaches paused actors so)
                self.acks_repeated_at = now
                actors |= {a for a, n in self.acked.items() if n} | set(self.done_sent)
            acks = [self._ack(a) for a in sorted(actors)]
        for ack in acks:
            self.session.put(keys.chunk_acks(self.run_id, ack.actor_id), ack.encode())

    def _ack(self, actor: int) -> Any:
        """Where ``actor``'s current process stands (under ``self.lock``): its chunks taken in,
        and done through which of its sequence numbers (-1 while none of this process's is)."""
        from protocol.messages import ChunkAck

        done_by, through = self.done.get(actor, ("", -1))
        sender = self.sender.get(actor, done_by)
        return ChunkAck(actor_id=actor, chunks_received=self.acked[actor], policy_version=self.version,
                        learner_id=self.learner_id, sender_id=sender,
                        trained_through=through if done_by == sender else -1, learner_phase=self.phase,
                        missing_from=self.missing.get((actor, sender), (-1, 0.0))[0])

    def settle(self, done: dict[int, tuple[str, int]]) -> None:
        """The trainer's marks of what is done, acknowledged by the inbox thread within POLL_S."""
        with self.lock:
            self.done = dict(done)

    def take(self) -> list[Any]:
        with self.lock:
            chunks, self.pending, self.pending_steps = self.pending, [], 0
        return chunks

    def close(self) -> None:
        self.closing.set()
        self.thread.join(timeout=5)
        self.subscriber.undeclare()


class WeightsServer:
    """Publishes each new version; ``protocol.weights_answer.LatestWeights`` answers queries
    for the newest (late actors).

    Publication uses ``learner.weights_congestion``: with BLOCK a router holding a version
    for a host whose link just died can stall every other host until Zenoh gives the link
    up; with DROP, large weights on a slow link may be lost. Either way an actor that missed
    a version (dropped, or published while its link was down) gets it by asking
    :func:`keys.newer_weights`, which is answered only when there is something newer, so
    asking costs a few bytes.
    """

    def __init__(self, session: Any, run_id: str, learner_id: str = "", congestion: str = "block") -> None:
        import zenoh

        from protocol.weights_answer import LatestWeights

        self.run_id, self.learner_id = run_id, learner_id
        self.publisher = session.declare_publisher(
            keys.weights(run_id),
            congestion_control=zenoh.CongestionControl.DROP if congestion == "drop" else zenoh.CongestionControl.BLOCK,
        )
        self.answer = LatestWeights(session, [run_id], skip=self._asker_is_current)

    def publish(self, policy: Any, version: int) -> None:
        from protocol.messages import PolicyWeights
        from protocol.policy import state_to_bytes

        message = PolicyWeights(run_id=self.run_id, version=version, state=state_to_bytes(policy),
                                learner_id=self.learner_id,
                                architecture=dict(policy.architecture))
        payload = message.encode()
        self.answer.set(self.run_id, payload, version)
        self.publisher.put(payload)

    def _asker_is_current(self, parameters: Any, version: int) -> bool:
        """A :func:`keys.newer_weights` ask from an actor that already holds our newest version."""
        after, learner = parameters.get("after"), parameters.get("learner")
        try:
            return after is not None and learner == self.learner_id and int(after) >= version
        except ValueError:
            return False

    def close(self) -> None:
        self.answer.close()
        self.publisher.undeclare()

"""An actor's line to the learner: weights in, chunks out, acknowledgements for flow control.

The learner acknowledges every chunk it takes in (``ChunkAck.chunks_received``); an actor
with more than ``actors.max_chunks_in_flight`` unacknowledged chunks pauses (bounded
memory). Taken in is not yet safe: the learner may die before the update that uses the
chunk. So the actor keeps every chunk it sent until an ack says it is done
(``ChunkAck.trained_through``: trained on, or judged stale or a duplicate). Holding
``max_held`` of them, it pauses too, as when too many are unacknowledged (bounded memory,
nothing lost; the learner still has them all and trains on them, which frees them).
Only past twice that, a guard against a learner that takes in and never trains, is the
oldest given up and counted (``chunks_written_off``: the one way a chunk is lost).

``max_held`` is this actor's share of what the learner may need at once (two batches),
so it depends on how many actors share it: the actors alive in the run (their liveliness
tokens), not ``actors.count``, which on several hosts only says what was meant. Shared
among more actors than run, the shares would add up to less than a batch: the actors would
pause on their held chunks while the learner waits for them to fill its batch.

A restarted learner (a new ``learner_id``) resumes from its checkpoint, so its versions
may be older than ours and it counts our chunks from zero: its weights replace ours, the
counts start afresh, and every chunk we still hold is resent to it, addressed to it, in
order (it drops those it had already trained on, by our ``sender_id`` and sequence
number). Chunks are addressed (``TrajectoryChunk.to_learner``): one sent to the old learner
after it died is ignored by the new one and comes again with the resend, so each learner
sees our chunks in sequence order. Chunks sent while the learner was out of reach (a cut
link) are resent once it is back and serving weights. A restart is one resend: the new
learner's weights resend everything held, and its token's return (which may reach us before
or after those weights) resends nothing more; only the same learner back after a cut, with
no new learner taken on since it went, resends what it did not acknowledge. A learner
that got a chunk past a gap (those before it lost on the way, the token never gone) drops
it and names the gap in its acks (``ChunkAck.missing_from``): we resend from there.

A published version can miss an actor (dropped under ``learner.weights_congestion =
"drop"``, or sent while its link was down), so the link also asks the learner for weights
newer than its own (answered only when there are some) every ``actors.weights_check_s``,
and sooner when an ack names a version whose weights have not come within a second. Such
catch-ups are counted (``weights_caught_up``).
"""

from __future__ import annotations

import collections
import logging
import os
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from protocol import keys
from protocol.ledger import LedgerWriter
from protocol.messages import ChunkAck, PolicyWeights, TrajectoryChunk
from protocol.metric_names import Actor as M
from protocol.session import LiveTokens, subscribe
from protocol.weights_follow import WeightsFollower

log = logging.getLogger("gcrl.actor")
ACK_SILENCE_S = 10.0  # the learner repeats its acks every second: ten seconds without one is a dead link
GAP_RESEND_S = 3.0  # the learner repeats its acks every second: a gap it still names this long after a resend


def held_chunks_bound(max_chunks_in_flight: int, steps_per_update: int, chunk_steps: int, actors: int) -> int:
    """Chunks an actor keeps for a resend: what may wait at the learner (a batch being
    gathered and a batch's worth taken in behind it, twice this actor's share so an actor
    faster than the others is covered) plus what flow control lets it send beyond."""
    share = -(-2 * steps_per_update // max(chunk_steps * max(actors, 1), 1))
    return max_chunks_in_flight + share + 2


@dataclass
class HeldChunk:
    chunk: TrajectoryChunk
    sent_index: int  # among the sends to the current learner: its receipt acks count those


class LearnerLink:
    def __init__(self, session: Any, run_id: str, actor_id: int, name: str, policy: Any,
                 count_bad: Callable[[str], None], check_every_s: float = 5.0, max_held: int = 64,
                 held_for: Callable[[int], int] | None = None, ledger_dir: str | None = None) -> None:
        """``max_held`` until the actors alive are known; then ``held_for(actors alive)``.
        ``ledger_dir``: the run directory whose chunk ledger keeps what became of our chunks."""
        import zenoh

        self.session, self.run_id, self.name = session, run_id, name
        self.policy, self.count_bad = policy, count_bad
        self.sender_id = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"  # sequence numbers start at 0 per process
        self.ledger = None if ledger_dir is None else LedgerWriter.for_actor(ledger_dir, actor_id, self.sender_id)
        self.chunks_done = 0  # forgotten: the learner said it trained on them (or judged them stale or duplicate)
        self.configured_max_held, self.held_for = max_held, held_for
        self.actors_alive: Any = ()  # LiveTokens of the run's actors, when held_for is given
        self._bound_logged = self._peak_max_held = max_held
        self._held: collections.deque[HeldChunk] = collections.deque()
        self._trained_through = -1  # set by Zenoh's thread; the held chunks up to it are forgotten
        self._learner_phase = ""  # what the current learner's last ack said it is doing
        self._last_ack_at: float | None = None  # any ack of the current learner, repeats too
        self.chunks_resent = 0
        self.chunks_sent = 0
        self.chunks_written_off = 0
        # The weights in, and the learner they come from: its acks count for us only once they have.
        self.weights = WeightsFollower(session, run_id, policy, count_bad, check_every_s=check_every_s, log=log,
                                       name=name, doing="acting with", on_new_learner=self._take_on_learner)
        self._acked = 0
        self._sent_to_learner = 0  # sends (resends too) to the current learner process
        self._present: bool | None = None
        self._back = False
        self._absences = 0  # times the learner's token went (Zenoh's thread counts them)
        self._absences_covered = 0  # of those, the ones before the last new learner's full resend
        self._checked = 0.0
        self._missing_from = -1  # set by Zenoh's thread: the learner never got our chunks from this one on
        self._gap_resent: tuple[int, float] = (-1, 0.0)  # (from which sequence, when) we last resent for a gap
        self.chunk_pub = session.declare_publisher(
            keys.trajectories(run_id, actor_id), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._subs = [
            subscribe(session, keys.chunk_acks(run_id, actor_id), self._on_ack),
            session.liveliness().declare_subscriber(keys.liveliness(run_id, "learner", "*"),
                                                    self._on_liveliness, history=True),
        ]
        if held_for is not None:
            self.actors_alive = LiveTokens(session, keys.liveliness(run_id, "actor", "*"))
            self._subs.append(self.actors_alive)

    # The follower's figures, as the actor's stats name them.
    @property
    def version(self) -> int:
        return self.weights.version

    @property
    def learner_id(self) -> str | None:
        return self.weights.learner_id

    @property
    def learner_restarts(self) -> int:
        return self.weights.learner_restarts

    @property
    def weights_taken(self) -> int:
        return self.weights.swaps

    @property
    def weights_caught_up(self) -> int:
        return self.weights.caught_up

    # --- Zenoh callbacks: they only record ------------------------------------------------
    def _on_ack(self, sample: Any) -> None:
        try:
            ack = ChunkAck.decode(sample.payload.to_bytes())
        except ValueError:
            self.count_bad("ack")
            return
        if ack.learner_id == self.learner_id:  # acks of a learner that has gone are void
            self._last_ack_at = time.monotonic()
            self.weights.learner_has(ack.policy_version)
            self._learner_phase = ack.learner_phase
            # Counts of this actor id's earlier process (we were restarted) are not ours: taken
            # for ours, they would hide sends lost in a cut from the resend.
            if ack.sender_id in ("", self.sender_id):
                self._acked = max(self._acked, ack.chunks_received)
            if ack.sender_id == self.sender_id:
                self._trained_through = max(self._trained_through, ack.trained_through)
                self._missing_from = ack.missing_from

    def _on_liveliness(self, sample: Any) -> None:
        import zenoh

        present = sample.kind == zenoh.SampleKind.PUT
        if present and self._present is False:
            self._back = True
        elif not present and self._present is not False:
            self._absences += 1
        self._present = present

    # --- on the actor's thread -----------------------------------------------------------
    @property
    def max_held(self) -> int:
        alive = len(self.actors_alive)
        if self.held_for is None or not alive:
            return self.configured_max_held
        bound = self.held_for(alive)
        if bound != self._bound_logged:
            self._bound_logged = bound
            log.info("%s holds up to %d chunks for a resend: %d actors alive share the learner's batches",
                     self.name, bound, alive)
        return bound

    def fetch_initial_weights(self, stop: Any, on_wait: Callable[[float], None], timeout_s: float = 600.0) -> bool:
        """Ask the learner for its newest weights until it answers (``on_wait`` while it does not)."""
        return self.weights.fetch_initial(stop, on_wait, timeout_s)

    def swap_weights(self) -> bool:
        """Load the newest published weights into the policy, if any; True when it changed."""
        return self.weights.swap()

    def _take_on_learner(self, weights: PolicyWeights) -> None:
        """A learner not served before (a restart, or the first): its counts of our chunks start
        afresh, and every chunk we hold is resent to it."""
        taken_in_before = self._acked
        # This resend covers every absence so far: a token that comes back after it is the
        # new learner's own (it declares it after publishing these weights), not a cut.
        # Read before the resend: an absence counted meanwhile is resent for (never lost).
        self._absences_covered = self._absences
        self._acked = self._sent_to_learner = 0
        self._missing_from, self._gap_resent = -1, (-1, 0.0)  # a gap was the old learner's
        self._resend(list(self._held), taken_in_before)

    def send(self, chunk: TrajectoryChunk) -> None:
        """Number ``chunk``, address it to the current learner, send it and hold it until done."""
        chunk.sender_id, chunk.sequence = self.sender_id, self.chunks_sent
        self.chunks_sent += 1
        self._publish(chunk)
        self._record("sent", [chunk])
        self._forget_done()
        # must_pause stops us at max_held; this is the guard. Against the largest bound so far:
        # more actors coming lower it, and what we held for fewer must not be written off.
        self._peak_max_held = max(self._peak_max_held, self.max_held)
        while len(self._held) > 2 * self._peak_max_held:
            lost = self._held.popleft().chunk
            self.chunks_written_off += 1
            self._record("given_up", [lost])
            if self.chunks_written_off <= 10 or self.chunks_written_off % 100 == 0:
                log.warning("%s holds more than %d chunks the learner has not trained on: gave up chunk %d "
                            "(%d so far)", self.name, 2 * self._peak_max_held, lost.sequence,
                            self.chunks_written_off)

    def _publish(self, chunk: TrajectoryChunk) -> None:
        chunk.to_learner = self.learner_id or ""
        self.chunk_pub.put(chunk.encode())
        self._held.append(HeldChunk(chunk, self._sent_to_learner))
        self._sent_to_learner += 1

    def _resend(self, held: list[HeldChunk], taken_in_before: int) -> None:
        """Send ``held`` again, in order; those the learner had taken in are marked ``resent``."""
        self._forget_done()
        held = [h for h in held if h in self._held]
        for h in held:
            self._held.remove(h)
        for h in held:
            h.chunk.resent = h.chunk.resent or h.sent_index < taken_in_before
            self._publish(h.chunk)
            self.chunks_resent += 1
        if held:
            log.info("%s resent %d chunks the learner had not trained on", self.name, len(held))

    def _forget_done(self) -> None:
        through = self._trained_through
        done = []
        while self._held and self._held[0].chunk.sequence <= through:
            done.append(self._held.popleft().chunk)
        if done:
            self.chunks_done += len(done)
            self._record("done", done)

    def _record(self, event: str, chunks: list[TrajectoryChunk]) -> None:
        if self.ledger is not None:
            self.ledger.write(event, chunks)

    @property
    def learner_phase(self) -> str:
        """What the learner last said it is doing ('updating', ...), '' when unknown or it is gone."""
        return self._learner_phase if self._present else ""

    def must_pause(self, max_in_flight: int) -> bool:
        """More than ``max_in_flight`` chunks not taken in, or ``max_held`` not yet trained on."""
        return self.unacknowledged() > max_in_flight or len(self._held) >= self.max_held

    def unacknowledged(self) -> int:
        self._resend_lost_chunks()
        self._resend_from_gap()
        self._forget_done()
        return self._sent_to_learner - self._acked

    def _resend_lost_chunks(self) -> None:
        """The same learner back in reach after a cut: resend what it never acknowledged.
        Not after a restart: swap_weights resent everything to the new learner when it took
        it on, after the old one went, so its token's return is no cut."""
        if not self._back or time.monotonic() - self._checked < 0.5:
            return
        self._checked = time.monotonic()
        latest = self.weights.query_latest(1.0)
        if latest is None:
            return  # its token is back but it does not serve weights yet: still starting
        self._back = False
        if latest.learner_id != self.learner_id:
            self.weights.offer(latest)  # a new learner: swap_weights resends everything held
            return
        if self._absences_covered >= self._absences:
            return  # we took this learner on after its predecessor went, and resent to it then
        unacknowledged = [h for h in self._held if h.sent_index >= self._acked]
        if unacknowledged:
            log.warning("%s: the learner is back in reach; resending %d chunks it did not acknowledge",
                        self.name, len(unacknowledged))
            self._sent_to_learner = self._acked  # those sends were lost: their resends count instead
            self._resend(unacknowledged, taken_in_before=0)

    def _resend_from_gap(self) -> None:
        """The learner says our chunks from ``missing_from`` on never reached it (lost on the way;
        it dropped the later ones it got): resend those, in order, and again if it still says
        so ``GAP_RESEND_S`` later. Forgotten, they would be lost: its "done through" mark
        would have passed them."""
        start, now = self._missing_from, time.monotonic()
        if start < 0 or (self._gap_resent[0] == start and now - self._gap_resent[1] < GAP_RESEND_S):
            return
        self._forget_done()
        lost = [h for h in self._held if h.chunk.sequence >= start]
        if not lost:
            return
        self._gap_resent = (start, now)
        log.warning("%s: the learner never got our chunks from %d on (lost on the way); resending %d chunks",
                    self.name, start, len(lost))
        self._sent_to_learner -= len(lost)  # sends the learner never counted: their resends count instead
        self._resend(lost, taken_in_before=0)

    def describe_flow(self, max_in_flight: int) -> str:
        """Why ``must_pause`` holds, in words, for a log line."""
        alive = len(self.actors_alive)
        return (f"{self.unacknowledged()} chunks unacknowledged (flow control allows {max_in_flight}), "
                f"{len(self._held)} held untrained (bound {self.max_held}"
                + (f", {alive} actors alive" if alive else "") + f"); the learner's acks name version "
                f"{self.weights.named_version}, ours is {self.version}" + self._ack_silence())

    def _ack_silence(self) -> str:
        """'; no ack for 45 s though its token is present: the link to it looks down' when the
        learner, which repeats its acks every second, has not been heard for a while."""
        if self._last_ack_at is None or not self._present:
            return ""
        quiet = time.monotonic() - self._last_ack_at
        return (f"; no ack from it for {quiet:.0f} s though its token is present: the link to it looks down"
                if quiet > ACK_SILENCE_S else "")

    def figures(self) -> dict[str, float]:
        return {
            M.CHUNKS_SENT: float(self.chunks_sent), M.CHUNKS_ACKED: float(self._acked),
            M.POLICY_VERSION: float(self.version), M.LEARNER_RESTARTS: float(self.learner_restarts),
            M.CHUNKS_UNACKNOWLEDGED: float(self._sent_to_learner - self._acked),
            M.CHUNKS_HELD: float(len(self._held)), M.CHUNKS_HELD_BOUND: float(self.max_held),
            M.CHUNKS_RESENT: float(self.chunks_resent),
            M.CHUNKS_WRITTEN_OFF: float(self.chunks_written_off), M.CHUNKS_DONE: float(self.chunks_done),
            M.WEIGHTS_CAUGHT_UP: float(self.weights_caught_up),
        }

    def close(self) -> None:
        self.weights.close()
        for sub in self._subs:
            sub.undeclare()
        if self.ledger is not None:
            self.ledger.close()

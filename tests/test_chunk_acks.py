"""The learner's acks over a real Zenoh session: an actor that missed an ack still learns where
it stands, because the inbox says it again (a lost last ack once held both actors of the
multi-host test paused beside a learner waiting for their chunks); and a restarted actor is
counted afresh."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest

from learner.exchange import ChunkInbox
from protocol import keys
from protocol.messages import ChunkAck, TrajectoryChunk
from protocol.session import open_session
from testkit.chunks import make_chunk
from testkit.poll import wait_until

STEPS = 8


def chunk(run_id: str, sequence: int, sender: str = "actor-process") -> TrajectoryChunk:
    return make_chunk(STEPS, run_id=run_id, chunk_index=sequence, sender_id=sender, sequence=sequence, to_learner="L1")


@dataclass
class Wire:
    """Learner L1's inbox in one session; actor 0's chunk publisher and acks in another."""

    run: str
    inbox: ChunkInbox
    actor: Any
    chunks: Any
    acks: list[ChunkAck] = field(default_factory=list)
    subs: list[Any] = field(default_factory=list)

    def listen(self) -> None:
        self.subs.append(self.actor.declare_subscriber(
            keys.chunk_acks(self.run, 0), lambda s: self.acks.append(ChunkAck.decode(s.payload.to_bytes()))))

    def send(self, sequence: int, sender: str = "actor-process") -> None:
        self.chunks.put(chunk(self.run, sequence, sender).encode())


@pytest.fixture
def wire(loopback_config, peer_session) -> Iterator[Wire]:
    learner = open_session(loopback_config.zenoh)
    actor = peer_session(loopback_config)
    run = loopback_config.run.id
    inbox = ChunkInbox(learner, run, backlog_steps=10**6, obs_shapes={"proprio": (4,)}, action_dim=2,
                       learner_id="L1")
    chunks = actor.declare_publisher(keys.trajectories(run, 0))
    wire = Wire(run, inbox, actor, chunks)
    try:
        wait_until(lambda: chunks.matching_status.matching, 30, "the inbox's subscription to reach the actor")
        yield wire
    finally:
        for sub in wire.subs:
            sub.undeclare()
        inbox.close()
        learner.close()


def test_an_actor_that_missed_its_acks_gets_them_again_and_a_held_receipt_stays_held(wire):
    wire.send(0)
    wait_until(lambda: wire.inbox.acked[0] == 1, 30, "the chunk taken in")
    wire.inbox.settle({0: ("actor-process", 0)})  # trained on: the inbox acknowledges it...
    wait_until(lambda: wire.inbox.done_sent.get(0) == ("actor-process", 0), 30, "the done mark sent")
    wire.listen()  # ...to nobody: the actor's ack subscription comes only now, as if those acks were lost
    wait_until(lambda: bool(wire.acks), 30, "the acks it missed, said again")
    first = wire.acks[0]
    assert (first.learner_id, first.sender_id, first.trained_through, first.chunks_received) == (
        "L1", "actor-process", 0, 1)

    # Past the backlog, receipt is held back (the actor must pause): repeats do not give it away.
    wire.inbox.backlog_steps = 0
    wire.send(1)
    wait_until(lambda: wire.inbox.received[0] == 2, 30, "the second chunk taken in")
    seen = len(wire.acks)
    wait_until(lambda: len(wire.acks) >= seen + 2, 30, "two more repeats")
    assert all(a.chunks_received == 1 for a in wire.acks), [a.chunks_received for a in wire.acks]


def test_a_restarted_actor_is_counted_from_zero_and_told_nothing_of_its_predecessors_marks(wire):
    wire.listen()
    for sequence in range(3):
        wire.send(sequence, sender="first")
    wait_until(lambda: wire.inbox.acked[0] == 3, 30, "three chunks taken in")
    wire.inbox.settle({0: ("first", 2)})
    wait_until(lambda: any(a.trained_through == 2 for a in wire.acks), 30, "the first process's done mark")
    # The actor process is restarted: its sends count from 0 again, and so must receipt.
    wire.send(0, sender="second")
    wait_until(lambda: any(a.sender_id == "second" for a in wire.acks), 30, "an ack of the second process")
    theirs = [a for a in wire.acks if a.sender_id == "second"]
    assert all((a.chunks_received, a.trained_through) == (1, -1) for a in theirs), theirs
    assert all(a.chunks_received <= 3 for a in wire.acks if a.sender_id == "first")


def test_two_live_processes_sharing_an_actor_id_are_named_in_a_warning(wire, caplog):
    import logging

    with caplog.at_level(logging.INFO, logger="gcrl.learner"):
        for sequence, sender in enumerate(["host-a", "host-b", "host-a"]):
            wire.send(sequence, sender=sender)
        wait_until(lambda: wire.inbox.shared_ids == 1, 30, "the id shared by two processes noticed")
    assert "actor 0 is a new process (host-b, was host-a)" in caplog.text
    assert "two actor processes send as actor 0 (host-a and host-b): give each `gcrl actor` its own --id" \
        in caplog.text


def test_a_chunk_past_a_gap_is_dropped_and_the_acks_ask_for_a_resend_until_it_comes(wire, caplog):
    # A cut link drops what was in flight: chunks 2 and 3 never come, 4 does. Taken in, 4
    # would carry the "done through" mark past 2 and 3 and the actor would forget them.
    import logging

    wire.listen()
    with caplog.at_level(logging.INFO, logger="gcrl.learner"):
        for sequence in (0, 1, 4):
            wire.send(sequence)
        wait_until(lambda: any(a.missing_from == 2 for a in wire.acks), 30, "an ack naming the gap")
        assert wire.inbox.out_of_order == 1 and wire.inbox.received[0] == 2
        assert [c.sequence for c in wire.inbox.take()] == [0, 1]
        assert "actor 0's chunk 4 came before its chunks 2-3, lost on the way" in caplog.text
        seen = len(wire.acks)
        wait_until(lambda: len(wire.acks) >= seen + 2, 30, "two repeats")
        assert all(a.missing_from == 2 for a in wire.acks[seen:]), "the gap is named until it is filled"

        for sequence in (1, 2, 3, 4):  # the actor resends from its oldest held; 1 is a duplicate
            wire.send(sequence)
        wait_until(lambda: wire.inbox.received[0] == 6, 30, "the resent chunks taken in")
        assert [c.sequence for c in wire.inbox.take()] == [1, 2, 3, 4]  # the intake drops the second 1
        filled = len(wire.acks)
        wait_until(lambda: len(wire.acks) >= filled + 2, 30, "acks after the resend")
        assert wire.acks[-1].missing_from == -1 and "resent from its chunk 2: the gap is filled" in caplog.text


def test_a_gap_the_actor_cannot_fill_is_given_up_on_and_said(wire, caplog):
    # An actor that gave a chunk up (chunks_written_off) can never resend it: past
    # gap_give_up_s the inbox takes the next chunk rather than wait for it forever.
    import logging

    wire.listen()
    wire.inbox.gap_give_up_s = 0.0
    with caplog.at_level(logging.INFO, logger="gcrl.learner"):
        for sequence in (0, 2):  # 1 was given up
            wire.send(sequence)
        wait_until(lambda: wire.inbox.out_of_order == 1, 30, "chunk 2 dropped past the gap")
        for sequence in (2, 3):  # the actor resends what it holds from the gap on: chunk 1 never
            wire.send(sequence)
        wait_until(lambda: wire.inbox.received[0] == 3, 30, "the inbox to go on without chunk 1")
    assert [c.sequence for c in wire.inbox.take()] == [0, 2, 3]
    assert "actor 0's chunks from 1 never came" in caplog.text and "going on without them" in caplog.text
    assert wire.inbox.out_of_order == 1

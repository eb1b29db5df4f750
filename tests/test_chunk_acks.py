"""The learner's acks over a real Zenoh session: an actor that missed an ack still learns where
it stands, because the inbox says it again (a lost last ack once held both actors of the
multi-host test paused beside a learner waiting for their chunks)."""

from __future__ import annotations

import time

import numpy as np

from learner.exchange import ChunkInbox
from protocol import keys
from protocol.messages import ChunkAck, TrajectoryChunk

SHAPES = {"proprio": (4,)}
STEPS = 8


def chunk(run_id: str, sequence: int, sender: str = "actor-process") -> TrajectoryChunk:
    zeros = np.zeros(STEPS, np.float32)
    return TrajectoryChunk(
        run_id=run_id, actor_id=0, env_id=0, chunk_index=sequence, actions=np.zeros((STEPS, 2), np.float32),
        log_probs=zeros, values=zeros, rewards=zeros, terminated=np.zeros(STEPS, bool),
        truncated=np.zeros(STEPS, bool), policy_versions=np.zeros(STEPS, np.int64),
        mask_age=np.zeros(STEPS, np.int32), truncation_values=zeros,
        obs={"proprio": np.zeros((STEPS, 4), np.float32)}, sender_id=sender, sequence=sequence,
        to_learner="L1",
    )


def eventually(condition, timeout_s: float = 30.0) -> bool:
    """Poll until true; the timeout only bounds a failure, never a pass."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_an_actor_that_missed_its_acks_gets_them_again_and_a_held_receipt_stays_held(loopback_config,
                                                                                     peer_session):
    run = loopback_config.run.id
    from protocol.session import open_session

    learner = open_session(loopback_config.zenoh)
    actor = peer_session(loopback_config)
    inbox = ChunkInbox(learner, run, backlog_steps=10**6, obs_shapes=SHAPES, action_dim=2, learner_id="L1")
    acks: list[ChunkAck] = []
    sub = None
    try:
        chunks = actor.declare_publisher(keys.trajectories(run, 0))
        assert eventually(lambda: chunks.matching_status.matching)  # the inbox's subscription reached us
        chunks.put(chunk(run, 0).encode())
        assert eventually(lambda: inbox.acked[0] == 1)
        inbox.settle({0: ("actor-process", 0)})  # trained on: the inbox acknowledges it...
        assert eventually(lambda: inbox.done_sent.get(0) == ("actor-process", 0))
        # ...to nobody: the actor's ack subscription comes only now, as if those acks were lost.
        sub = actor.declare_subscriber(keys.chunk_acks(run, 0),
                                       lambda s: acks.append(ChunkAck.decode(s.payload.to_bytes())))
        assert eventually(lambda: bool(acks)), "the acks it missed never came again"
        assert (acks[0].learner_id, acks[0].sender_id, acks[0].trained_through) == ("L1", "actor-process", 0)
        assert acks[0].chunks_received == 1

        # Past the backlog, receipt is held back (the actor must pause): repeats do not give it away.
        inbox.backlog_steps = 0
        chunks.put(chunk(run, 1).encode())
        assert eventually(lambda: inbox.received[0] == 2)
        seen = len(acks)
        assert eventually(lambda: len(acks) >= seen + 2)
        assert all(a.chunks_received == 1 for a in acks), [a.chunks_received for a in acks]
    finally:
        if sub is not None:
            sub.undeclare()
        inbox.close()
        learner.close()


def test_a_restarted_actor_is_counted_from_zero_and_told_nothing_of_its_predecessors_marks(loopback_config,
                                                                                          peer_session):
    run = loopback_config.run.id
    from protocol.session import open_session

    learner = open_session(loopback_config.zenoh)
    actor = peer_session(loopback_config)
    inbox = ChunkInbox(learner, run, backlog_steps=10**6, obs_shapes=SHAPES, action_dim=2, learner_id="L1")
    acks: list[ChunkAck] = []
    sub = actor.declare_subscriber(keys.chunk_acks(run, 0), lambda s: acks.append(ChunkAck.decode(s.payload.to_bytes())))
    try:
        chunks = actor.declare_publisher(keys.trajectories(run, 0))
        assert eventually(lambda: chunks.matching_status.matching)
        for sequence in range(3):
            chunks.put(chunk(run, sequence, sender="first").encode())
        assert eventually(lambda: inbox.acked[0] == 3)
        inbox.settle({0: ("first", 2)})
        assert eventually(lambda: any(a.trained_through == 2 for a in acks))
        # The actor process is restarted: its sends count from 0 again, and so must receipt.
        chunks.put(chunk(run, 0, sender="second").encode())
        assert eventually(lambda: any(a.sender_id == "second" for a in acks))
        theirs = [a for a in acks if a.sender_id == "second"]
        assert all((a.chunks_received, a.trained_through) == (1, -1) for a in theirs), theirs
        assert all(a.chunks_received <= 3 for a in acks if a.sender_id == "first")
    finally:
        sub.undeclare()
        inbox.close()
        learner.close()

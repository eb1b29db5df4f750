"""actors/learner_link.py against a fake Zenoh session whose deliveries the test orders by hand:
one learner restart resends the held chunks once, whichever of its weights and its liveliness
token reaches the actor first, and the same learner back in reach after a cut link still gets
the chunks it did not acknowledge."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import torch
import zenoh

from actors.learner_link import LearnerLink
from protocol import keys
from protocol.messages import ChunkAck, PolicyWeights, TrajectoryChunk
from protocol.policy import state_to_bytes
from testkit.chunks import make_chunk

RUN = "linktest"


def sample(payload: bytes = b"", kind: zenoh.SampleKind = zenoh.SampleKind.PUT) -> SimpleNamespace:
    return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload), kind=kind)


class FakeSession:
    """Records the link's callbacks and sends; answers the ask for the newest weights from
    ``self.latest`` (None: no learner answers)."""

    def __init__(self) -> None:
        self.callbacks: dict[str, object] = {}
        self.sent: list[TrajectoryChunk] = []
        self.latest: PolicyWeights | None = None
        self.latest_asks = 0

    def declare_publisher(self, key: str, **_: object) -> SimpleNamespace:
        return SimpleNamespace(put=lambda payload: self.sent.append(TrajectoryChunk.decode(payload)))

    def declare_subscriber(self, key: str, callback, **_: object) -> SimpleNamespace:
        self.callbacks[key] = callback
        return SimpleNamespace(undeclare=lambda: None)

    def liveliness(self) -> FakeSession:
        return self

    def get(self, key: str, **_: object) -> list[SimpleNamespace]:
        assert key == keys.latest_weights(RUN), key  # check_every_s=0: the link asks for nothing else
        self.latest_asks += 1
        return [] if self.latest is None else [SimpleNamespace(ok=sample(self.latest.encode()))]

    # what the learners do
    def weights(self, learner_id: str, version: int = 0) -> PolicyWeights:
        weights = PolicyWeights(run_id=RUN, version=version, state=state_to_bytes(torch.nn.Linear(1, 1)),
                                learner_id=learner_id)
        self.latest = weights
        return weights

    def publish(self, weights: PolicyWeights) -> None:
        self.callbacks[keys.weights(RUN)](sample(weights.encode()))

    def token(self, present: bool) -> None:
        kind = zenoh.SampleKind.PUT if present else zenoh.SampleKind.DELETE
        self.callbacks[keys.liveliness(RUN, "learner", "*")](sample(kind=kind))

    def ack(self, learner_id: str, received: int) -> None:
        ack = ChunkAck(actor_id=0, chunks_received=received, policy_version=0, learner_id=learner_id)
        self.callbacks[keys.chunk_acks(RUN, 0)](sample(ack.encode()))


def chunk() -> TrajectoryChunk:
    return make_chunk(1, action_dim=1, run_id=RUN, obs={})


def poll(session: FakeSession, link: LearnerLink) -> None:
    """The actor's loop (swap_weights every step, must_pause asks unacknowledged) until the link
    has asked once more for the newest weights: the liveliness path has had its look (it asks at
    most every 0.5 s, so this waits up to that long; the deadline is generous)."""
    asks, deadline = session.latest_asks, time.monotonic() + 30.0
    while session.latest_asks == asks:
        assert time.monotonic() < deadline, "the link never asked for the learner's weights"
        link.swap_weights()
        link.unacknowledged()
        time.sleep(0.01)
    link.swap_weights()
    link.unacknowledged()


def started_link() -> tuple[FakeSession, LearnerLink]:
    """A link acting on learner L1's weights, with two chunks sent and taken in, none trained on."""
    session = FakeSession()
    link = LearnerLink(session, RUN, 0, "actor0", torch.nn.Linear(1, 1), lambda what: None, check_every_s=0.0)
    session.token(True)  # the liveliness subscription's history: L1 is up
    session.weights("L1")
    assert link.fetch_initial_weights(threading.Event(), lambda waited_s: None, timeout_s=10)
    link.send(chunk())
    link.send(chunk())
    session.ack("L1", received=2)
    assert link.unacknowledged() == 0 and len(session.sent) == 2
    return session, link


def to(session: FakeSession, learner_id: str) -> list[int]:
    return [c.sequence for c in session.sent if c.to_learner == learner_id]


def test_a_restarted_learner_whose_weights_come_before_its_token_gets_one_resend():
    # The learner publishes its first weights, then declares its token: the actor may swap to
    # the new learner (and resend) before the token's return tells it the learner is back.
    session, link = started_link()
    session.token(False)  # L1 is SIGKILLed
    session.publish(session.weights("L2"))
    assert link.swap_weights() and link.learner_restarts == 1
    assert to(session, "L2") == [0, 1]
    session.token(True)  # L2's token
    poll(session, link)
    assert to(session, "L2") == [0, 1], "the token's return resent what the restart had just resent"
    assert link.chunks_resent == 2


def test_a_restarted_learner_whose_token_comes_before_its_weights_gets_one_resend():
    # The weights' publication missed the actor: the liveliness path finds the new learner by
    # asking and hands it to swap_weights, which resends.
    session, link = started_link()
    session.token(False)
    session.weights("L2")  # answered when asked, never published to this actor
    session.token(True)
    poll(session, link)
    assert link.learner_id == "L2" and to(session, "L2") == [0, 1]
    for _ in range(3):  # the actor's loop goes on
        link.swap_weights()
        link.unacknowledged()
    assert to(session, "L2") == [0, 1] and link.chunks_resent == 2


def test_the_same_learner_back_after_a_cut_gets_what_it_did_not_acknowledge():
    session, link = started_link()
    session.token(False)  # the link is cut: the chunk sent meanwhile goes nowhere
    link.send(chunk())
    session.token(True)
    poll(session, link)
    assert to(session, "L1") == [0, 1, 2, 2] and link.chunks_resent == 1


def test_a_cut_after_a_restart_still_resends_to_the_new_learner():
    session, link = started_link()
    session.token(False)
    session.publish(session.weights("L2"))
    assert link.swap_weights()
    session.token(True)
    poll(session, link)
    session.ack("L2", received=2)
    session.token(False)  # now L2's link is cut
    link.send(chunk())
    session.token(True)
    poll(session, link)
    assert to(session, "L2") == [0, 1, 2, 2] and link.chunks_resent == 3


def test_a_restarted_actor_takes_no_count_of_its_predecessors_and_still_resends_after_a_cut():
    session, link = started_link()
    # The learner's acks of this actor id's earlier process (it counted 50 of those chunks),
    # still in flight or repeated: they are not about our sends.
    old = ChunkAck(actor_id=0, chunks_received=50, policy_version=0, learner_id="L1", sender_id="dead-process",
                   trained_through=49)
    session.callbacks[keys.chunk_acks(RUN, 0)](sample(old.encode()))
    session.token(False)  # the link is cut: the chunk sent meanwhile goes nowhere
    link.send(chunk())
    assert link.unacknowledged() == 1 and len(link._held) == 3
    session.token(True)
    poll(session, link)
    assert to(session, "L1") == [0, 1, 2, 2] and link.chunks_resent == 1
    # Our own process's ack counts, and forgets what is done.
    mine = ChunkAck(actor_id=0, chunks_received=3, policy_version=0, learner_id="L1", sender_id=link.sender_id,
                    trained_through=1)
    session.callbacks[keys.chunk_acks(RUN, 0)](sample(mine.encode()))
    assert link.unacknowledged() == 0 and [h.chunk.sequence for h in link._held] == [2]


def actor_token(name: str, present: bool = True) -> SimpleNamespace:
    kind = zenoh.SampleKind.PUT if present else zenoh.SampleKind.DELETE
    return SimpleNamespace(kind=kind, key_expr=keys.liveliness(RUN, "actor", name))


def test_the_holding_bound_follows_the_actors_alive_not_the_configured_count():
    from actors.learner_link import held_chunks_bound

    def held_for(actors: int) -> int:  # 1024 steps a batch, chunks of 32
        return held_chunks_bound(4, steps_per_update=1024, chunk_steps=32, actors=actors)

    session = FakeSession()
    configured = held_for(8)  # actors.count = 8, as a multi-host config says, while only we run
    link = LearnerLink(session, RUN, 0, "actor0", torch.nn.Linear(1, 1), lambda what: None, check_every_s=0.0,
                       max_held=configured, held_for=held_for)
    alive = session.callbacks[keys.liveliness(RUN, "actor", "*")]
    assert link.max_held == configured == 14, "nothing known yet: the configured count"
    alive(actor_token("actor0"))
    # Alone, we must be able to hold two batches (64 chunks) beyond flow control: 14 held
    # less than one, and the learner would wait for more while we waited for it to train.
    assert link.max_held == held_for(1) == 70 and 70 * 32 >= 2 * 1024
    session.token(True)
    session.weights("L1")
    assert link.fetch_initial_weights(threading.Event(), lambda waited_s: None, timeout_s=10)
    for n in range(40):
        link.send(chunk())
        session.ack("L1", received=n + 1)
        assert not link.must_pause(4)
    for i in range(1, 8):
        alive(actor_token(f"actor{i}"))
    assert link.max_held == configured and link.must_pause(4), "eight alive: back to the smaller share"
    link.send(chunk())  # more than twice the new bound held: still within what we held for one
    assert link.chunks_written_off == 0 and len(link._held) == 41
    alive(actor_token("actor7", present=False))
    assert link.max_held == held_for(7) and link.figures()["chunks_held_bound"] == held_for(7)


def test_a_pause_is_explained_in_words():
    session, link = started_link()
    link.send(chunk())
    assert link.describe_flow(4) == ("1 chunks unacknowledged (flow control allows 4), 3 held untrained (bound 64); "
                                     "the learner's acks name version 0, ours is 0")


def test_chunks_the_learner_never_got_are_resent_from_the_gap_it_names_and_not_forgotten():
    session, link = started_link()  # chunks 0 and 1 sent and taken in
    for _ in range(3):
        link.send(chunk())  # 2, 3 and 4: 2 and 3 lost on the way, 4 dropped by the learner
    gap = ChunkAck(actor_id=0, chunks_received=2, policy_version=0, learner_id="L1", sender_id=link.sender_id,
                   trained_through=1, missing_from=2)
    session.callbacks[keys.chunk_acks(RUN, 0)](sample(gap.encode()))
    assert link.unacknowledged() == 3, "the three sends the learner never counted, now resent"
    assert to(session, "L1") == [0, 1, 2, 3, 4, 2, 3, 4] and link.chunks_resent == 3
    assert [h.chunk.sequence for h in link._held] == [2, 3, 4]
    session.callbacks[keys.chunk_acks(RUN, 0)](sample(gap.encode()))  # the learner's repeat, before the resend
    link.unacknowledged()
    assert len(session.sent) == 8, "a repeated ack of the same gap resends nothing at once"
    # Trained on at last: done through 4, nothing missing; the link forgets them.
    done = ChunkAck(actor_id=0, chunks_received=5, policy_version=0, learner_id="L1", sender_id=link.sender_id,
                    trained_through=4)
    session.callbacks[keys.chunk_acks(RUN, 0)](sample(done.encode()))
    assert link.unacknowledged() == 0 and not link._held

"""protocol/weights_answer.py over real Zenoh sessions on loopback: an asker gets the payload last
set for its run, nothing for a run not set yet, and nothing when it already holds the newest
version; each query is answered or dropped at once, so no asker waits out its timeout."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest

from protocol import keys
from protocol.session import open_session
from protocol.weights_answer import LatestWeights
from testkit.loopback import peer_of, private_config
from testkit.poll import wait_until

ASK_TIMEOUT_S = 60.0  # far past the waits below: an asker that got its answer never waits this out


@pytest.fixture
def two_sessions() -> Iterator[tuple[object, object, str]]:
    config = private_config()
    learner_side = open_session(config.zenoh)
    asker = open_session(peer_of(config))
    try:
        yield learner_side, asker, config.run.id
    finally:
        asker.close()
        learner_side.close()


def ask(session: object, selector: str) -> list[bytes]:
    """The payloads of every reply; the call returns when the query is finished (answered or dropped)."""
    replies = session.get(selector, timeout=ASK_TIMEOUT_S)  # type: ignore[attr-defined]
    return [reply.ok.payload.to_bytes() for reply in replies if reply.ok is not None]


def ask_in_thread(session: object, selector: str) -> tuple[threading.Thread, list[list[bytes]]]:
    got: list[list[bytes]] = []
    thread = threading.Thread(target=lambda: got.append(ask(session, selector)), daemon=True)
    thread.start()
    return thread, got


def test_askers_get_the_last_payload_of_their_run_and_nothing_before_it_is_set(two_sessions) -> None:
    learner_side, asker, run = two_sessions
    other = f"{run}x"
    answer = LatestWeights(learner_side, [run, other])
    try:
        answer.set(run, b"version 1", 1)
        wait_until(lambda: ask(asker, keys.latest_weights(run)) == [b"version 1"], 20, "the first answer")
        answer.set(run, b"version 2", 2)
        assert ask(asker, keys.latest_weights(run)) == [b"version 2"]
        # The other run's queryable came with this one's; it has nothing to give yet. The query
        # still ends now: an asker waiting out its whole timeout would hang the join below.
        thread, got = ask_in_thread(asker, keys.latest_weights(other))
        thread.join(ASK_TIMEOUT_S / 3)
        assert not thread.is_alive() and got == [[]]
    finally:
        answer.close()


def test_an_asker_that_holds_the_newest_version_gets_no_reply(two_sessions) -> None:
    learner_side, asker, run = two_sessions

    def holds_newest(parameters: object, version: int) -> bool:
        return int(parameters.get("after")) >= version  # type: ignore[attr-defined]

    answer = LatestWeights(learner_side, [run], skip=holds_newest)
    try:
        answer.set(run, b"version 3", 3)
        wait_until(lambda: ask(asker, keys.newer_weights(run, "L", 2)) == [b"version 3"], 20, "the answer to version 2")
        thread, got = ask_in_thread(asker, keys.newer_weights(run, "L", 3))
        thread.join(ASK_TIMEOUT_S / 3)
        assert not thread.is_alive() and got == [[]]
    finally:
        answer.close()

"""The detector service over real Zenoh sessions on loopback, with the actors' client."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import threading
import time
import uuid

import numpy as np
import pytest

from actors.masks.client import MaskClient, reply_to_mask, wait_for_service
from detector_service import service
from detector_service.backends.noisy_oracle import NoisyOracleBackend
from protocol import keys
from protocol.codec import frame_batch, split_batch
from protocol.config import DetectorConfig, RunConfig, SystemConfig, ZenohConfig
from protocol.masks import boxes_to_mask
from protocol.messages import Control, MaskReply, MaskRequest, Stats
from protocol.session import free_port, open_session

GOAL = np.array([40, 50, 120, 150], np.float32)
OTHERS = np.array([[150, 20, 190, 60], [5, 160, 60, 199]], np.float32)


def make_config(**detector) -> SystemConfig:
    port = free_port()
    detector.setdefault("stats_interval_s", 0.3)
    return SystemConfig(
        run=RunConfig(id=f"t{uuid.uuid4().hex[:10]}", log_level="WARNING"),
        zenoh=ZenohConfig(listen=[f"tcp/127.0.0.1:{port}"], gossip_scouting=False),
        detector=DetectorConfig(**detector),
    )


def client_session(config: SystemConfig):
    return open_session(ZenohConfig(connect=config.zenoh.listen, listen=[], gossip_scouting=False))


def request(config: SystemConfig, request_id: int, env_id: int = 0, prompt: str = "apple") -> MaskRequest:
    frame = np.full((200, 200, 3), 90, np.uint8)
    return MaskRequest(
        run_id=config.run.id, actor_id=0, env_id=env_id, request_id=request_id, prompt=prompt, frame=frame,
        gt_boxes=np.vstack([GOAL, OTHERS]), gt_labels=["apple", "cup", "banana"], n_objects=3,
    )


@contextlib.contextmanager
def serving(config: SystemConfig):
    """The service in a thread of this process, and a client session connected to it."""
    stop = threading.Event()
    codes: list[int] = []
    thread = threading.Thread(target=lambda: codes.append(service.main(config, stop)), daemon=True)
    thread.start()
    session = client_session(config)
    try:
        assert wait_for_service(session, config.run.id, timeout_s=10), "the detector never came up"
        yield session
    finally:
        stop.set()
        thread.join(10)
        session.close()
    assert not thread.is_alive(), "the service did not stop within 10 s"
    assert codes == [0]


def ask(session, config: SystemConfig, payload: bytes) -> MaskReply:
    replies = [r for r in session.get(keys.mask_requests(config.run.id), payload=payload, timeout=5.0)]
    assert len(replies) == 1 and replies[0].ok is not None
    return MaskReply.decode(replies[0].ok.payload.to_bytes())


def test_oracle_round_trip_gives_the_goal_box_and_its_mask():
    config = make_config(backend="oracle")
    with serving(config) as session:
        client = MaskClient(session, config.run.id, timeout_s=5.0, frame_encoding="jpeg")
        client.request(3, request(config, 7, env_id=3))
        reply = client.wait(3, 5.0)
        assert reply is not None and reply.ok, reply
        assert (reply.request_id, reply.env_id, reply.backend) == (7, 3, "oracle")
        np.testing.assert_array_equal(reply.chosen_boxes(), GOAL[None])
        assert reply.frame_size == [200, 200]
        mask = reply_to_mask(reply, 100)  # policy image half the frame's size
        np.testing.assert_array_equal(mask, boxes_to_mask(GOAL[None] / 2, (100, 100)))
        assert not client.in_flight(3)
        # a goal the simulator reports out of view: an answer with no box, an empty mask
        unseen = request(config, 8, prompt="donut")
        client.request(3, unseen)
        reply = client.wait(3, 5.0)
        assert reply.ok and reply.chosen == [] and reply_to_mask(reply, 100).sum() == 0


def test_an_actors_requests_for_all_its_envs_go_in_one_query_and_each_gets_its_answer():
    config = make_config(backend="oracle")
    with serving(config) as session:
        # the wire: one query, one reply holding every request's answer in order
        batch = [request(config, 20 + env, env_id=env, prompt=prompt) for env, prompt in enumerate(["apple", "cup", "donut"])]
        replies = [r for r in session.get(keys.mask_requests(config.run.id), timeout=5.0,
                                          payload=frame_batch([r.encode() for r in batch]))]
        assert len(replies) == 1 and replies[0].ok is not None
        answers = [MaskReply.decode(p) for p in split_batch(replies[0].ok.payload.to_bytes())]
        assert [(a.request_id, a.env_id) for a in answers] == [(20, 0), (21, 1), (22, 2)]
        np.testing.assert_array_equal(answers[0].chosen_boxes(), GOAL[None])
        np.testing.assert_array_equal(answers[1].chosen_boxes(), OTHERS[:1])
        assert answers[2].ok and answers[2].chosen == []  # the donut is not in view
        # a batch that does not decode: one refusal, which the client gives every request
        broken = ask(session, config, frame_batch([batch[0].encode(), b"GCRL-not-a-message"]))
        assert not broken.ok and broken.error_kind == "bad_request"

        client = MaskClient(session, config.run.id, timeout_s=5.0)
        client.request_many([(env, request(config, 30 + env, env_id=env)) for env in range(4)])
        for env in range(4):
            reply = client.wait(env, 5.0)
            assert reply is not None and reply.ok and (reply.request_id, reply.env_id) == (30 + env, env)
        assert client.stats()["mask_sent"] == client.stats()["mask_ok"] == 4
        with pytest.raises(ValueError, match="already in flight"):
            client.request_many([(0, request(config, 40)), (1, request(config, 40, env_id=1))])


def test_a_refused_batch_refuses_each_of_its_requests_once():
    config = make_config(backend="oracle")
    with serving(config) as session:
        client = MaskClient(session, config.run.id, timeout_s=5.0)
        batch = [request(config, 50 + env, env_id=env) for env in range(3)]
        batch[1].prompt = " "  # fails MaskRequest.validate: the whole query does not decode
        client.request_many([(env, r) for env, r in enumerate(batch)])
        replies = [client.wait(env, 5.0) for env in range(3)]
        assert all(r is not None and not r.ok and r.error_kind == "bad_request" for r in replies)
        assert [(r.request_id, r.env_id) for r in replies] == [(50, 0), (51, 1), (52, 2)]
        assert client.stats()["mask_bad_request"] == 3 and client.poll() == []


def test_noisy_oracle_jitters_confuses_and_costs_time():
    config = make_config(backend="noisy_oracle", miss_prob=0.0, confusion_prob_per_distractor=0.0,
                         jitter_frac=0.05, latency_ms=40.0)
    with serving(config) as session:
        reply = ask(session, config, request(config, 1).encode())
        assert reply.ok and reply.backend == "noisy_oracle" and reply.inference_ms >= 40.0
        box = reply.chosen_boxes()[0]
        assert np.abs(box - GOAL).max() < 0.5 * (GOAL[2] - GOAL[0]) and not np.array_equal(box, GOAL)
    # with certain confusion, the returned box is one of the distractors
    config = make_config(backend="noisy_oracle", miss_prob=0.0, confusion_prob_per_distractor=1.0,
                         jitter_frac=0.0)
    with serving(config) as session:
        boxes = [ask(session, config, request(config, i).encode()).chosen_boxes()[0] for i in range(6)]
        assert all(any(np.array_equal(b, o) for o in OTHERS) for b in boxes)
    config = make_config(backend="noisy_oracle", miss_prob=1.0)
    with serving(config) as session:
        reply = ask(session, config, request(config, 1).encode())
        assert reply.ok and len(reply.boxes) == 0


def test_noisy_oracle_errors_belong_to_the_request_not_to_its_batch():
    """Evaluations with detector masks replay: a request's errors do not depend on arrival order."""
    config = make_config(backend="noisy_oracle", miss_prob=0.3, confusion_prob_per_distractor=0.2, jitter_frac=0.1)
    backend = NoisyOracleBackend(config.detector)
    requests = [request(config, i, env_id=i % 3) for i in range(40)]
    alone = [backend.detect([r])[0] for r in requests]
    batched = backend.detect(list(reversed(requests)))[::-1]
    for a, b in zip(alone, batched):
        np.testing.assert_array_equal(a.boxes, b.boxes)
    assert len({d.boxes.tobytes() for d in alone}) > 10, "every request got the same error"
    other_seed = NoisyOracleBackend(DetectorConfig(**{**config.detector.__dict__, "seed": 1}))
    assert any(not np.array_equal(a.boxes, b.boxes) for a, b in zip(alone, other_seed.detect(requests)))


def test_concurrent_clients_are_batched():
    config = make_config(backend="noisy_oracle", miss_prob=0, confusion_prob_per_distractor=0, jitter_frac=0,
                         latency_ms=30.0, max_batch=16, max_wait_ms=20.0, stats_interval_s=0.2)
    with serving(config) as session:
        stats: list[Stats] = []
        sub = session.declare_subscriber(
            keys.stats(config.run.id, "detector", "detector"),
            lambda s: stats.append(Stats.decode(s.payload.to_bytes())),
        )
        sessions = [client_session(config) for _ in range(3)]
        try:
            clients = [MaskClient(s, config.run.id, timeout_s=5.0, frame_encoding="raw") for s in sessions]
            for round_ in range(3):
                for c, client in enumerate(clients):
                    for env in range(4):
                        client.request(env, request(config, round_ * 100 + c * 10 + env, env_id=env))
                replies = []
                give_up = time.monotonic() + 10
                while len(replies) < 12 and time.monotonic() < give_up:
                    replies += [r for client in clients for _, r in client.poll()]
                    time.sleep(0.01)
                assert len(replies) == 12 and all(r.ok for r in replies)
            assert np.mean([r.batch_size for r in replies]) > 1
            # Until the service's stats have counted all 36 (a stats interval on a loaded machine
            # may come late): the bound only limits a failure.
            give_up = time.monotonic() + 10
            while sum(s.figures["served"] for s in list(stats)) < 36 and time.monotonic() < give_up:
                time.sleep(0.05)
        finally:
            sub.undeclare()
            for s in sessions:
                s.close()
    served = sum(s.figures["served"] for s in stats)
    batches = sum(s.figures["batches"] for s in stats)
    assert served == 36 and served / batches > 1
    last = stats[-1].figures
    for name in ("requests_per_s", "batch_mean", "queue_depth", "latency_p50_ms", "latency_p95_ms",
                 "latency_p99_ms", "batch_hist_1", "batch_hist_8_15", "errors_bad_request"):
        assert name in last
    assert sum(s.figures["latency_p99_ms"] for s in stats) > 30  # the backend's own 30 ms


def test_malformed_request_gets_an_error_and_the_next_one_is_served():
    config = make_config(backend="oracle")
    with serving(config) as session:
        bad = ask(session, config, b"\x00 not a message")
        assert not bad.ok and bad.error_kind == "bad_request" and "not a gcrl message" in bad.error
        wrong_kind = ask(session, config, Control(command="stop").encode())
        assert wrong_kind.error_kind == "bad_request" and "expected a MaskRequest" in wrong_kind.error
        good = ask(session, config, request(config, 2).encode("png"))
        assert good.ok and good.request_id == 2


def test_requests_past_their_deadline_are_refused_not_run():
    config = make_config(backend="noisy_oracle", latency_ms=300.0, max_batch=1, deadline_ms=100.0)
    with serving(config) as session:
        client = MaskClient(session, config.run.id, timeout_s=5.0, frame_encoding="raw")
        for env in range(3):
            client.request(env, request(config, env, env_id=env))
        replies = {env: client.wait(env, 5.0) for env in range(3)}
    kinds = sorted(r.error_kind or "ok" for r in replies.values())
    assert kinds == ["deadline", "deadline", "ok"], kinds
    refused = [r for r in replies.values() if not r.ok]
    assert all("deadline_ms" in r.error and r.request_id in (0, 1, 2) for r in refused)


def test_a_full_queue_refuses_with_overloaded():
    config = make_config(backend="noisy_oracle", latency_ms=200.0, max_batch=1, queue_size=1)
    with serving(config) as session:
        client = MaskClient(session, config.run.id, timeout_s=5.0, frame_encoding="raw")
        for env in range(5):
            client.request(env, request(config, env, env_id=env))
        kinds = [client.wait(env, 5.0).error_kind or "ok" for env in range(5)]
    assert kinds.count("overloaded") >= 2 and kinds.count("ok") >= 2, kinds


def test_client_never_hangs_without_a_service_or_on_a_slow_one():
    config = make_config(backend="noisy_oracle", latency_ms=800.0)
    session = client_session(config)
    try:
        client = MaskClient(session, config.run.id, timeout_s=0.3, frame_encoding="raw")
        started = time.monotonic()
        client.request(0, request(config, 1))
        assert time.monotonic() - started < 0.2  # request() does not wait for anything
        reply = client.wait(0, 2.0)
        assert reply is not None and reply.error_kind == "no_service"
    finally:
        session.close()
    with serving(config) as session:
        client = MaskClient(session, config.run.id, timeout_s=0.3, frame_encoding="raw")
        client.request(0, request(config, 2))
        assert client.in_flight(0) and client.poll() == []
        started = time.monotonic()
        reply = client.wait(0, 3.0)
        assert time.monotonic() - started < 1.5
        assert reply is not None and reply.error_kind == "timeout" and client.timeouts == 1
        assert client.wait(0, 0.1) is None  # nothing else for env 0, and wait still returns


def test_stop_control_ends_the_service():
    config = make_config(backend="oracle")
    stop = threading.Event()
    thread = threading.Thread(target=service.main, args=(config, stop), daemon=True)
    thread.start()
    session = client_session(config)
    try:
        assert wait_for_service(session, config.run.id, timeout_s=10)
        session.put(keys.control(config.run.id), Control(command="stop", reason="test").encode())
        thread.join(5)
        assert not thread.is_alive()
    finally:
        stop.set()
        session.close()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_shuts_the_process_down_cleanly_and_quickly(sig):
    config = make_config(backend="noisy_oracle", latency_ms=50.0)
    process = mp.get_context("spawn").Process(target=service.main, args=(config,))
    process.start()
    session = client_session(config)
    try:
        assert wait_for_service(session, config.run.id, timeout_s=30), "the detector process never came up"
        client = MaskClient(session, config.run.id, timeout_s=5.0, frame_encoding="raw")
        for env in range(4):  # keep it busy while the signal arrives
            client.request(env, request(config, env, env_id=env))
        time.sleep(0.02)
        started = time.monotonic()
        os.kill(process.pid, sig)
        process.join(10)
        assert process.exitcode == 0, f"exit code {process.exitcode}"
        assert time.monotonic() - started < 5
        # every request got an answer (served, or refused for the shutdown), none hangs
        replies = [client.wait(env, 3.0) for env in range(4)]
        assert all(r is not None and (r.ok or r.error_kind in ("shutdown", "no_service")) for r in replies)
        assert not wait_for_service(session, config.run.id, timeout_s=0.5)  # its token is gone
    finally:
        if process.is_alive():
            process.kill()
            process.join()
        session.close()


# ---- the batching queue on its own -------------------------------------------------------


class Clock:
    """The batcher's clock, moved by the test: what it decides depends on no machine's speed."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_batcher_releases_full_batches_at_once_and_partial_ones_after_max_wait():
    from detector_service.batcher import Batcher

    clock = Clock()
    batcher = Batcher(max_batch=4, max_wait_s=0.2, capacity=10, clock=clock)
    for i in range(6):
        assert batcher.put(i)
    # timeout 0: what take() returns without any time passing
    assert [p.item for p in batcher.take(timeout_s=0).ready] == [0, 1, 2, 3]  # full: no waiting
    clock.now += 0.19
    assert not batcher.take(timeout_s=0)  # the partial batch is not due yet
    clock.now += 0.01
    assert [p.item for p in batcher.take(timeout_s=0).ready] == [4, 5]  # max_wait from the first
    assert not batcher.take(timeout_s=0)  # nothing queued: an empty batch at the timeout


def test_batcher_bounds_the_queue_expires_old_requests_and_closes():
    from detector_service.batcher import Batcher

    clock = Clock()
    batcher = Batcher(max_batch=8, max_wait_s=0.0, capacity=3, deadline_s=0.1, clock=clock)
    assert [batcher.put(i) for i in range(5)] == [True, True, True, False, False]
    clock.now += 0.15
    batcher.put("late")  # refused: the queue is still full of the expired three
    batch = batcher.take(timeout_s=1)
    assert [p.item for p in batch.expired] == [0, 1, 2] and batch.ready == []
    assert batcher.put("fresh")
    assert [p.item for p in batcher.take(timeout_s=1).ready] == ["fresh"]
    batcher.put("left")
    assert [p.item for p in batcher.close()] == ["left"]
    assert not batcher.put("after close") and not batcher.take(timeout_s=1)


def test_batcher_gathering_releases_once_every_expected_source_is_queued_and_forgets_the_silent():
    from detector_service.batcher import Batcher

    clock = Clock()
    batcher = Batcher(max_batch=16, max_wait_s=0.06, capacity=32, clock=clock, gather=True)
    batcher.put("a0", source="a")
    assert [p.item for p in batcher.take(timeout_s=0).ready] == ["a0"]  # the only source known: nobody to wait for
    batcher.put("b0", source="b")
    assert not batcher.take(timeout_s=0)  # a is expected back (its reply just went): wait for it
    batcher.put("a1", source="a")
    assert [p.item for p in batcher.take(timeout_s=0).ready] == ["b0", "a1"]  # everyone in: no waiting out max_wait
    # b falls silent (its actor died): a's batches wait max_wait for it, twice, then b is forgotten
    for n in range(2):
        batcher.put(f"a{n + 2}", source="a")
        assert not batcher.take(timeout_s=0)
        clock.now += 0.06
        assert [p.item for p in batcher.take(timeout_s=0).ready] == [f"a{n + 2}"]
    assert batcher.expected_sources == 1
    batcher.put("a4", source="a")
    assert [p.item for p in batcher.take(timeout_s=0).ready] == ["a4"]  # at once


def test_batcher_gathering_waits_for_every_env_of_every_actor_that_was_answered():
    from detector_service.batcher import Batcher

    clock = Clock()
    batcher = Batcher(max_batch=16, max_wait_s=0.06, capacity=32, clock=clock, gather=True)
    sources = [(actor, env) for actor in (0, 1) for env in (0, 1)]
    for source in sources:
        batcher.put(source, source=source)
    clock.now += 0.06
    assert len(batcher.take(timeout_s=0).ready) == 4  # the first time: nobody is known yet
    for source in sources[:3]:  # the next step's requests come in one by one
        batcher.put(source, source=source)
        assert not batcher.take(timeout_s=0)  # someone answered is still to come
    batcher.put(sources[3], source=sources[3])
    assert [p.item for p in batcher.take(timeout_s=0).ready] == sources  # all four: at once


def test_batcher_gathering_does_not_wait_for_a_group_that_still_has_requests_queued():
    from detector_service.batcher import Batcher

    # One actor's three envs, two to a batch: the third is queued, and the first two (its
    # actor waits for all three answers, as 'block' does) will not ask again before it is answered.
    clock = Clock()
    batcher = Batcher(max_batch=2, max_wait_s=0.06, capacity=32, clock=clock, gather=True)
    for env in range(3):
        batcher.put(f"a{env}", source=(0, env))
    assert [p.item for p in batcher.take(timeout_s=0).ready] == ["a0", "a1"]  # full
    assert [p.item for p in batcher.take(timeout_s=0).ready] == ["a2"]  # at once: nobody else can come
    for env in range(3):  # the next step: all three again, and a second actor appears
        batcher.put(f"a{env}'", source=(0, env))
    batcher.put("b0", source=(1, 0))
    assert [p.item for p in batcher.take(timeout_s=0).ready] == ["a0'", "a1'"]
    assert [p.item for p in batcher.take(timeout_s=0).ready] == ["a2'", "b0"]
    batcher.put("b0'", source=(1, 0))
    assert not batcher.take(timeout_s=0)  # actor 0 has nothing queued: its envs are expected back


def test_batcher_without_gathering_waits_out_max_wait_as_before():
    from detector_service.batcher import Batcher

    clock = Clock()
    batcher = Batcher(max_batch=16, max_wait_s=0.06, capacity=32, clock=clock)
    batcher.put("a0", source="a")
    assert not batcher.take(timeout_s=0)
    clock.now += 0.06
    assert [p.item for p in batcher.take(timeout_s=0).ready] == ["a0"]

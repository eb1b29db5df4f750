"""Several detector services serving one run: actors spread requests over the live ones."""

from __future__ import annotations

from test_detector_service import make_config, request

from actors.masks.client import MaskClient
from protocol import keys
from protocol.config import ZenohConfig
from protocol.messages import Stats
from protocol.session import open_session
from testkit.loopback import threaded_detector
from testkit.poll import eventually


def answered(client: MaskClient, n: int) -> list:
    replies: list = []
    eventually(lambda: len(replies.extend(r for _, r in client.poll()) or replies) >= n)
    return replies


def test_requests_spread_over_live_replicas_and_a_stopped_one_leaves_the_spread():
    config = make_config(backend="noisy_oracle", miss_prob=0, confusion_prob_per_distractor=0, jitter_frac=0,
                         latency_ms=20.0, max_batch=4, stats_interval_s=0.2)
    with threaded_detector(config, "det_a", own_port=True) as (a, _), \
            threaded_detector(config, "det_b", own_port=True) as (b, stop_b):
        session = open_session(ZenohConfig(connect=[*a.zenoh.listen, *b.zenoh.listen], listen=[], gossip_scouting=False))
        served: dict[str, float] = {"det_a": 0.0, "det_b": 0.0}
        subs = [session.declare_subscriber(keys.stats(config.run.id, "detector", name),
                                           lambda s, name=name: served.__setitem__(
                                               name, served[name] + Stats.decode(s.payload.to_bytes()).figures["served"]))
                for name in served]
        try:
            client = MaskClient(session, config.run.id, timeout_s=5.0, frame_encoding="raw")
            assert eventually(lambda: client.replicas == ["det_a", "det_b"]), client.replicas
            for round_ in range(6):  # 4 envs a round, each with one request in flight
                for env in range(4):
                    client.request(env, request(config, round_ * 10 + env, env_id=env))
                replies = answered(client, 4)
                assert len(replies) == 4 and all(r.ok for r in replies), [r.error for r in replies]
            assert eventually(lambda: sum(served.values()) >= 24)
            assert served["det_a"] == served["det_b"] == 12, served  # least in flight, ties in turn

            stop_b.set()  # replica b withdraws its token and stops: it leaves the spread
            assert eventually(lambda: client.replicas == ["det_a"]), client.replicas
            before = dict(served)
            for env in range(4):
                client.request(env, request(config, 100 + env, env_id=env))
            replies = answered(client, 4)
            assert len(replies) == 4 and all(r.ok for r in replies), [r.error for r in replies]
            assert eventually(lambda: served["det_a"] - before["det_a"] >= 4)
            assert served["det_b"] == before["det_b"]
            assert client.stats()["mask_replicas"] == 1.0
        finally:
            for sub in subs:
                sub.undeclare()
            session.close()

"""Shared policy inference (``actors.inference = "service"``) on real Zenoh and real processes:
its answers are the policy's own, it follows the learner's weights, a launch trains through it,
and an actor whose service stops answering says so and goes on when it is back."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import re
import signal
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from actors.policy_client import InferenceClient
from inference_service import service
from inference_service.service import FORGET_AFTER, Gatherer, Pending
from learner.exchange import WeightsServer
from protocol import keys
from protocol.config import EnvConfig, InferenceConfig, LearnerConfig
from protocol.config_loading import ConfigError, load_config, with_settings
from protocol.messages import ActRequest, TrajectoryChunk
from protocol.policy import build_policy
from protocol.session import LiveTokens, open_session
from protocol.spaces import action_dim, observation_shapes
from testkit.chunks import random_obs
from testkit.launching import Run
from testkit.loopback import peer_of, private_config
from testkit.poll import eventually, wait_until

ENV = EnvConfig(image_size=36, n_objects=2, control="ee_delta")
LEARNER = LearnerConfig(hidden=32)


def _config():
    config = private_config(env=ENV, learner=LEARNER, inference=InferenceConfig(device="cpu", weights_check_s=0.5))
    return with_settings(config, {"actors.inference": "service"})


def _policy(seed: int):
    torch.manual_seed(seed)
    return build_policy(observation_shapes(ENV), action_dim(ENV), LEARNER).eval()


@contextlib.contextmanager
def _service(config, name: str = "inference"):
    """The inference service in a thread, connected to the test's hub (so it can stop and come back)."""
    stop = threading.Event()
    thread = threading.Thread(target=service.main, args=(dataclasses.replace(config, zenoh=peer_of(config)), stop),
                              kwargs={"name": name}, daemon=True)
    thread.start()
    try:
        yield stop
    finally:
        stop.set()
        thread.join(15)


def test_service_mode_without_services_is_refused_naming_what_to_change():
    with pytest.raises(ConfigError, match=r"inference.replicas = 0.*set inference.replicas to 1 or more, or "
                                          r"actors.inference = 'local'"):
        load_config(type(_config()), overrides=["actors.inference='service'", "inference.replicas=0"])


def _pending(actor: int, observations: int) -> Pending:
    obs = {"proprio": np.zeros((observations, 3), np.float32)}
    return Pending(None, 0.0, ActRequest(run_id="r", actor_id=actor, request_id=1, obs=obs))


def test_a_batch_goes_when_every_actor_expected_is_in_or_it_is_full():
    gatherer = Gatherer(max_batch=8, max_wait_s=1.0)
    first = [_pending(0, 2)]
    assert gatherer.full(first), "nobody expected yet: no reason to wait"
    gatherer.released([_pending(0, 2), _pending(1, 2)])
    assert not gatherer.full(first), "actor 1 was in the last batch: wait for it"
    assert gatherer.full(first + [_pending(1, 2)])
    assert not gatherer.fits([_pending(0, 4), _pending(1, 3)], _pending(2, 2)), "past max_batch observations"
    assert gatherer.fits([], _pending(2, 20)), "a request larger than a batch runs alone"
    for _ in range(FORGET_AFTER):
        gatherer.released([_pending(0, 2)])
    assert gatherer.full(first), "an actor missing from the last batches is not waited for"


def test_the_service_answers_the_policys_own_actions_and_follows_the_learners_weights():
    config = _config()
    hub = open_session(config.zenoh)
    weights = WeightsServer(hub, config.run.id, learner_id="learner-a")
    client = None
    try:
        first = _policy(1)
        weights.publish(first, 3)
        with _service(config):
            client = InferenceClient(hub, config.run.id, 0, "actor0", 10.0, threading.Event(), contextlib.nullcontext)
            assert client.wait_for_service(lambda _: None, 60), "the service never declared itself alive"
            obs = random_obs(observation_shapes(ENV), 3, np.random.default_rng(0))
            answer = client.act(obs, deterministic=True)
            assert answer is not None
            actions, log_probs, values, version = answer
            expected = first.act(obs, deterministic=True)
            assert version == 3, "the answer names the version that ran"
            for got, want in zip((actions, log_probs, values), expected):
                np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
            second = _policy(2)
            weights.publish(second, 4)

            def on_version_4() -> bool:
                got = client.act(obs, deterministic=True)
                return got is not None and got[3] == 4

            wait_until(on_version_4, 30, "answers from version 4")
            np.testing.assert_allclose(client.act(obs, deterministic=True)[0], second.act(obs, True)[0],
                                       rtol=1e-5, atol=1e-6)
    finally:
        if client is not None:
            client.close()
        weights.close()
        hub.close()


def test_an_actor_whose_service_is_gone_says_so_and_goes_on_when_it_is_back(caplog):
    caplog.set_level(logging.INFO, "gcrl.actor")
    config = _config()
    hub = open_session(config.zenoh)
    weights = WeightsServer(hub, config.run.id, learner_id="learner-a")
    weights.publish(_policy(1), 0)
    stop = threading.Event()
    client = InferenceClient(hub, config.run.id, 0, "actor0", 0.5, stop, contextlib.nullcontext)
    obs = random_obs(observation_shapes(ENV), 2, np.random.default_rng(0))
    answers: list = []
    try:
        with _service(config):
            assert client.wait_for_service(lambda _: None, 60)
            assert client.act(obs, False) is not None
        gone = LiveTokens(hub, keys.liveliness(config.run.id, "inference", "*"))
        wait_until(lambda: not gone.names, 30, "the stopped service's token to go")
        gone.undeclare()
        asking = threading.Thread(target=lambda: answers.append(client.act(obs, False)), daemon=True)
        asking.start()
        wait_until(lambda: client.waiting.startswith("waiting for the inference service"), 30,
                   "the actor's status to say it waits for the service")
        assert asking.is_alive() and not answers, "no answer can come while no service is up"
        with _service(config):
            asking.join(60)
            assert answers and answers[0] is not None, "the actor goes on once a service answers again"
        assert client.waiting == "" and client.retries >= 1
        said = " ".join(r.getMessage() for r in caplog.records)
        assert "waiting for the inference service" in said and "answers again" in said, said
    finally:
        stop.set()
        client.close()
        weights.close()
        hub.close()


def test_actors_spread_over_replicas_and_one_whose_replica_goes_is_answered_by_another():
    config = _config()
    hub = open_session(config.zenoh)
    weights = WeightsServer(hub, config.run.id, learner_id="learner-a")
    weights.publish(_policy(1), 2)
    stop = threading.Event()
    clients = [InferenceClient(hub, config.run.id, i, f"actor{i}", 5.0, stop, contextlib.nullcontext) for i in (0, 1)]
    obs = random_obs(observation_shapes(ENV), 2, np.random.default_rng(0))
    try:
        with _service(config, "inference0"):
            with _service(config, "inference1"):
                wait_until(lambda: all(len(c.services.names) == 2 for c in clients), 60, "both replicas' tokens")
                assert [c.replica() for c in clients] == ["inference0", "inference1"], "one replica per actor"
                assert all(c.act(obs, True) is not None for c in clients)
            wait_until(lambda: all(len(c.services.names) == 1 for c in clients), 30, "inference1's token to go")
            assert [c.replica() for c in clients] == ["inference0", "inference0"]
            answer = clients[1].act(obs, True)  # the actor whose replica went: answered by the one left
            assert answer is not None and answer[3] == 2
            assert clients[1].retries == 0, "asked the live replica at once, not the gone one first"
    finally:
        stop.set()
        for c in clients:
            c.close()
        weights.close()
        hub.close()


def test_a_launch_trains_through_the_service_and_an_actor_reports_it_when_it_stops_answering(tmp_path: Path):
    run = Run(tmp_path, "infer", ["actors.count=2", "actors.inference='service'", "actors.inference_timeout_s=1.0",
                                  "run.total_steps=100000", "inference.stats_interval_s=0.5",
                                  "actors.stats_interval_s=0.5"])
    chunk_versions: list[np.ndarray] = []
    run.subscribers.append(run.session.declare_subscriber(
        keys.trajectories("infer"),
        lambda s: chunk_versions.append(TrajectoryChunk.decode(s.payload.to_bytes()).policy_versions)))
    out = ""
    try:
        def learned() -> bool:
            return run.monitor.figure("learner", "learner", "version") >= 3 and any(v.max() >= 2 for v in chunk_versions)

        wait_until(learned, 240, "three updates and chunks acted on by version 2 or later")
        served = {int(v) for v in re.findall(r"(?:now serving|with) policy version (-?\d+)", run.log("inference"))}
        seen = {int(v) for versions in list(chunk_versions) for v in versions}
        assert seen <= served, f"chunks carry versions {sorted(seen - served)} the service never served"
        pid = run.pid("inference")
        os.kill(pid, signal.SIGSTOP)
        try:
            def reported() -> bool:
                with run.monitor.lock:
                    stats = run.monitor.stats.get(("actor", "actor0"))
                return stats is not None and "waiting for the inference service" in stats.status

            wait_until(reported, 60, "actor0's status to say it waits for the inference service")
            assert "waiting for the inference service" in run.log("actor0")
        finally:
            os.kill(pid, signal.SIGCONT)
        steps = run.monitor.figure("actor", "actor0", "steps")
        wait_until(lambda: run.monitor.figure("actor", "actor0", "steps") > steps + 20, 120,
                   "actor0 to collect again once the service answers (or is restarted)")
    finally:
        out = run.stop()
    assert "Traceback" not in run.log("inference"), run.log("inference")[-3000:]
    assert eventually(lambda: True) and "run ended" in out, out[-3000:]

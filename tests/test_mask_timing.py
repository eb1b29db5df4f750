"""When envs ask for masks and wait (actors.masks.timing) against a real detector service on loopback.

The assertions hold however fast the machine is: ``block`` is checked by the batches the
service formed (it releases a batch only when it is full, or after a wait far longer than
the test), ``bounded`` by what its bound guarantees at every step.
"""

from __future__ import annotations

import contextlib
import os
import threading
import uuid

import numpy as np
import pytest

from actors.masks.client import MaskClient, wait_for_service
from actors.masks.exchange import MaskExchange
from actors.masks.flow import MaskTracking
from actors.masks.timing import MaskTiming
from actors.rollout import EpisodeTracker
from detector_service import service
from protocol.config import (
    ActorsConfig,
    DetectorConfig,
    EnvConfig,
    RunConfig,
    SystemConfig,
    ZenohConfig,
)
from protocol.config_loading import ConfigError, load_config
from protocol.session import free_port, open_session

os.environ.setdefault("MUJOCO_GL", "egl")
N_ENVS = 4


def make_config(sync: str, max_age: int = 4, tracking: str = "off", **detector) -> SystemConfig:
    exact = dict(backend="noisy_oracle", miss_prob=0.0, confusion_prob_per_distractor=0.0, jitter_frac=0.0)
    return SystemConfig(
        run=RunConfig(id=f"t{uuid.uuid4().hex[:10]}", log_level="WARNING"),
        zenoh=ZenohConfig(listen=[f"tcp/127.0.0.1:{free_port()}"], gossip_scouting=False),
        env=EnvConfig(n_objects=1, image_size=48, control="ee_delta", max_steps=1000),
        actors=ActorsConfig(envs_per_actor=N_ENVS, mask_sync=sync, max_mask_age=max_age, mask_tracking=tracking,
                            mask_timeout_s=30.0),
        detector=DetectorConfig(**{**exact, **detector}),
    )


class RecordingClient(MaskClient):
    """The real client, remembering every reply it hands over (to read the batch each was served in)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.replies: list = []

    def poll(self):
        got = super().poll()
        self.replies += [reply for _, reply in got]
        return got

    def wait(self, env_id, timeout_s=None):
        reply = super().wait(env_id, timeout_s)
        if reply is not None:
            self.replies.append(reply)
        return reply


@contextlib.contextmanager
def actor_side(config: SystemConfig):
    """A detector service (thread), a client session, the envs, and the actor's mask objects."""
    from actors.sim import ReachGraspEnv

    stop = threading.Event()
    thread = threading.Thread(target=service.main, args=(config, stop), daemon=True)
    thread.start()
    session = open_session(ZenohConfig(connect=config.zenoh.listen, listen=[], gossip_scouting=False))
    envs = [ReachGraspEnv(config.env) for _ in range(N_ENVS)]
    try:
        assert wait_for_service(session, config.run.id, timeout_s=10), "the detector never came up"
        client = RecordingClient(session, config.run.id, config.actors.mask_timeout_s)
        masks = MaskExchange(client, config, 0, N_ENVS)
        tracking = MaskTracking(config.env.image_size, N_ENVS) if config.actors.mask_tracking != "off" else None
        yield envs, client, masks, MaskTiming(masks, config.actors.mask_sync, config.actors.max_mask_age, tracking)
    finally:
        for env in envs:
            env.close()
        stop.set()
        thread.join(10)
        session.close()


def play(envs, timing, steps: int, first_frame_wait: bool = True):
    """Step every env with random actions; -> per step ({env: age when it waited}, ages the policy saw)."""
    rng = np.random.default_rng(0)
    current, trackers = [], []
    for i, env in enumerate(envs):
        obs, info = env.reset(seed=i)
        trackers.append(EpisodeTracker(seed=i, goal=info["goal"], prompt=info["prompt"], objects=info["objects"]))
        timing.new_episode(i)
        if first_frame_wait:
            timing.ask(i, env, obs, info, 0, 0)
            timing.wait(i, trackers[i])
        current.append((obs, info))
    log = []
    for _ in range(steps):
        waited = timing.exchange(envs, current, [0] * len(envs), [t.length for t in trackers], trackers)
        ages = [timing.masks.envs[i].age(trackers[i].length) for i in range(len(envs))]
        if timing.tracking is not None:
            for i in range(len(envs)):
                timing.tracking.mask(i, timing.masks.envs[i], trackers[i].length, current[i][0]["rgb"])
        log.append((waited, ages))
        for i, env in enumerate(envs):
            obs, _, _, _, info = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
            trackers[i].length += 1
            current[i] = (obs, info)
    return log


def test_block_sends_every_envs_request_before_waiting_so_they_share_a_batch():
    # A batch is released when it holds max_batch requests, or after 20 s: only requests sent
    # together (all envs before anyone waits) make batches of four within the test's time.
    # (Without gathering, which would release the very first request at once: it knows no other env yet.)
    config = make_config("block", max_batch=N_ENVS, max_wait_ms=20_000.0, gather=False)
    with actor_side(config) as (envs, client, masks, timing):
        log = play(envs, timing, steps=3, first_frame_wait=False)
    assert [sorted(waited) for waited, _ in log] == [list(range(N_ENVS))] * 3
    assert all(ages == [0] * N_ENVS for _, ages in log), "block must act on this frame's mask"
    assert len(client.replies) == 3 * N_ENVS and all(r.ok for r in client.replies)
    assert [r.batch_size for r in client.replies] == [N_ENVS] * (3 * N_ENVS)


@pytest.mark.parametrize("tracking", ["off", "lk"])
def test_bounded_waits_only_past_the_age_and_never_acts_on_an_older_mask(tracking):
    bound = 2
    config = make_config("bounded", max_age=bound, tracking=tracking, latency_ms=30.0)
    with actor_side(config) as (envs, client, masks, timing):
        log = play(envs, timing, steps=30)
    waits = [age for waited, _ in log for age in waited.values()]
    assert waits and all(age > bound for age in waits), "an env waited although its mask was young enough"
    assert all(max(ages) <= bound for _, ages in log), "a step was taken on a mask older than the bound"
    # after a wait the mask is at most one step old two steps later: at most 2 waits in 3 steps
    assert len(waits) <= 2 * 30 * N_ENVS / 3 + N_ENVS
    assert sum(s.timeouts for s in masks.envs) == 0
    if tracking == "lk":
        assert timing.tracking.steps == 30 * N_ENVS


def test_latest_never_waits():
    config = make_config("latest", latency_ms=30.0)
    with actor_side(config) as (envs, client, masks, timing):
        log = play(envs, timing, steps=10)
    assert all(waited == {} for waited, _ in log)
    assert all(r.ok for r in client.replies) and client.replies


def test_max_mask_age_and_tracking_settings_are_checked():
    with pytest.raises(ConfigError, match="actors.max_mask_age = -1 must be 0 or more"):
        load_config(SystemConfig, None, ["actors.mask_sync='bounded'", "actors.max_mask_age=-1"])
    with pytest.raises(ConfigError, match="set mask_tracking = 'off'"):
        load_config(SystemConfig, None, ["actors.mask_sync='gt_local'", "actors.mask_tracking='lk'"])
    with pytest.raises(ConfigError, match="mask_tracking"):
        load_config(SystemConfig, None, ["actors.mask_tracking='mil'"])
    config = load_config(SystemConfig, None, ["actors.mask_sync='bounded'", "actors.max_mask_age=3",
                                              "actors.mask_tracking='lk'"])
    assert (config.actors.mask_sync, config.actors.max_mask_age, config.actors.mask_tracking) == ("bounded", 3, "lk")


class GatedOracle:
    """The oracle, answering only while the test's gate is open (a detector that is slow for as
    long as the test wants, whatever the machine's speed)."""

    name = "gated_oracle"
    gate = threading.Event()

    def detect(self, batch):
        from detector_service.backends.oracle import oracle_detection

        if not self.gate.wait(60.0):
            raise RuntimeError("the test never opened the gate")
        return [oracle_detection(request) for request in batch]

    def close(self) -> None:
        self.gate.set()


def build_gated_oracle(config) -> GatedOracle:
    return GatedOracle()


def _register_gated_oracle() -> None:
    from protocol.config import DETECTOR_BACKENDS, BackendSpec, declare_backend

    if "gated_oracle" not in DETECTOR_BACKENDS:
        declare_backend(BackendSpec("gated_oracle", f"{__name__}:build_gated_oracle", (),
                                    needs_ground_truth=True, needs_frame=False))


def test_an_env_awaiting_its_first_mask_sits_out_while_the_others_act():
    _register_gated_oracle()
    GatedOracle.gate.set()
    config = make_config("latest", backend="gated_oracle")
    with actor_side(config) as (envs, client, masks, _):
        timing = MaskTiming(masks, "latest", 4, first_frame_wait=True)
        rng = np.random.default_rng(0)
        current: list = [None] * N_ENVS
        trackers: list = [None] * N_ENVS
        first_replies = [0] * N_ENVS

        def start(i: int) -> None:
            seed = int(rng.integers(1 << 30))
            obs, info = envs[i].reset(seed=seed)
            trackers[i] = EpisodeTracker(seed=seed, goal=info["goal"], prompt=info["prompt"], objects=info["objects"])
            current[i] = (obs, info)
            first_replies[i] = masks.envs[i].replies + sum(masks.errors.values())
            timing.start_episode(i, envs[i], obs, info, 0)

        def step() -> list[int]:
            timing.exchange(envs, current, [0] * N_ENVS, [t.length for t in trackers], trackers)
            waits, awaiting = timing.waits, timing.awaiting_first(trackers)
            acting = timing.acting(trackers)
            assert acting, "some env acts every step"
            if timing.waits > waits:
                assert sorted(awaiting) == list(range(N_ENVS)), "the actor waited while an env could act"
            for i in acting:
                if trackers[i].length == 0:
                    answered = masks.envs[i].replies + sum(masks.errors.values())
                    assert answered > first_replies[i], f"env {i} took its first step before its first mask"
                obs, _, _, _, info = envs[i].step(rng.uniform(-1, 1, envs[i].action_space.shape).astype(np.float32))
                trackers[i].length += 1
                current[i] = (obs, info)
            return acting

        for i in range(N_ENVS):
            start(i)
        for _ in range(200):  # the gate is open: the first masks come (the actor waits if none is in yet)
            if all(t.length > 0 for t in trackers):
                break
            step()
        assert all(t.length > 0 for t in trackers), "every env got its first mask and acted"

        GatedOracle.gate.clear()  # from here the detector holds every request
        start(0)
        for _ in range(10):
            assert step() == [1, 2, 3], "env 0 sits out until its mask comes; the others act on"
        GatedOracle.gate.set()
        for _ in range(1000):
            if 0 in step():
                break
        assert trackers[0].length == 1, "env 0 acts once its mask is in"

        GatedOracle.gate.clear()
        for i in range(N_ENVS):
            start(i)
        waits = timing.waits
        opener = threading.Timer(0.2, GatedOracle.gate.set)  # any delay: the actor must wait, then go on
        opener.start()
        acting = step()
        opener.join()
        assert acting and timing.waits == waits + 1, "with every env awaiting its first mask the actor waited"

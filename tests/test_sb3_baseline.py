"""The paper's stack (baselines/sb3_ppo.py): its env wrapper against the real detector service.

The service runs in a spawned process with the oracle backend on a loopback port; the
wrapper must show, at every step, exactly the mask the simulator's ground truth gives
(the env itself in GT mode, same seed, same actions), count refusals and keep the last mask
when the service says no, and say clearly when no service is up at all.
"""

from __future__ import annotations

import os
import uuid

import numpy as np
import pytest

from actors.sim import ReachGraspEnv
from baselines.sb3_ppo import SynchronousDetectorMask, start_detector, stop_detector
from protocol.config import SystemConfig
from protocol.config_loading import load_config
from protocol.session import free_port

os.environ.setdefault("MUJOCO_GL", "egl")

TASK = ["env.image_size=48", "env.control='ee_delta'", "env.n_objects=2", "env.max_steps=30",
        "zenoh.gossip_scouting=false", "run.log_level='WARNING'"]


def config(*extra: str) -> SystemConfig:
    return load_config(SystemConfig, None, [*TASK, f"run.id='sb3t{uuid.uuid4().hex[:8]}'", *extra])


def test_wrapper_masks_are_the_oracles_ground_truth_masks_every_step():
    served = config("actors.mask_sync='block'", "detector.backend='oracle'", "actors.mask_timeout_s=10.0")
    truth = config("actors.mask_sync='gt_local'")  # the env draws its own GT mask
    assert served.env.mask_source == "external" and truth.env.mask_source == "gt"
    detector, connect = start_detector(served)
    env = twin = None
    try:
        env = SynchronousDetectorMask(ReachGraspEnv(served.env), served, connect)
        twin = ReachGraspEnv(truth.env)
        rng = np.random.default_rng(0)
        obs, info = env.reset(seed=11)
        want, _ = twin.reset(seed=11)
        seen_nonempty = 0
        for step in range(25):
            np.testing.assert_array_equal(obs["goal_mask"], want["goal_mask"], err_msg=f"step {step}")
            np.testing.assert_array_equal(obs["rgb"], want["rgb"])
            assert info["mask_age"] == 0 and info["mask_errors"] == 0
            seen_nonempty += int(obs["goal_mask"].any())
            action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            obs, _, terminated, truncated, info = env.step(action)
            want, *_ = twin.step(action)
            if terminated or truncated:
                break
        assert seen_nonempty >= 5, "the goal was almost never in view: the comparison proves little"
        assert env.masks.client.counts["ok"] == env.masks.client.counts["sent"] >= 20
    finally:
        for e in (env, twin):
            if e is not None:
                e.close()
        stop_detector(detector)


def test_no_detector_service_is_a_clear_error():
    nowhere = f"tcp/127.0.0.1:{free_port()}"  # a port nobody listens on
    cfg = config("actors.mask_sync='block'")
    env = ReachGraspEnv(cfg.env)
    try:
        with pytest.raises(RuntimeError, match="no detector service answered .* start one"):
            SynchronousDetectorMask(env, cfg, [nowhere], service_wait_s=1.0)
    finally:
        env.close()


def test_refused_requests_are_counted_and_the_policy_keeps_the_last_mask():
    # Every batch refused as 'overloaded': no mask ever arrives, so the episode's first
    # (empty) mask stays, its age grows by one each step, and each refusal is counted.
    served = config("actors.mask_sync='block'", "detector.backend='refusing'", "detector.refuse_kind='overloaded'",
                    "detector.refuse_prob=1.0", "actors.on_mask_error='last'")
    detector, connect = start_detector(served)
    env = None
    try:
        env = SynchronousDetectorMask(ReachGraspEnv(served.env), served, connect)
        obs, info = env.reset(seed=3)
        assert not obs["goal_mask"].any() and info["mask_errors"] == 1
        for step in range(1, 6):
            obs, _, _, _, info = env.step(np.zeros(env.action_space.shape, np.float32))
            assert not obs["goal_mask"].any()
            assert info["mask_age"] == step and info["mask_errors"] == step + 1
        assert env.masks.errors == {"overloaded": 6}
    finally:
        if env is not None:
            env.close()
        stop_detector(detector)

"""An actor bootstraps each episode cut at max_steps from the value of the observation it ended on.

The actor's loop runs for real (MuJoCo envs, its policy, its chunk buffers); only its learner
link is a recorder of the chunks it would send, so no Zenoh peer is needed to read them.
"""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import torch

from actors.cpu_breakdown import CpuBreakdown
from actors.env_factory import make_envs
from actors.policy_client import LocalPolicy
from actors.process import Actor
from protocol.config import SystemConfig
from protocol.config_loading import load_config
from protocol.policy import build_policy
from protocol.spaces import action_dim, observation_shapes

ENVS, MAX_STEPS, CHUNK = 3, 5, 4


def recording_actor() -> tuple[Actor, list, dict[int, list[dict]]]:
    """An actor of ENVS envs whose sent chunks, and each env's final observations, are kept."""
    config = load_config(SystemConfig, None, [
        "env.image_size=48", "env.n_objects=1", "env.objects='train'", "env.control='ee_delta'",
        f"env.max_steps={MAX_STEPS}", f"actors.envs_per_actor={ENVS}", f"actors.chunk_steps={CHUNK}",
        "actors.mask_sync='gt_local'", "archive.enabled=false"])
    torch.manual_seed(0)
    actor = Actor(config)
    actor.envs = make_envs(config, ENVS)
    actor.policy = build_policy(observation_shapes(config.env), action_dim(config.env), config.learner).eval()
    sent: list = []
    actor.learner = SimpleNamespace(version=0, swap_weights=lambda: None, must_pause=lambda _: False,
                                    send=sent.append, figures=dict)
    actor.acting = LocalPolicy(actor.policy, lambda: 0)
    actor.cpu, actor.stop_event, actor.writer = CpuBreakdown(), threading.Event(), None
    actor.episode_pub = SimpleNamespace(put=lambda _payload: None)
    finals: dict[int, list[dict]] = {i: [] for i in range(ENVS)}
    for i, env in enumerate(actor.envs):
        def step_kept(action, env=env, i=i, real=env.step_deferring_frames):
            result = real(action)
            if result[3] and not result[2]:  # cut at max_steps: its obs (frames filled in later) is the final one
                finals[i].append(result[0])
            return result
        env.step_deferring_frames = step_kept
    actor._start_episodes()
    return actor, sent, finals


def test_episodes_cut_at_max_steps_are_valued_at_their_final_observation():
    actor, sent, finals = recording_actor()
    try:
        for _ in range(4 * MAX_STEPS + 1):  # four episodes an env: the chunks of three at least are sent
            actor.step()
        by_env: dict[int, list[float]] = {i: [] for i in range(ENVS)}
        for chunk in sent:
            cut = chunk.truncated & ~chunk.terminated
            by_env[chunk.env_id] += chunk.truncation_values[cut].tolist()
            assert not chunk.truncation_values[~cut].any(), "only a cut episode's last step is bootstrapped"
        for i in range(ENVS):
            assert len(by_env[i]) >= 3, f"env {i}: {len(by_env[i])} cut episodes sent, 3 or more expected"
            # Each on its own, as one forward of one observation: what the batched forward must equal.
            alone = [float(actor.policy.value({k: v[None] for k, v in obs.items()})[0])
                     for obs in finals[i][:len(by_env[i])]]
            np.testing.assert_allclose(by_env[i], alone, rtol=1e-4, atol=1e-5)
            assert all(v != 0.0 for v in alone)
    finally:
        for env in actor.envs:
            env.close()

"""The PPO update: GAE across truncations and chunk ends, stale samples, the ratio clamp,
and that updates improve a small problem."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from learner.intake import ChunkIntake, marks_from_checkpoint, marks_to_checkpoint
from learner.ppo import assemble_batch, chunk_advantages, make_optimizer, ppo_update, scheduled
from protocol.config import EnvConfig, LearnerConfig
from protocol.messages import TrajectoryChunk
from protocol.metric_names import PPO
from protocol.policy import build_policy
from protocol.spaces import action_dim, observation_shapes
from testkit.chunks import make_chunk as kit_make_chunk
from testkit.chunks import random_obs as kit_random_obs

# One thread: these nets are tiny, and on a shared, loaded machine torch's thread pool spins
# against other processes and makes the tests many times slower.
torch.set_num_threads(1)
ENV = EnvConfig(image_size=36, control="ee_delta")
SHAPES = observation_shapes(ENV)
ACTION_DIM = action_dim(ENV)


def random_obs(steps: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return kit_random_obs(SHAPES, steps, rng)


def make_chunk(steps: int, versions: list[int] | int = 0, seed: int = 0, **fields) -> TrajectoryChunk:
    rng = np.random.default_rng(seed)
    versions = np.full(steps, versions) if isinstance(versions, int) else np.asarray(versions)
    actions = rng.standard_normal((steps, ACTION_DIM)).astype(np.float32)
    base = dict(actions=actions, obs=random_obs(steps, rng), rewards=np.ones(steps, np.float32),
                policy_versions=versions.astype(np.int64))
    return kit_make_chunk(steps, ACTION_DIM, **{**base, **fields})


def test_gae_matches_a_hand_computed_chunk_with_a_truncation_and_a_chunk_end():
    # gamma 0.9, lambda 0.5; the episode is truncated after step 1 (its final observation
    # is worth 10), a new episode runs steps 2-3 and goes on past the chunk (next value 3).
    advantages, returns = chunk_advantages(
        rewards=np.array([1, 2, 3, 4], np.float32), values=np.array([0.5, 1.0, 1.5, 2.0], np.float32),
        terminated=np.zeros(4, bool), truncated=np.array([False, True, False, False]),
        truncation_values=np.array([0, 10, 0, 0], np.float32), next_value=3.0, gamma=0.9, gae_lambda=0.5,
    )
    # t=3: 4 + 0.9*3 - 2 = 4.7                      (bootstraps on next_value)
    # t=2: 3 + 0.9*2 - 1.5 = 3.3; + 0.45*4.7 = 5.415
    # t=1: 2 + 0.9*10 - 1 = 10                       (truncated: bootstraps on its final obs, no carry)
    # t=0: 1 + 0.9*1 - 0.5 = 1.4; + 0.45*10 = 5.9
    np.testing.assert_allclose(advantages, [5.9, 10.0, 5.415, 4.7], rtol=1e-6)
    np.testing.assert_allclose(returns, advantages + [0.5, 1.0, 1.5, 2.0], rtol=1e-6)


def test_gae_does_not_bootstrap_after_a_termination_even_at_the_chunk_end():
    advantages, _ = chunk_advantages(
        rewards=np.array([1, 1, 1], np.float32), values=np.array([2, 2, 2], np.float32),
        terminated=np.array([False, False, True]), truncated=np.zeros(3, bool),
        truncation_values=np.zeros(3, np.float32), next_value=100.0, gamma=1.0, gae_lambda=1.0,
    )
    # Terminal at the last step: next_value (the next episode's first obs) must not leak in.
    np.testing.assert_allclose(advantages, [1.0, 0.0, -1.0])


def test_gae_agrees_with_stable_baselines3_on_an_untruncated_chunk():
    from gymnasium import spaces
    from stable_baselines3.common.buffers import RolloutBuffer

    rng = np.random.default_rng(3)
    steps = 16
    rewards, values = rng.standard_normal(steps).astype(np.float32), rng.standard_normal(steps).astype(np.float32)
    terminated = np.zeros(steps, bool)
    terminated[[4, 11]] = True
    buffer = RolloutBuffer(steps, spaces.Box(-1, 1, (1,)), spaces.Box(-1, 1, (1,)), gamma=0.97, gae_lambda=0.9)
    starts = np.concatenate([[False], terminated[:-1]])
    for t in range(steps):
        buffer.add(np.zeros((1, 1)), np.zeros((1, 1)), rewards[t:t + 1], starts[t:t + 1],
                   torch.tensor(values[t:t + 1]), torch.zeros(1))
    buffer.compute_returns_and_advantage(torch.tensor([0.7]), np.array([False]))
    ours, _ = chunk_advantages(rewards, values, terminated, np.zeros(steps, bool), np.zeros(steps, np.float32),
                               0.7, gamma=0.97, gae_lambda=0.9)
    np.testing.assert_allclose(ours, buffer.advantages[:, 0], rtol=1e-5, atol=1e-6)


def every_sample(chunks: list[TrajectoryChunk]) -> list[np.ndarray]:
    return [np.ones(c.steps, bool) for c in chunks]


def test_stale_samples_are_dropped_and_fresh_ones_keep_their_whole_chunk_advantages():
    mixed = make_chunk(4, versions=[2, 2, 5, 5], rewards=np.array([1, 2, 3, 4], np.float32), next_value=1.0)
    stale = make_chunk(3, versions=1)
    intake = ChunkIntake(max_policy_lag=3, steps_per_update=2)
    intake.take_in([mixed, stale], learner_version=8)
    assert intake.samples_dropped == 2 + 3 and intake.dropped[0] == 1 and intake.chunks == [mixed]
    assert intake.batch_full and intake.received[0] == 2
    batch = assemble_batch(intake.chunks, intake.keep, learner_version=8, gamma=0.9, gae_lambda=0.8)
    assert len(batch) == 2
    np.testing.assert_array_equal(batch.lags, [3, 3])
    full, _ = chunk_advantages(mixed.rewards, mixed.values, mixed.terminated, mixed.truncated,
                               mixed.truncation_values, 1.0, 0.9, 0.8)
    np.testing.assert_allclose(batch.advantages.numpy(), full[2:])
    assert batch.obs["rgb"].dtype == torch.uint8  # images stay compact until the network scales them
    with pytest.raises(ValueError, match="no sample"):
        assemble_batch([stale], [np.zeros(3, bool)], learner_version=8, gamma=0.9, gae_lambda=0.8)


def test_the_intake_drops_duplicates_and_marks_done_only_what_no_waiting_chunk_precedes():
    def chunk(sequence: int, version: int = 5, sender: str = "a1", actor: int = 0) -> TrajectoryChunk:
        return make_chunk(4, versions=version, sender_id=sender, sequence=sequence, actor_id=actor)

    # Resumed from a checkpoint that had trained actor 0's chunks 0..2 of sender a1.
    intake = ChunkIntake(max_policy_lag=1, steps_per_update=8, done={0: ("a1", 2)})
    intake.take_in([chunk(1), chunk(2), chunk(3)], learner_version=5)  # 1, 2 resent: done already
    assert intake.duplicates[0] == 2 and intake.received[0] == 1 and intake.done[0] == ("a1", 2)
    intake.take_in([chunk(4, version=0)], learner_version=5)  # all stale, but 3 waits before it
    assert intake.dropped[0] == 1 and intake.done[0] == ("a1", 2)
    intake.take_in([chunk(5), chunk(3)], learner_version=5)  # 3 again while it waits: a duplicate too
    assert intake.duplicates[0] == 3 and intake.batch_full and [c.sequence for c in intake.chunks] == [3, 5]
    intake.trained(6)
    assert intake.done[0] == ("a1", 5) and intake.used[0] == 2 and intake.waiting() == 0
    # A restarted actor (a new sender) starts its count afresh: nothing of it is a duplicate.
    intake.take_in([chunk(0, sender="a2")], learner_version=5)
    assert intake.received[0] == 4 and intake.done[0] == ("a1", 5)
    # Chunks without a sender (sent by hand) are trained on and never deduplicated.
    intake.take_in([make_chunk(4, versions=5, actor_id=1)] * 2, learner_version=5)
    assert intake.received[1] == 2 and 1 not in intake.done
    assert marks_from_checkpoint({"chunks_done": marks_to_checkpoint(intake.done)}) == intake.done
    assert marks_from_checkpoint({}) == {}


def test_the_ratio_clamp_cuts_the_gradient_of_samples_far_off_policy():
    """A negative-advantage sample with a huge ratio still pulls under PPO's clip alone
    (min picks the unclipped term); the hard clamp stops it."""
    cfg = LearnerConfig(hidden=32, minibatch_size=16, epochs=1, value_coef=0.0, entropy_coef=0.0,
                        normalize_advantages=False, max_grad_norm=1e9)

    def policy_change(ratio_clamp: float) -> tuple[float, float]:
        torch.manual_seed(0)
        policy = build_policy(SHAPES, ACTION_DIM, cfg)
        before = [p.detach().clone() for p in policy.policy_head.parameters()]
        chunk = make_chunk(16)
        batch = assemble_batch([chunk], every_sample([chunk]), 0, 0.99, 0.95)
        with torch.no_grad():  # the behaviour policy found these actions e^4 (about 55) times less likely
            batch.log_probs[:] = policy.evaluate(*policy.model_inputs(batch.obs), batch.actions)[0] - 4.0
        batch.advantages[:] = -1.0
        optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
        metrics = ppo_update(policy, optimizer, batch, dataclasses.replace(cfg, ratio_clamp=ratio_clamp), 1e-3, 0.1)
        moved = sum(float((p.detach() - b).abs().sum()) for p, b in zip(policy.policy_head.parameters(), before))
        return moved, metrics[PPO.RATIO_CLAMPED_FRACTION]

    moved, clamped = policy_change(20.0)
    assert clamped == 1.0 and moved == 0.0
    moved, clamped = policy_change(1e30)
    assert clamped == 0.0 and moved > 0.0


def test_linear_schedules_fall_to_zero_over_the_run():
    assert scheduled(3e-4, "linear", 0, 1000) == pytest.approx(3e-4)
    assert scheduled(3e-4, "linear", 500, 1000) == pytest.approx(1.5e-4)
    assert scheduled(3e-4, "linear", 2000, 1000) == 0.0
    assert scheduled(0.1, "constant", 900, 1000) == 0.1


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_updates_move_the_mean_action_towards_the_rewarded_one(precision):
    """A contextual bandit from fake one-step chunks: reward is highest at action TARGET."""
    target = np.array([0.6, -0.6, 0.3, -0.3], np.float32)[:ACTION_DIM]
    cfg = LearnerConfig(hidden=64, steps_per_update=256, minibatch_size=64, epochs=4, learning_rate=3e-3,
                        precision=precision)
    torch.manual_seed(1)
    rng = np.random.default_rng(1)
    policy = build_policy(SHAPES, ACTION_DIM, cfg)
    optimizer = make_optimizer(policy, cfg)
    probe = random_obs(64, np.random.default_rng(99))

    def distance_to_target() -> float:
        mean_action, _, _ = policy.act(probe, deterministic=True)
        return float(np.linalg.norm(mean_action.mean(0) - target))

    start = distance_to_target()
    for update in range(8):
        obs = random_obs(cfg.steps_per_update, rng)
        actions, log_probs, values = policy.act(obs)
        rewards = -((actions - target) ** 2).sum(1).astype(np.float32)
        chunk = make_chunk(cfg.steps_per_update, versions=update, obs=obs, actions=actions.astype(np.float32),
                           log_probs=log_probs.astype(np.float32), values=values.astype(np.float32),
                           rewards=rewards, terminated=np.ones(cfg.steps_per_update, bool))
        batch = assemble_batch([chunk], every_sample([chunk]), update, cfg.gamma, cfg.gae_lambda)
        metrics = ppo_update(policy, optimizer, batch, cfg, cfg.learning_rate, cfg.clip_range)
        assert np.isfinite(metrics[PPO.POLICY_LOSS]) and metrics[PPO.GRADIENT_STEPS] == 16
    assert distance_to_target() < 0.5 * start, (start, distance_to_target())
    assert 0.0 <= metrics[PPO.CLIP_FRACTION] <= 1.0 and metrics[PPO.APPROX_KL] >= -1e-6


def test_reward_scale_shrinks_value_targets_in_the_batch():
    chunk = make_chunk(32, seed=3)
    plain = assemble_batch([chunk], every_sample([chunk]), 0, 0.99, 0.95)
    scaled = assemble_batch([chunk], every_sample([chunk]), 0, 0.99, 0.95, reward_scale=0.1)
    # returns = rewards folded with the chunk's own values: only the reward part shrinks
    reward_part_plain = plain.returns - plain.values
    reward_part_scaled = scaled.returns - scaled.values
    assert not torch.allclose(reward_part_plain, reward_part_scaled)
    zero_reward = [make_chunk(32, seed=3, rewards=np.zeros(32, np.float32))]
    values_only = assemble_batch(zero_reward, every_sample(zero_reward), 0, 0.99, 0.95)
    torch.testing.assert_close((plain.returns - values_only.returns) * 0.1,
                               scaled.returns - values_only.returns, rtol=1e-4, atol=1e-5)


def test_bfloat16_updates_see_their_own_samples_as_on_policy():
    """bfloat16 rounding must not look like a policy change: at learning rate 0, samples whose
    log-probabilities the float32 policy gave (as actors give them) are neither clipped nor
    clamped, and the weights stay float32."""
    cfg = LearnerConfig(hidden=64, steps_per_update=128, minibatch_size=64, epochs=2, precision="bfloat16")
    torch.manual_seed(2)
    policy = build_policy(SHAPES, ACTION_DIM, cfg)
    obs = random_obs(128, np.random.default_rng(2))
    actions, log_probs, values = policy.act(obs)
    chunk = make_chunk(128, obs=obs, actions=actions.astype(np.float32), log_probs=log_probs.astype(np.float32),
                       values=values.astype(np.float32))
    batch = assemble_batch([chunk], every_sample([chunk]), 0, cfg.gamma, cfg.gae_lambda)
    metrics = ppo_update(policy, make_optimizer(policy, cfg), batch, cfg, 0.0, 0.1)
    assert metrics[PPO.CLIP_FRACTION] == 0.0 and metrics[PPO.RATIO_CLAMPED_FRACTION] == 0.0
    assert abs(metrics[PPO.APPROX_KL]) < 1e-3
    assert all(p.dtype == torch.float32 for p in policy.parameters())


def test_an_update_of_zero_epochs_reports_every_loss_as_nan():
    """Collect-only runs (learner.epochs = 0) log updates with no gradient step; the loss columns stay."""
    cfg = LearnerConfig(hidden=32, steps_per_update=64, minibatch_size=32, epochs=0)
    policy = build_policy(SHAPES, ACTION_DIM, cfg)
    chunk = make_chunk(64)
    metrics = ppo_update(policy, make_optimizer(policy, cfg), assemble_batch([chunk], every_sample([chunk]), 0, 0.99,
                                                                            0.95), cfg, 3e-4, 0.2)
    assert metrics[PPO.GRADIENT_STEPS] == 0.0
    assert all(np.isnan(metrics[name]) for name in (PPO.POLICY_LOSS, PPO.VALUE_LOSS, PPO.APPROX_KL))


def test_acting_samples_the_policys_gaussian_and_gives_its_log_probabilities():
    """``act`` writes the Gaussian out (for speed): its log-probabilities must be those
    ``torch.distributions.Normal`` gives its actions (what the PPO loss recomputes), its
    actions spread as that Normal does, and the deterministic action be the mean."""
    torch.manual_seed(3)
    policy = build_policy(SHAPES, ACTION_DIM, LearnerConfig(hidden=32, log_std_init=-0.7))
    obs = random_obs(8, np.random.default_rng(3))
    actions, log_probs, values = policy.act(obs)
    with torch.no_grad():
        dist, reference_values = policy.distribution({k: torch.as_tensor(v) for k, v in obs.items()})
    np.testing.assert_allclose(log_probs, dist.log_prob(torch.as_tensor(actions)).sum(-1).numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(values, reference_values.numpy(), rtol=1e-6, atol=1e-6)
    mean_actions, _, _ = policy.act(obs, deterministic=True)
    np.testing.assert_allclose(mean_actions, dist.mean.numpy(), rtol=1e-6, atol=1e-6)

    one = {k: np.repeat(v[:1], 4000, axis=0) for k, v in obs.items()}
    many, _, _ = policy.act(one)
    np.testing.assert_allclose(many.mean(0), dist.mean[0].numpy(), atol=0.05)
    np.testing.assert_allclose(many.std(0), np.exp(-0.7), rtol=0.06)


def test_acting_with_diverged_weights_says_so():
    policy = build_policy(SHAPES, ACTION_DIM, LearnerConfig(hidden=32))
    with torch.no_grad():
        policy.policy_head[-1].bias.fill_(float("nan"))
    with pytest.raises(ValueError, match="diverged"):
        policy.act(random_obs(2, np.random.default_rng(0)))
    policy = build_policy(SHAPES, ACTION_DIM, LearnerConfig(hidden=32))
    with torch.no_grad():
        policy.log_std.fill_(float("inf"))
    with pytest.raises(ValueError, match="diverged"):
        policy.act(random_obs(2, np.random.default_rng(0)))


def test_a_narrower_cnn_is_rebuilt_from_its_checkpoint_and_older_checkpoints_keep_the_papers(tmp_path):
    from learner.checkpoint import load_policy, save_checkpoint

    narrow = build_policy(SHAPES, ACTION_DIM, LearnerConfig(hidden=32, cnn_channels=8))
    assert [layer.out_channels for layer in narrow.cnn if isinstance(layer, torch.nn.Conv2d)] == [8, 16, 16]
    save_checkpoint(tmp_path, narrow, make_optimizer(narrow, LearnerConfig()), {"version": 1}, {})
    rebuilt, _ = load_policy(tmp_path / "checkpoints" / "latest.pt")
    tensors = {key: torch.as_tensor(array) for key, array in random_obs(3, np.random.default_rng(0)).items()}
    with torch.no_grad():
        torch.testing.assert_close(rebuilt(tensors), narrow.eval()(tensors))

    # A checkpoint written before the setting existed names no width: it was the paper's CNN.
    paper = build_policy(SHAPES, ACTION_DIM, LearnerConfig(hidden=32))
    del paper.architecture["cnn_channels"]
    save_checkpoint(tmp_path / "old", paper, make_optimizer(paper, LearnerConfig()), {"version": 1}, {})
    old, _ = load_policy(tmp_path / "old" / "checkpoints" / "latest.pt")
    assert [layer.out_channels for layer in old.cnn if isinstance(layer, torch.nn.Conv2d)] == [32, 64, 64]


@pytest.mark.parametrize("channels", [(3,), (3, 1), (3, 3)])
def test_the_policys_images_are_the_channels_stacked_in_the_channels_last_layout(channels):
    from protocol.policy import stack_channels_last

    torch.manual_seed(0)
    planes = [torch.randint(0, 256, (5, c, 6, 7), dtype=torch.uint8) for c in channels]
    got = stack_channels_last(planes)
    want = torch.cat(planes, dim=1)
    assert torch.equal(got, want) and got.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(stack_channels_last([p.float() for p in planes]), want.float())  # PyTorch's path

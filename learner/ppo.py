"""PPO for chunks of asynchronously collected experience, CleanRL style.

Read top to bottom: :func:`chunk_advantages` (GAE over one chunk), :func:`assemble_batch`
(chunks -> one batch of the samples the intake kept), :func:`ppo_update` (the whole
optimisation step: epochs of shuffled minibatches, clipped surrogate, value loss, entropy
bonus).

Asynchrony: every step carries the version of the policy that acted. The advantages
are computed with the behaviour policy's values, samples more than ``max_policy_lag``
versions old are left out (``learner.intake`` decides which: the one place that judges
what a sample is worth), and the importance ratio is hard-clamped to
``[1 / ratio_clamp, ratio_clamp]`` before PPO's clip, so a stale sample can never take a
huge step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from learner.augment import random_shift
from protocol.config import LearnerConfig
from protocol.metric_names import PPO
from protocol.policy import GoalConditionedPolicy

# Measured at every gradient step and averaged over the update.
STEP_METRICS = (PPO.POLICY_LOSS, PPO.VALUE_LOSS, PPO.ENTROPY, PPO.APPROX_KL, PPO.CLIP_FRACTION,
                PPO.RATIO_CLAMPED_FRACTION, PPO.GRAD_NORM)


def chunk_advantages(
    rewards: np.ndarray,
    values: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    truncation_values: np.ndarray,
    next_value: float,
    gamma: float,
    gae_lambda: float,
) -> tuple[np.ndarray, np.ndarray]:
    """GAE(lambda) over one chunk of consecutive steps of one env -> (advantages, returns).

    The value that follows step ``t`` is: nothing when the episode terminated there; the
    value of the episode's final observation (``truncation_values[t]``) when it was cut
    off by the time limit; the next step's value inside the chunk; and ``next_value``
    after the chunk's last step. The advantage recursion restarts at every episode end.
    """
    steps = len(rewards)
    advantages = np.zeros(steps, dtype=np.float32)
    following_advantage = 0.0  # past the chunk only its value is known, not its advantage
    for t in reversed(range(steps)):
        if terminated[t]:
            following_value = 0.0
        elif truncated[t]:
            following_value = float(truncation_values[t])
        elif t == steps - 1:
            following_value = float(next_value)
        else:
            following_value = float(values[t + 1])
        episode_goes_on = not (terminated[t] or truncated[t])
        delta = float(rewards[t]) + gamma * following_value - float(values[t])
        following_advantage = delta + gamma * gae_lambda * episode_goes_on * following_advantage
        advantages[t] = following_advantage
    returns = advantages + values.astype(np.float32)
    return advantages, returns


@dataclass
class Batch:
    """Training samples from many chunks, as tensors on the learner's device."""

    obs: dict[str, torch.Tensor]
    actions: torch.Tensor
    log_probs: torch.Tensor
    values: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    lags: np.ndarray  # policy versions behind the learner, per kept sample

    def __len__(self) -> int:
        return len(self.actions)


def assemble_batch(
    chunks: Sequence[Any],
    keep: Sequence[np.ndarray],
    learner_version: int,
    gamma: float,
    gae_lambda: float,
    device: torch.device | str = "cpu",
    reward_scale: float = 1.0,
) -> Batch:
    """TrajectoryChunks -> one Batch of the samples ``keep`` (one bool mask per chunk) marks.

    GAE runs over each whole chunk first (its steps are consecutive), then only the kept
    samples are taken, so the fresh samples of a partly stale chunk keep correct advantages.
    Rewards are multiplied by ``reward_scale`` first: the value head then learns returns
    of that scale (the values in the chunks are its own outputs, so they already are).
    """
    kept: dict[str, list[np.ndarray]] = {
        "actions": [], "log_probs": [], "values": [], "advantages": [], "returns": [], "lags": [],
    }
    kept_obs: dict[str, list[np.ndarray]] = {}
    for chunk, fresh in zip(chunks, keep, strict=True):
        if not fresh.any():
            continue
        advantages, returns = chunk_advantages(
            chunk.rewards * np.float32(reward_scale), chunk.values, chunk.terminated, chunk.truncated,
            chunk.truncation_values, chunk.next_value, gamma, gae_lambda,
        )
        kept["actions"].append(chunk.actions[fresh])
        kept["log_probs"].append(chunk.log_probs[fresh])
        kept["values"].append(chunk.values[fresh])
        kept["advantages"].append(advantages[fresh])
        kept["returns"].append(returns[fresh])
        kept["lags"].append(learner_version - np.asarray(chunk.policy_versions[fresh], dtype=np.int64))
        for key, array in chunk.obs.items():
            kept_obs.setdefault(key, []).append(array[fresh])
    if not kept["actions"]:
        raise ValueError(f"no sample of {len(chunks)} chunk(s) is kept: nothing to train on")

    def tensor(parts: list[np.ndarray], dtype: torch.dtype | None = None) -> torch.Tensor:
        return torch.as_tensor(np.concatenate(parts), dtype=dtype).to(device)

    return Batch(
        obs={key: tensor(parts) for key, parts in kept_obs.items()},
        actions=tensor(kept["actions"], torch.float32),
        log_probs=tensor(kept["log_probs"], torch.float32),
        values=tensor(kept["values"], torch.float32),
        advantages=tensor(kept["advantages"], torch.float32),
        returns=tensor(kept["returns"], torch.float32),
        lags=np.concatenate(kept["lags"]),
    )


def scheduled(initial: float, schedule: str, steps_done: int, total_steps: int) -> float:
    """A linear schedule falls from ``initial`` to 0 over ``total_steps``; constant stays."""
    if schedule == "constant":
        return initial
    remaining = 1.0 - steps_done / max(total_steps, 1)
    return initial * min(max(remaining, 0.0), 1.0)


def explained_variance(predicted: torch.Tensor, target: torch.Tensor) -> float:
    """1 - Var[target - predicted] / Var[target]; nan when the target does not vary."""
    target_var = torch.var(target)
    if target_var.item() == 0:
        return float("nan")
    return float(1.0 - torch.var(target - predicted) / target_var)


def make_optimizer(policy: nn.Module, cfg: LearnerConfig) -> torch.optim.Optimizer:
    """Adam as SB3 configures it (eps 1e-5), with the fused kernel: one pass over all
    parameters per step instead of a dozen, 10-20% of a CPU update (benchmarks/parts/ppo_update.py)."""
    return torch.optim.Adam(policy.parameters(), lr=cfg.learning_rate, eps=1e-5, fused=True)


def ppo_update(
    policy: GoalConditionedPolicy,
    optimizer: torch.optim.Optimizer,
    batch: Batch,
    cfg: LearnerConfig,
    learning_rate: float,
    clip_range: float,
    generator: torch.Generator | None = None,
    on_minibatch: Callable[[int, int, int, int], None] | None = None,
) -> dict[str, float]:
    """One PPO update over ``batch``: ``cfg.epochs`` passes of shuffled minibatches.

    Returns the update's metrics (names in :class:`protocol.metric_names.PPO`), the losses
    averaged over its minibatches. ``on_minibatch(epoch, epochs, minibatch, minibatches)``
    (counted from 1) is told after each gradient step: the learner's progress report.
    """
    for group in optimizer.param_groups:
        group["lr"] = learning_rate
    n_samples = len(batch)
    minibatch_size = min(cfg.minibatch_size, n_samples)
    # Whole minibatches only (a 1-sample minibatch cannot standardise its advantages);
    # a fresh permutation each epoch still visits every sample.
    n_minibatches = n_samples // minibatch_size
    # Summed on the device (no sync per minibatch), averaged and read once at the end.
    sums = {name: torch.zeros((), device=batch.actions.device) for name in STEP_METRICS}
    gradient_steps = 0
    policy.train()
    images, vectors = policy.model_inputs(batch.obs)  # once per update (see model_inputs)
    device_type = batch.actions.device.type
    low_precision = cfg.precision == "bfloat16"
    for epoch in range(cfg.epochs):
        order = torch.randperm(n_samples, generator=generator).to(batch.actions.device)
        for minibatch, start in enumerate(range(0, n_minibatches * minibatch_size, minibatch_size)):
            idx = order[start:start + minibatch_size]
            minibatch_images = random_shift(policy.image_rows(images, idx), cfg.random_shift_px, generator)
            with torch.autocast(device_type, dtype=torch.bfloat16, enabled=low_precision):
                new_log_prob, entropy, new_value = policy.evaluate(minibatch_images, vectors[idx], batch.actions[idx])
            # The losses in float32 whatever the network ran in: ratios near 1 need its digits.
            new_log_prob, entropy, new_value = new_log_prob.float(), entropy.float(), new_value.float()

            advantages = batch.advantages[idx]
            if cfg.normalize_advantages and len(idx) > 1:
                advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

            log_ratio = new_log_prob - batch.log_probs[idx]
            ratio = torch.exp(log_ratio)
            # The hard clamp bounds what a very stale sample can contribute (its gradient
            # is cut where the clamp binds), before PPO's own clip.
            clamped_ratio = torch.clamp(ratio, 1.0 / cfg.ratio_clamp, cfg.ratio_clamp)
            surrogate = advantages * clamped_ratio
            clipped_surrogate = advantages * torch.clamp(clamped_ratio, 1 - clip_range, 1 + clip_range)
            policy_loss = -torch.min(surrogate, clipped_surrogate).mean()
            value_loss = torch.mean((batch.returns[idx] - new_value) ** 2)
            entropy_loss = -entropy.mean()
            loss = policy_loss + cfg.value_coef * value_loss + cfg.entropy_coef * entropy_loss

            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = nn.utils.clip_grad_norm_(policy.parameters(), cfg.max_grad_norm, foreach=True)
            optimizer.step()

            with torch.no_grad():
                step_metrics = {
                    PPO.POLICY_LOSS: policy_loss,
                    PPO.VALUE_LOSS: value_loss,
                    PPO.ENTROPY: -entropy_loss,
                    PPO.APPROX_KL: ((ratio - 1) - log_ratio).mean(),  # the low-variance estimator
                    PPO.CLIP_FRACTION: ((ratio - 1).abs() > clip_range).float().mean(),
                    PPO.RATIO_CLAMPED_FRACTION: (ratio != clamped_ratio).float().mean(),
                    PPO.GRAD_NORM: grad_norm.to(policy_loss.device),
                }
                for name, value in step_metrics.items():
                    sums[name] += value
            gradient_steps += 1
            if on_minibatch is not None:
                on_minibatch(epoch + 1, cfg.epochs, minibatch + 1, n_minibatches)

    # One transfer from the device for all of them; nan without a gradient step (epochs = 0:
    # the collect-only benchmarks).
    averages = ((torch.stack([sums[name] for name in STEP_METRICS]) / gradient_steps).tolist() if gradient_steps
                else [float("nan")] * len(STEP_METRICS))
    metrics = dict(zip(STEP_METRICS, averages))
    metrics.update({
        PPO.EXPLAINED_VARIANCE: explained_variance(batch.values, batch.returns),
        PPO.LEARNING_RATE: learning_rate,
        PPO.CLIP_RANGE: clip_range,
        PPO.GRADIENT_STEPS: float(gradient_steps),
        PPO.SAMPLES: float(n_samples),
        PPO.LOG_STD_MEAN: float(policy.log_std.detach().mean()) if hasattr(policy, "log_std") else float("nan"),
    })
    return metrics

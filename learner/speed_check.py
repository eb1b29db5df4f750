"""Will one update be slow here? Measured at start on a CPU, said once.

The paper's settings (224 px, 8,192 samples an update, 10 epochs of minibatches of 64)
update in seconds on a GPU and in many minutes on a laptop's CPU, where actors then sit
paused for the learner. :func:`estimate_update_s` times a few gradient steps of the real
update (``ppo_update`` on a copy of the policy and a fresh optimizer, on random samples of
the configured shapes, under the configured precision) and scales them to the update's
``epochs x steps_per_update // minibatch_size`` steps; :func:`slow_update_warning` is the
message when that passes :data:`SLOW_UPDATE_S`.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable
from typing import Any

from protocol.progress import duration

SLOW_UPDATE_S = 60.0
TIMED_STEPS = 3  # after one untimed step (its first pass allocates and warms the caches)


# Pixels an update pushes through the network (epochs x samples x image area) below which it
# cannot take a minute on any CPU this runs on: a thirtieth of the paper's update (10 x 8192 x
# 224^2), which takes tens of minutes here. cpu_learn.toml's is a hundredth of it (seconds);
# below the bound the timing itself (seconds on a loaded machine) is not worth its cost.
MIN_TIMED_WORK = 10 * 8192 * 224 * 224 / 30


def could_be_slow(cfg: Any, image_size: int) -> bool:
    """Is this update large enough that timing it at start is worth the seconds it costs?"""
    return cfg.epochs * cfg.steps_per_update * image_size * image_size >= MIN_TIMED_WORK


def gradient_steps(cfg: Any) -> int:
    """Gradient steps of one update of ``steps_per_update`` samples (whole minibatches only)."""
    return cfg.epochs * (cfg.steps_per_update // min(cfg.minibatch_size, cfg.steps_per_update))


def random_batch(obs_shapes: dict[str, tuple[int, ...]], action_dim: int, samples: int, device: Any) -> Any:
    """A Batch of ``samples`` random samples of the env's shapes (uint8 images, float vectors)."""
    import numpy as np
    import torch

    from learner.ppo import Batch

    generator = torch.Generator().manual_seed(0)

    def floats(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=generator).to(device)

    obs = {key: (torch.randint(0, 256, (samples, *shape), dtype=torch.uint8, generator=generator).to(device)
                 if len(shape) == 3 else floats(samples, *shape)) for key, shape in obs_shapes.items()}
    return Batch(obs=obs, actions=floats(samples, action_dim).clamp(-1, 1), log_probs=floats(samples) - 4.0,
                 values=floats(samples), advantages=floats(samples), returns=floats(samples),
                 lags=np.zeros(samples, np.int64))


def estimate_update_s(policy: Any, cfg: Any, obs_shapes: dict[str, tuple[int, ...]], action_dim: int,
                      device: Any, clock: Callable[[], float] = time.perf_counter) -> float:
    """Seconds one update of ``cfg``'s size would take here, from a few timed gradient steps."""
    from learner.ppo import make_optimizer, ppo_update

    steps = gradient_steps(cfg)
    if steps == 0:
        return 0.0
    minibatch = min(cfg.minibatch_size, cfg.steps_per_update)
    trial = copy.deepcopy(policy)  # the real policy and optimizer stay as they are
    optimizer = make_optimizer(trial, cfg)
    batch = random_batch(obs_shapes, action_dim, minibatch * (1 + TIMED_STEPS), device)
    times: list[float] = []
    ppo_update(trial, optimizer, batch, dataclasses.replace(cfg, epochs=1), cfg.learning_rate, cfg.clip_range,
               on_minibatch=lambda *_: times.append(clock()))
    per_step = (times[-1] - times[0]) / max(len(times) - 1, 1)
    return per_step * steps


def slow_update_warning(estimate_s: float, cfg: Any, image_size: int, device: str) -> str:
    """The start-up warning for an update estimated at ``estimate_s`` ('' when not slow)."""
    if estimate_s <= SLOW_UPDATE_S:
        return ""
    return (f"one update will take about {duration(estimate_s)} on this {device} (timed at start: "
            f"{gradient_steps(cfg)} gradient steps of {image_size} px images, {cfg.steps_per_update} samples an "
            f"update, {cfg.epochs} epochs of minibatches of {cfg.minibatch_size}); actors pause meanwhile. "
            "Train on a GPU box (`bash deploy/setup.sh gpu`) or with a CPU config "
            "(deploy/configs/cpu_learn.toml: smaller images and batches)")

"""Hand-built messages of the trajectory path: chunks and the episodes they end."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from protocol.messages import EpisodeSummary, TrajectoryChunk


def random_obs(shapes: Mapping[str, tuple[int, ...]], steps: int,
               rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
    """``steps`` observations of ``shapes`` (``protocol.spaces.observation_shapes``): images
    (3-d shapes) uint8, vectors float32; random with ``rng``, zeros without (a chunk's arrays
    travel raw, so its encoded size is the same either way)."""
    def array(shape: tuple[int, ...]) -> np.ndarray:
        image = len(shape) == 3
        if rng is None:
            return np.zeros((steps, *shape), np.uint8 if image else np.float32)
        if image:
            return rng.integers(0, 256, (steps, *shape), dtype=np.uint8)
        return rng.standard_normal((steps, *shape)).astype(np.float32)

    return {key: array(tuple(shape)) for key, shape in shapes.items()}


def make_chunk(steps: int, action_dim: int = 2, shapes: Mapping[str, tuple[int, ...]] | None = None,
               rng: np.random.Generator | None = None, version: int = 0, **fields: Any) -> TrajectoryChunk:
    """A chunk of ``steps`` steps of run "t", actor 0, env 0: observations of ``shapes``
    (default a 4-wide proprio vector) and actions, random with ``rng`` and zeros without;
    log-probabilities -3, values, rewards and flags zero, every step of policy ``version``.
    ``fields`` replace any of these (``run_id``, ``sequence``, ``episodes``, ...)."""
    zeros = np.zeros(steps, np.float32)
    actions = (rng.uniform(-1, 1, (steps, action_dim)).astype(np.float32) if rng is not None
               else np.zeros((steps, action_dim), np.float32))
    base: dict[str, Any] = dict(
        run_id="t", actor_id=0, env_id=0, chunk_index=0, actions=actions,
        log_probs=np.full(steps, -3.0, np.float32), values=zeros, rewards=zeros.copy(),
        terminated=np.zeros(steps, bool), truncated=np.zeros(steps, bool),
        policy_versions=np.full(steps, version, np.int64), mask_age=np.zeros(steps, np.int32),
        truncation_values=zeros.copy(), obs=random_obs(shapes or {"proprio": (4,)}, steps, rng), next_value=0.0,
    )
    base.update(fields)
    return TrajectoryChunk(**base)


def episode_summary(actor_id: int = 0, goal: str = "apple", success: bool = False, **fields: Any) -> EpisodeSummary:
    """One finished episode of ``goal`` alone on the table, 40 steps, under policy version 0;
    ``fields`` replace any of it."""
    base: dict[str, Any] = dict(
        actor_id=actor_id, env_id=0, episode=0, seed=0, goal=goal, prompt=goal, objects=[goal], n_objects=1,
        episode_return=10.0 if success else -1.0, length=40, success=success, touched=success, terminated=success,
        policy_version_first=0, policy_version_last=0,
    )
    base.update(fields)
    return EpisodeSummary(**base)

"""What every way of carrying a detection forward between replies shares (flow, pose, fusion).

A reply's box belongs to the frame sent ``age`` steps ago; each subclass moves it onto the
current frame its own way (:mod:`actors.masks.flow`: optical flow on the image;
:mod:`actors.masks.pose`: with the camera's pose; :mod:`actors.masks.fusion`: replies as
evidence of where the goal lies). This base keeps the per-env state, the counts and the CPU
clock, and gives the actor one interface.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np


class CarriedMasks:
    """What every way of carrying a detection forward shares: one state per env (a dataclass
    with ``seen`` and ``tracked``), the counts, the CPU clock, and the actor's interface:
    ``sent`` (a request's frame and camera pose), ``mask`` (the mask for this step's frame
    and pose), ``new_episode``, ``figures``. A subclass says how in ``_remember`` and ``_mask``.

    It reads the mask exchange's per-env state (``EnvMasks``: ``replies``, ``mask_step``,
    ``boxes``, ``frame_size``, ``mask``, ``pending``) and never changes it.
    """

    def __init__(self, image_size: int, envs: list[Any]) -> None:
        self.size = image_size
        self.envs = envs
        self.lost: dict[str, int] = {}
        self.tracked_steps = 0
        self.steps = 0
        self.seconds = 0.0

    def new_episode(self, env_id: int) -> None:
        self.envs[env_id] = type(self.envs[env_id])(seen=self.envs[env_id].seen)

    def sent(self, env_id: int, step: int, frame: np.ndarray, pose: np.ndarray | None = None) -> None:
        """A request went with ``frame`` (3xHxW RGB) seen from ``pose``: its reply's box belongs to them."""
        self._remember(self.envs[env_id], step, frame, pose)

    def mask(self, env_id: int, state: Any, step: int, frame: np.ndarray,
             pose: np.ndarray | None = None) -> np.ndarray:
        """The goal mask for ``frame`` (3xHxW, this env's camera at ``step``, seen from ``pose``)."""
        started = time.thread_time()  # CPU time: what it takes from the actor, however loaded the machine
        env = self.envs[env_id]
        try:
            return self._mask(env, state, step, frame, pose)
        finally:
            self.seconds += time.thread_time() - started
            self.steps += 1
            self.tracked_steps += env.tracked

    def _count_lost(self, why: str) -> None:
        self.lost[why] = self.lost.get(why, 0) + 1

    def _remember(self, env: Any, step: int, frame: np.ndarray, pose: np.ndarray | None) -> None:
        raise NotImplementedError

    def _mask(self, env: Any, state: Any, step: int, frame: np.ndarray, pose: np.ndarray | None) -> np.ndarray:
        raise NotImplementedError

    def figures(self) -> dict[str, float]:
        return {
            "mask_tracked_steps": float(self.tracked_steps),
            "mask_track_lost": float(sum(self.lost.values())),
            "mask_track_cpu_ms": 1000.0 * self.seconds / max(1, self.steps),
            **{f"mask_track_lost/{why}": float(n) for why, n in self.lost.items()},
        }

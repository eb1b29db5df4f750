"""Other scenes than the built-in task's, as a researcher's env would plug in.

- ``gcrl_test/DarkTable-v0``: the reach-and-grasp task on a dark blue table (the built-in
  table is light wood), written as a plain ``gymnasium.Env`` around the task: no
  ``step_deferring_frames`` or ``render_frames``, so the actor steps it as any gymnasium env.
- ``gcrl_test/NoBoxes-v0``: the same, its ``info`` without ``gt_boxes``: a run whose masks
  come from the detector service must refuse it as it starts, naming the key.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import register, registry

from actors.sim.env import ReachGraspEnv
from protocol.config import EnvConfig

DARK_TABLE_ID = "gcrl_test/DarkTable-v0"
NO_BOXES_ID = "gcrl_test/NoBoxes-v0"
DARK_BLUE = (0.08, 0.12, 0.45, 1.0)


class DarkTableEnv(gym.Env):
    """The built-in task with its table painted dark blue; everything else passes through."""

    metadata = {"render_modes": []}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None) -> None:
        self.task = ReachGraspEnv(config)
        model = self.task.model
        model.mat_rgba[model.material("table").id] = DARK_BLUE  # read at every render
        self.observation_space, self.action_space = self.task.observation_space, self.task.action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        return self.task.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple:
        return self.task.step(action)

    def close(self) -> None:
        self.task.close()


class NoBoxesEnv(DarkTableEnv):
    """Its ``info`` lacks ``gt_boxes``."""

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        obs, info = super().reset(seed=seed, options=options)
        info.pop("gt_boxes")
        return obs, info

    def step(self, action: Any) -> tuple:
        obs, reward, terminated, truncated, info = super().step(action)
        info.pop("gt_boxes")
        return obs, reward, terminated, truncated, info


for env_id, entry_point in ((DARK_TABLE_ID, DarkTableEnv), (NO_BOXES_ID, NoBoxesEnv)):
    if env_id not in registry:
        register(id=env_id, entry_point=entry_point, max_episode_steps=None)

"""Observation and action shapes implied by an env config.

The env (in ``actors``) produces exactly these; the learner builds its network from them
without running a simulator. ``tests/test_env.py`` holds the two to each other.
"""

from __future__ import annotations

from protocol.config import ALL_OBJECTS, EnvConfig

ARM_JOINTS = 6
PROPRIO_WITHOUT_TIME = 2 * (ARM_JOINTS + 1)  # positions and velocities of 6 arm joints + gripper


def observation_shapes(cfg: EnvConfig) -> dict[str, tuple[int, ...]]:
    size = cfg.image_size
    shapes: dict[str, tuple[int, ...]] = {
        "rgb": (3, size, size),
        "proprio": (PROPRIO_WITHOUT_TIME + (1 if cfg.proprio_time else 0),),
    }
    if cfg.goal_mode == "onehot":
        shapes["goal_onehot"] = (len(ALL_OBJECTS),)
    elif cfg.goal_mode == "image":
        shapes["goal_image"] = (3, size, size)
    else:
        shapes["goal_mask"] = (1, size, size)
    return shapes


def action_dim(cfg: EnvConfig) -> int:
    return ARM_JOINTS + 1 if cfg.control == "joint_velocity" else 4

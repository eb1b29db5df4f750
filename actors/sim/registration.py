"""Gymnasium registration, found through the ``gymnasium.envs`` entry point in pyproject.toml."""

from __future__ import annotations

ENV_ID = "gcrl/ReachGrasp-v0"


def register_envs() -> None:
    """Register ``gcrl/ReachGrasp-v0``; its kwargs are EnvConfig fields (and ``config``)."""
    from gymnasium.envs.registration import register, registry

    if ENV_ID in registry:
        return
    register(
        id=ENV_ID,
        entry_point="actors.sim.env:ReachGraspEnv",
        max_episode_steps=None,  # the env truncates itself at EnvConfig.max_steps
        disable_env_checker=False,
    )

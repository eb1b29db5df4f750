"""The env a run names, built from its config and checked against what the system reads of it.

``env.id`` is a gymnasium id (default ``actors.sim:gcrl/ReachGrasp-v0``, the built-in
task). Its ``module:`` part is imported first, in every process that builds the env, so a
module of one's own that calls ``gymnasium.register`` is all a new env needs; the entry
point is called with ``config=`` the run's ``EnvConfig``. The actors (training and
``gcrl eval``'s), ``gcrl demo`` and the SB3 baseline build their envs here.

The contract (docs/ARCHITECTURE.md, "Env") is checked once as the env is built: its
spaces, one ``reset``'s observation and the ``info`` keys and methods this run's parts
read (the table below says which part reads what). What is missing is named in one
``EnvContractError``, a ``ConfigError``: a launched actor exits with status 78 and the
launcher stops the run with that message, instead of failing on the first step that reads it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from protocol.config import EnvConfig, SystemConfig
from protocol.config_loading import ConfigError

BUILT_IN_ENV_ID = "actors.sim:gcrl/ReachGrasp-v0"

# Every info key some part reads, and who. An env gives them after reset and every step.
INFO_EVERY_RUN = {
    "goal": "read by the actor: the episode's summary, per-object success rates",
    "prompt": "read by the actor: the episode's summary, the detector's text prompt",
    "objects": "read by the actor: the episode's summary, the objects on the table",
    "success": "read by the actor and the archive: the episode's outcome",
    "touched": "read by the actor and the archive",
    "distance": "read by the archive: each step's record",
}
INFO_DETECTOR = {  # masks from the detector service (env.goal_mode "mask", actors.mask_sync not "gt_local")
    "gt_boxes": "read by mask requests: what oracle backends answer with and replies are judged by",
    "gt_labels": "read by mask requests: the prompts of gt_boxes",
    "n_objects": "read by mask requests",
}
INFO_POSE = {"camera_pose": "read by actors.mask_tracking 'pose' and 'fused': the wrist camera's pose, float (12,)"}
INFO_EXPERT = {
    "goal_box": "read by gcrl demo and the scripted expert's archive: the goal's box",
    "seed": "read by the scripted expert's archive: the episode's seed",
    "n_objects": "read by the scripted expert's archive",
}


@dataclass(frozen=True)
class EnvNeeds:
    """What one use of the env reads: info keys and methods, each with who reads it."""

    info: dict[str, str] = field(default_factory=lambda: dict(INFO_EVERY_RUN))
    methods: dict[str, str] = field(default_factory=dict)


def needs_of(config: SystemConfig) -> EnvNeeds:
    """What a run's actors read of their envs, by the run's settings."""
    info, methods = dict(INFO_EVERY_RUN), {}
    if config.uses_detector_service:
        info.update(INFO_DETECTOR)
        if config.detector_frame_size != config.env.image_size:
            methods["render_detector_frame"] = (f"called by mask requests: the frame at env.detector_size "
                                                f"({config.env.detector_size} px) that detector.backend "
                                                f"{config.detector.backend!r} looks at")
        if config.actors.mask_tracking in ("pose", "fused"):
            info.update(INFO_POSE)
    return EnvNeeds(info, methods)


# The scripted expert (gcrl demo, the expert archive) drives the built-in robot through these:
# the built-in task or a variant of it (a subclass) only.
EXPERT_NEEDS = EnvNeeds({**INFO_EVERY_RUN, **INFO_EXPERT}, {
    name: "called by the scripted expert (gcrl demo, the expert archive), which drives the built-in robot"
    for name in ("grasp_point", "pinch_position", "_ik_velocity")})


class EnvContractError(ConfigError):
    """The env ``env.id`` names lacks what the run reads of it."""


class FramesAsTheyCome(gym.Wrapper):
    """An env without ``step_deferring_frames`` / ``render_frames``, as the actor drives one:
    its ``step`` renders as it goes and there is nothing left to render after. Every other
    attribute is the env's own (``render_detector_frame``, ...)."""

    def step_deferring_frames(self, action: Any) -> tuple:
        return self.env.step(action)

    def render_frames(self, obs: dict, info: dict) -> None:
        return None

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_") or name == "env":  # not set yet (e.g. while unpickling): never recurse
            raise AttributeError(name)
        return getattr(self.env, name)


def env_spec(env_id: str) -> Any:
    """The registered ``gymnasium`` spec of ``env_id`` (``module:`` part imported first)."""
    import importlib

    module, _, name = env_id.rpartition(":")
    try:
        if module:
            importlib.import_module(module)
        return gym.spec(name)
    except (ImportError, gym.error.Error) as exc:
        raise ConfigError(
            f"env.id = {env_id!r}: {type(exc).__name__}: {str(exc).rstrip('.')}. Name a gymnasium id registered by a module "
            f"this process can import, as 'module:Namespace/Name-v0' (the built-in task: {BUILT_IN_ENV_ID!r})"
        ) from exc


def make_env(config: EnvConfig, needs: EnvNeeds | None = None, render_mode: str | None = None,
             check: bool = True) -> Any:
    """The env ``config.id`` names, made with ``config=config``; checked against ``needs``
    (default: what every run reads) unless ``check`` is False.

    The env is returned unwrapped (``gym.make(...).unwrapped``): the actor calls the env's
    own methods, which gymnasium's wrappers do not pass on, and an env ends its episodes
    itself (truncated at ``config.max_steps``), so a spec's ``max_episode_steps`` and
    wrappers are not applied."""
    spec = env_spec(config.id)
    kwargs: dict[str, Any] = {"config": config}
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    env = gym.make(spec, disable_env_checker=True, **kwargs).unwrapped
    if not callable(getattr(env, "step_deferring_frames", None)) or not callable(getattr(env, "render_frames", None)):
        env = FramesAsTheyCome(env)
    if check:
        try:
            check_env(env, config, needs or EnvNeeds())
        except BaseException:
            env.close()
            raise
    return env


def make_envs(config: SystemConfig, n: int) -> list[Any]:
    """A run's actor's ``n`` envs; the first is checked against what this run reads."""
    envs = [make_env(config.env, needs_of(config))]
    try:
        envs += [make_env(config.env, check=False) for _ in range(n - 1)]
    except BaseException:
        for env in envs:
            env.close()
        raise
    return envs


def check_env(env: Any, config: EnvConfig, needs: EnvNeeds) -> None:
    """Raise an ``EnvContractError`` naming everything ``env`` lacks of the contract (one reset)."""
    from protocol.spaces import action_dim, observation_specs

    specs = observation_specs(config)
    problems = []
    space = getattr(env, "observation_space", None)
    spaces = getattr(space, "spaces", None)
    if not isinstance(spaces, dict) or set(spaces) != set(specs):
        problems.append(f"observation_space should be a Dict of {sorted(specs)} "
                        f"(protocol.spaces.observation_specs of the env config), not {space}")
    else:
        problems += [f"observation_space[{key!r}] is {spaces[key]}, should be shape {spec.shape} {spec.dtype}"
                     for key, spec in specs.items()
                     if tuple(spaces[key].shape) != spec.shape or np.dtype(spaces[key].dtype) != np.dtype(spec.dtype)]
    shape = tuple(getattr(getattr(env, "action_space", None), "shape", None) or ())
    if shape != (action_dim(config),):
        problems.append(f"action_space has shape {shape}, should be ({action_dim(config)},) for env.control = "
                        f"{config.control!r}")
    problems += grouped("no method", [(f"{name}()", why) for name, why in needs.methods.items()
                                      if not callable(getattr(env, name, None))])
    obs, info = env.reset(seed=0)
    for key, spec in specs.items():
        value = None if not isinstance(obs, dict) else obs.get(key)
        if value is None:
            problems.append(f"the observation after reset lacks {key!r}")
        elif np.shape(value) != spec.shape or np.asarray(value).dtype != np.dtype(spec.dtype):
            problems.append(f"obs[{key!r}] after reset is {np.asarray(value).dtype} {np.shape(value)}, "
                            f"should be {spec.dtype} {spec.shape}")
    info = info if isinstance(info, dict) else {}
    problems += grouped("info after reset lacks", [(repr(key), why) for key, why in needs.info.items()
                                                   if key not in info])
    if "camera_pose" in needs.info and "camera_pose" in info and np.shape(info["camera_pose"]) != (12,):
        problems.append(f"info['camera_pose'] has shape {np.shape(info['camera_pose'])}, should be (12,): the "
                        "camera's position, then its rotation row-major, camera axes as columns (it looks down its -z)")
    if problems:
        own = env.env if isinstance(env, FramesAsTheyCome) else env
        name = f"{type(own).__module__}.{type(own).__qualname__}"
        raise EnvContractError(
            f"env.id = {config.id!r} ({name}) does not keep the env contract (docs/ARCHITECTURE.md, \"Env\"): "
            + "; ".join(problems) + ". Give the env what is missing, or run it with settings that do not read it")


def grouped(what: str, missing: list[tuple[str, str]]) -> list[str]:
    """``what`` followed by the names that share a reason, one entry per reason."""
    reasons: dict[str, list[str]] = {}
    for name, why in missing:
        reasons.setdefault(why, []).append(name)
    return [f"{what} {', '.join(names)} ({why})" for why, names in reasons.items()]

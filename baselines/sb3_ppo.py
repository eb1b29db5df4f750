"""The paper's stack as a baseline arm: stable-baselines3 PPO, every env step waiting for its mask.

The paper trained with SB3 PPO over vectorised envs whose every step called G.DINO before
the policy could act. Here the same loop runs against this project's detector service:
:class:`SynchronousDetectorMask` is a gymnasium wrapper that, at each reset and step, sends
the new frame to the service as a ``protocol`` ``MaskRequest`` over Zenoh (through the
actors' own :class:`~actors.masks.exchange.MaskExchange` and
:class:`~actors.masks.client.MaskClient`, so requests, replies and their counting are
gcrl's ``block`` path) and waits for the reply before returning the observation. SB3
drives ``actors.count x actors.envs_per_actor`` such envs through ``SubprocVecEnv``
(spawn), so one arm of ``benchmarks/experiments/time_to_success.py`` is this stack on the same task,
the same detector and the same number of envs as gcrl's actors.

What happens when there is no mask:

- no detector service at all when an env starts: ``RuntimeError`` naming the key it
  waited on and how to start one (an arm must not silently train on empty masks);
- a request refused or timed out during the run (``overloaded``, ``timeout``, ...): counted
  by ``MaskExchange`` (all kinds: ``info["mask_errors"]``, and ``mask_errors`` in
  metrics.csv), and the policy sees what ``actors.on_mask_error`` says, exactly as in
  gcrl's ``block`` mode: the last mask (empty at an episode's first step), whose age then
  grows and is logged as ``mask_age_mean`` / ``mask_age_max``, or an empty one.

It writes ``metrics.csv`` (``learner.metrics.MetricsLog``: one row per PPO update, the
columns gcrl's learner writes, named in ``protocol.metric_names``: ``env_steps``, ``wall_s``,
``recent_success_rate``, losses (``losses/policy_loss``, ...),
``collect_steps_per_s``, ``mask_age_mean``, ...), so ``gcrl report`` and the
time-to-success report read SB3 runs and gcrl runs alike. ``wall_s`` counts from the
moment the env processes are spawned (the detector is already starting, in parallel), as
the gcrl learner's clock counts from when it is ready to train, while its actors come up.

Hyperparameters follow the run's ``[learner]`` section wherever SB3 has the setting:
rollout ``steps_per_update`` (split over the envs: 4096 = 8 x 512 for cpu_learn),
``minibatch_size``, ``epochs``, ``learning_rate`` and ``clip_range`` with their schedules,
``gamma``, ``gae_lambda``, ``entropy_coef``, ``value_coef``, ``max_grad_norm``,
``normalize_advantages``, ``log_std_init``. The network is gcrl's own trunk
(``protocol.policy``: CNN over RGB + mask, 16 units over proprioception) with two
``hidden``-unit layers per head of ``learner.activation`` (tanh unless set), as gcrl's.
Where it differs, because SB3 does it its way:

- **initialisation**: always SB3's orthogonal init (gain sqrt 2 for the trunk and hidden
  layers, 0.01 for the action layer, 1 for the value layer), what gcrl does only with
  ``learner.init = "sb3"``; cpu_learn's gcrl runs use PyTorch's defaults with the action
  layer orthogonal at 0.01;
- **reward scale**: SB3 has no ``reward_scale``; rewards are multiplied by
  ``learner.reward_scale`` inside the env (after the episode return is recorded unscaled).
  With advantages normalised per minibatch this changes the value loss only, which is
  what gcrl's setting does;
- **on-policy and synchronous**: no policy lag, so gcrl's ratio clamp and stale-sample
  dropping have nothing to do; SB3 bootstraps truncated episodes from their final
  observation as gcrl does;
- **no archive** (gcrl arms in the time-to-success harness run with ``archive.enabled =
  false`` too).

Usage: ``python -m baselines.sb3_ppo CONFIG [--set key=value ...] [--fresh]``; the run
directory is ``run.dir`` (default ``runs/<run.id>``). The config must say
``actors.mask_sync = "block"`` and ``env.goal_mode = "mask"`` (what this stack is).
"""

from __future__ import annotations

import argparse
import logging
import math
import multiprocessing as mp
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

from protocol.metric_names import PPO, Episodes
from protocol.metric_names import Actor as ActorFigures
from protocol.metric_names import Learner as M
from protocol.policy import GoalConditionedPolicy

log = logging.getLogger("gcrl.sb3")
SERVICE_WAIT_S = 60.0  # a detector on a loaded 2-core machine can take this long to come up
MODEL_NAME = "sb3_model.zip"


class SynchronousDetectorMask(gym.Wrapper):
    """Each reset and step waits for the detector service's mask of the frame it returns.

    ``connect`` are the Zenoh endpoints of the service (or of a router in front of it).
    ``info`` gains ``mask_age`` (steps since the frame of the mask shown; 0 unless a
    request failed), ``mask_errors`` (refused or timed-out requests so far, this env) and
    ``detector_latency_ms`` (queue + inference of the newest reply).
    """

    def __init__(self, env: gym.Env, config: Any, connect: list[str], env_index: int = 0,
                 service_wait_s: float = SERVICE_WAIT_S) -> None:
        super().__init__(env)
        from actors.masks.client import MaskClient, wait_for_service
        from actors.masks.exchange import MaskExchange
        from protocol import keys
        from protocol.session import open_session

        if config.env.goal_mode != "mask":
            raise ValueError(f"env.goal_mode = {config.env.goal_mode!r}: the synchronous detector wrapper "
                             "needs goal_mode = 'mask'")
        self.session = open_session(config.zenoh, listen=[], connect=list(connect))
        if not wait_for_service(self.session, config.run.id, timeout_s=service_wait_s):
            self.session.close()
            raise RuntimeError(
                f"no detector service answered on {keys.mask_requests(config.run.id)} via {connect} within "
                f"{service_wait_s:.0f} s: start one for run id {config.run.id!r} "
                f"(gcrl detector CONFIG --set run.id={config.run.id}) or fix the endpoints")
        client = MaskClient(self.session, config.run.id, timeout_s=config.actors.mask_timeout_s,
                            frame_encoding=config.detector.frame_encoding)
        self.masks = MaskExchange(client, config, actor_id=env_index, n_envs=1)
        self.episode = -1
        self.step_in_episode = 0

    def _with_mask(self, obs: dict, info: dict) -> tuple[dict, dict]:
        self.masks.send(0, self.env.unwrapped, obs, info, self.episode, self.step_in_episode)
        self.masks.wait(0, None)  # always returns: by the reply, or by mask_timeout_s (counted)
        state = self.masks.envs[0]
        obs = dict(obs)
        obs["goal_mask"] = state.mask
        info = dict(info)
        info["mask_age"] = state.age(self.step_in_episode)
        info["mask_errors"] = sum(self.masks.errors.values())  # every kind, as gcrl's mask_errors
        info["detector_latency_ms"] = state.latency_ms
        return obs, info

    def reset(self, **kwargs: Any) -> tuple[dict, dict]:
        obs, info = self.env.reset(**kwargs)
        self.episode += 1
        self.step_in_episode = 0
        self.masks.envs[0].new_episode()
        return self._with_mask(obs, info)

    def step(self, action: Any) -> tuple[dict, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.step_in_episode += 1
        obs, info = self._with_mask(obs, info)
        return obs, reward, terminated, truncated, info

    def close(self) -> None:
        try:
            super().close()
        finally:
            self.session.close()


class EpisodeRecorder(gym.Wrapper):
    """Puts the finished episode's summary in ``info["episode_summary"]``, and scales rewards.

    The return is recorded unscaled (the figure every report shows); the reward handed to
    PPO is multiplied by ``reward_scale`` (gcrl's ``learner.reward_scale``, see the module doc).
    """

    def __init__(self, env: gym.Env, reward_scale: float = 1.0) -> None:
        super().__init__(env)
        self.reward_scale = reward_scale
        self._return, self._length, self._touched, self._goal = 0.0, 0, False, ""

    def reset(self, **kwargs: Any) -> tuple[dict, dict]:
        obs, info = self.env.reset(**kwargs)
        self._return, self._length, self._touched, self._goal = 0.0, 0, False, str(info.get("goal", ""))
        return obs, info

    def step(self, action: Any) -> tuple[dict, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(np.clip(action, -1.0, 1.0))
        self._return += float(reward)
        self._length += 1
        self._touched = self._touched or bool(info["touched"])
        if terminated or truncated:
            info = dict(info)
            info["episode_summary"] = {"episode_return": self._return, "length": self._length,
                                       "success": bool(info["success"]), "touched": self._touched,
                                       "goal": self._goal}
        return obs, float(reward) * self.reward_scale, terminated, truncated, info


class EnvFactory:
    """Builds one wrapped env inside a SubprocVecEnv worker (picklable: the config travels as a dict)."""

    def __init__(self, config_data: dict, connect: list[str], env_index: int) -> None:
        self.config_data, self.connect, self.env_index = config_data, connect, env_index

    def __call__(self) -> gym.Env:
        os.environ.setdefault("MUJOCO_GL", "egl")
        torch.set_num_threads(1)  # the worker only steps MuJoCo; the learner owns the cores
        from actors.env_factory import make_env, needs_of
        from protocol.config import SystemConfig
        from protocol.config_loading import from_dict

        config = from_dict(SystemConfig, dict(self.config_data))
        env = SynchronousDetectorMask(make_env(config.env, needs_of(config)), config, self.connect, self.env_index)
        return EpisodeRecorder(env, config.learner.reward_scale)


class GcrlTrunk(BaseFeaturesExtractor):
    """gcrl's policy trunk (``protocol.policy``) as SB3's features extractor: same layers, same sizes.

    It scales images by 1/255 itself, so the SB3 policy is built with ``normalize_images=False``.
    """

    def __init__(self, observation_space: gym.spaces.Dict, vector_features: int = 16,
                 image_features: int = 256) -> None:
        super().__init__(observation_space, image_features + vector_features)
        shapes = {k: tuple(s.shape) for k, s in observation_space.spaces.items()}
        gcrl = GoalConditionedPolicy(shapes, action_dim=1, vector_features=vector_features,
                                     image_features=image_features)
        self.image_keys, self.vector_keys = gcrl.image_keys, gcrl.vector_keys
        self.cnn, self.image_head, self.vector_head = gcrl.cnn, gcrl.image_head, gcrl.vector_head
        # SB3's orthogonal init cannot view channels-last weights; they go back to it after (channels_last).
        self.cnn.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]

    def channels_last(self) -> None:
        """The CNN's weights channels-last, as gcrl's (10-15% faster on CPU; same values)."""
        self.cnn.to(memory_format=torch.channels_last)  # type: ignore[call-overload]

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        images, vectors = GoalConditionedPolicy.model_inputs(self, observations)  # type: ignore[arg-type]
        return GoalConditionedPolicy.features_of(self, images, vectors)  # type: ignore[arg-type]


@dataclass
class FinishedEpisode:
    """What ``learner.metrics.episode_figures`` reads of an episode."""

    episode_return: float
    length: int
    success: bool
    touched: bool
    goal: str
    eval: bool = False


class MetricsCallback(BaseCallback):
    """One metrics.csv row per PPO update (after it trained), and the run's time budget."""

    TRAIN_KEYS = {"train/policy_gradient_loss": PPO.POLICY_LOSS, "train/value_loss": PPO.VALUE_LOSS,
                  "train/approx_kl": PPO.APPROX_KL, "train/clip_fraction": PPO.CLIP_FRACTION,
                  "train/explained_variance": PPO.EXPLAINED_VARIANCE, "train/loss": PPO.TOTAL_LOSS}

    def __init__(self, metrics: Any, started: float, time_budget_s: float, total_steps: int) -> None:
        super().__init__()
        self.metrics, self.started, self.time_budget_s, self.total_steps = metrics, started, time_budget_s, total_steps
        self.updates = 0
        self.episodes: list[FinishedEpisode] = []
        self.mask_ages: list[int] = []
        self.latencies: list[float] = []
        self.mask_errors: dict[int, int] = {}
        self.collected: dict[str, float] | None = None  # the rollout waiting for its update
        self.cycle_started = started
        self.rollout_started = started
        self.stop_reason = ""

    def _on_rollout_start(self) -> None:
        self._log_trained_rollout()
        self.rollout_started = time.monotonic()

    def _on_step(self) -> bool:
        for i, info in enumerate(self.locals["infos"]):
            self.mask_ages.append(int(info.get("mask_age", 0)))
            self.latencies.append(float(info.get("detector_latency_ms", math.nan)))
            self.mask_errors[i] = int(info.get("mask_errors", 0))
            if "episode_summary" in info:
                self.episodes.append(FinishedEpisode(**info["episode_summary"]))
        if self.time_budget_s and time.monotonic() - self.started >= self.time_budget_s:
            self.stop_reason = f"time budget {self.time_budget_s:.0f} s spent"
            return False  # SB3 drops the unfinished rollout: only trained steps are counted
        return True

    def _on_rollout_end(self) -> None:
        latencies = [x for x in self.latencies if math.isfinite(x) and x > 0]
        self.collected = {
            M.ENV_STEPS: float(self.num_timesteps), "collect_s": time.monotonic() - self.rollout_started,
            M.MASK_AGE_MEAN: float(np.mean(self.mask_ages)) if self.mask_ages else 0.0,
            M.MASK_AGE_MAX: float(np.max(self.mask_ages)) if self.mask_ages else 0.0,
            **({M.DETECTOR_LATENCY_MS: float(np.mean(latencies))} if latencies else {}),
        }
        self.train_started = time.monotonic()

    def _on_training_end(self) -> None:
        self._log_trained_rollout()
        if not self.stop_reason:
            self.stop_reason = f"total_steps {self.total_steps} trained"

    def _log_trained_rollout(self) -> None:
        from learner.metrics import episode_figures

        if self.collected is None:
            return
        now = time.monotonic()
        collected, self.collected = self.collected, None
        steps = int(self.model.n_steps * self.model.n_envs)
        self.updates += 1
        self.metrics.add_episodes(self.episodes)
        logged = self.model.logger.name_to_value
        cycle_s = now - self.cycle_started
        update_s = now - self.train_started
        row = {
            M.UPDATE: float(self.updates), M.VERSION: float(self.updates), M.ENV_STEPS: collected[M.ENV_STEPS],
            M.WALL_S: now - self.started,
            **{ours: float(logged[theirs]) for theirs, ours in self.TRAIN_KEYS.items() if theirs in logged},
            M.COLLECT_STEPS_PER_S: steps / max(cycle_s, 1e-9),  # per second of the whole cycle, as gcrl's
            M.LEARN_STEPS_PER_S: steps / max(update_s, 1e-9), M.UPDATE_S: update_s,
            M.LAG_MIN: 0.0, M.LAG_MEAN: 0.0, M.LAG_MAX: 0.0,  # synchronous: always the current policy
            M.MASK_AGE_MEAN: collected[M.MASK_AGE_MEAN], M.MASK_AGE_MAX: collected[M.MASK_AGE_MAX],
            ActorFigures.MASK_ERRORS: float(sum(self.mask_errors.values())),
            **({M.DETECTOR_LATENCY_MS: collected[M.DETECTOR_LATENCY_MS]} if M.DETECTOR_LATENCY_MS in collected else {}),
            **episode_figures(self.episodes), **self.metrics.recent(),
        }
        if "train/entropy_loss" in logged:
            row[PPO.ENTROPY] = -float(logged["train/entropy_loss"])  # SB3 logs the loss term, -entropy
        self.metrics.log(row)
        self.cycle_started = now
        success = row.get(Episodes.RECENT_SUCCESS_RATE)
        log.info("update %d: %d steps trained, %.1f min, %.1f steps/s, success (last 100) %s", self.updates,
                 int(row[M.ENV_STEPS]), row[M.WALL_S] / 60, row[M.COLLECT_STEPS_PER_S],
                 "n/a" if success is None else f"{success:.2f}")
        self.episodes, self.mask_ages, self.latencies = [], [], []


def sb3_hyperparameters(config: Any) -> dict[str, Any]:
    """PPO's keyword arguments from the run's [learner] section (see the module doc for what differs)."""
    cfg = config.learner
    n_envs = config.actors.count * config.actors.envs_per_actor
    if cfg.steps_per_update % n_envs:
        raise ValueError(f"learner.steps_per_update = {cfg.steps_per_update} is not a multiple of the "
                         f"{n_envs} envs (actors.count x actors.envs_per_actor); SB3 collects n_steps per env")

    def schedule(value: float, kind: str) -> Any:
        return value if kind == "constant" else (lambda remaining: value * remaining)  # SB3: 1 -> 0

    return dict(
        n_steps=cfg.steps_per_update // n_envs, batch_size=cfg.minibatch_size, n_epochs=cfg.epochs,
        learning_rate=schedule(cfg.learning_rate, cfg.lr_schedule),
        clip_range=schedule(cfg.clip_range, cfg.clip_schedule), gamma=cfg.gamma, gae_lambda=cfg.gae_lambda,
        ent_coef=cfg.entropy_coef, vf_coef=cfg.value_coef, max_grad_norm=cfg.max_grad_norm,
        normalize_advantage=cfg.normalize_advantages, seed=config.run.seed,
        device="cpu" if cfg.device == "auto" and not torch.cuda.is_available() else
        ("cuda" if cfg.device == "auto" else cfg.device),
        policy_kwargs=dict(
            features_extractor_class=GcrlTrunk,
            features_extractor_kwargs=dict(vector_features=cfg.vector_features),
            net_arch=dict(pi=[cfg.hidden] * 2, vf=[cfg.hidden] * 2),
            activation_fn=torch.nn.ReLU if getattr(cfg, "activation", "tanh") == "relu" else torch.nn.Tanh,
            log_std_init=cfg.log_std_init, normalize_images=False,
        ),
    )


def serve_detector(config_data: dict) -> None:
    """Target of the spawned detector process: the real service, until SIGTERM."""
    from detector_service.service import main
    from protocol.config import SystemConfig
    from protocol.config_loading import from_dict

    sys.exit(main(from_dict(SystemConfig, config_data)))


def start_detector(config: Any) -> tuple[Any, list[str]]:
    """The detector service in a spawned process on a free loopback port -> (process, endpoints)."""
    from protocol.config import SystemConfig
    from protocol.config_loading import apply_overrides, from_dict, to_dict
    from protocol.session import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    data = apply_overrides(to_dict(config), [f"zenoh.listen=['{endpoint}']", "zenoh.connect=[]"])
    process = mp.get_context("spawn").Process(target=serve_detector, args=(to_dict(from_dict(SystemConfig, data)),),
                                              name="sb3-detector")
    process.start()
    return process, [endpoint]


def stop_detector(process: Any) -> None:
    if process.is_alive():
        process.terminate()  # the service stops on SIGTERM
        process.join(15)
    if process.is_alive():
        process.kill()
        process.join(5)


def train(config: Any) -> dict[str, Any]:
    """Train until ``run.total_steps`` or ``run.time_budget_s``; -> a summary (also in sb3_run.json)."""
    import json

    import tomli_w
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import SubprocVecEnv

    from learner.metrics import MetricsLog
    from protocol.config_loading import to_dict

    if config.env.goal_mode != "mask" or config.actors.mask_sync != "block":
        raise ValueError("the SB3 stack waits for every frame's mask: set env.goal_mode='mask' and "
                         f"actors.mask_sync='block' (got {config.env.goal_mode!r} / {config.actors.mask_sync!r})")
    run_dir = Path(config.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "config.toml", "wb") as f:
        tomli_w.dump(to_dict(config), f)
    torch.set_num_threads(config.learner.torch_threads or 1)
    hyper = sb3_hyperparameters(config)
    n_envs = config.actors.count * config.actors.envs_per_actor
    detector, connect = start_detector(config)
    vec = None
    try:
        factories = [EnvFactory(to_dict(config), connect, i) for i in range(n_envs)]
        started = time.monotonic()  # the run's clock (see the module doc)
        vec = SubprocVecEnv(factories, start_method="spawn")  # never fork a process that uses Zenoh
        model = PPO("MultiInputPolicy", vec, verbose=0, **hyper)
        model.policy.features_extractor.channels_last()
        model.set_logger(Logger(folder=None, output_formats=[]))  # SB3's figures reach MetricsLog; no SB3-* dir in /tmp
        metrics = MetricsLog(run_dir, tensorboard=False)
        callback = MetricsCallback(metrics, started, config.run.time_budget_s, config.run.total_steps)
        log.info("SB3 PPO: %d envs (SubprocVecEnv, spawn), n_steps %d per env, minibatch %d, %d epochs; "
                 "masks from the detector service, synchronously", n_envs, hyper["n_steps"], hyper["batch_size"],
                 hyper["n_epochs"])
        model.learn(total_timesteps=config.run.total_steps, callback=callback)
        model.save(run_dir / MODEL_NAME)
        metrics.close()
        summary = {"stack": "sb3", "stop_reason": callback.stop_reason, "updates": callback.updates,
                   "env_steps": int(metrics.rows[-1]["env_steps"]) if metrics.rows else 0,
                   "wall_s": time.monotonic() - started, "n_envs": n_envs,
                   "hyperparameters": {k: v for k, v in hyper.items() if isinstance(v, (int, float, str, bool))}}
        (run_dir / "sb3_run.json").write_text(json.dumps(summary, indent=1))
        log.info("stopped: %s", callback.stop_reason)
        return summary
    finally:
        if vec is not None:
            vec.close()
        stop_detector(detector)


def main(argv: list[str] | None = None) -> int:
    from protocol.config import SystemConfig
    from protocol.config_loading import add_config_arguments, config_from_args

    parser = argparse.ArgumentParser(prog="python -m baselines.sb3_ppo", description=__doc__.splitlines()[0])
    add_config_arguments(parser)
    parser.add_argument("--fresh", action="store_true",
                        help="move an earlier (interrupted) attempt's metrics.csv aside and start again")
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    config = config_from_args(SystemConfig, args)
    logging.basicConfig(level=config.run.log_level.upper(), format="%(asctime)s %(name)s %(message)s")
    metrics_csv = Path(config.run_dir) / "metrics.csv"
    if metrics_csv.is_file():
        if not args.fresh:
            print(f"{metrics_csv} exists (an earlier attempt): SB3 runs do not resume; pass --fresh to move it "
                  "aside and train again, or give another run.dir", file=sys.stderr)
            return 2
        shutil.move(str(metrics_csv), str(metrics_csv.with_name(f"metrics.interrupted-{int(time.time())}.csv")))
    train(config)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The scripted expert's episodes written as a rollout archive, as an actor writes its own.

``gcrl demo --archive DIR`` and ``benchmarks/experiments/bc_from_archive.py`` use it: the archive is
the same MCAP an actor writes (``DIR/rollouts/actor0-train-0000.mcap``, the run's whole
config in its metadata), so ``gcrl inspect``, ``gcrl export`` and
``protocol.archive.iter_episodes`` read it like a training run's. The expert is not a
policy: its steps carry policy version -1, log-probability and value 0.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

EXPERT_POLICY_VERSION = -1  # no learned policy acted; inspect counts versions >= 0 only


def archive_expert_episodes(config: Any, run_dir: str | Path, episodes: int, seed: int = 0,
                            on_episode: Any = None) -> list:
    """Play ``episodes`` expert episodes of ``config.env`` (seeds ``seed``, ``seed + 1``, ...) and
    archive them under ``run_dir/rollouts``; returns their ``EpisodeSummary``s."""
    import numpy as np

    from actors.env_factory import EXPERT_NEEDS, make_env
    from actors.sim import ScriptedGrasper
    from protocol.archive import RolloutWriter
    from protocol.config_loading import to_dict
    from protocol.messages import EpisodeSummary, StepRecord

    env = make_env(config.env, EXPERT_NEEDS)
    expert = ScriptedGrasper()
    archive_cfg = dataclasses.replace(config.archive, enabled=True, every_k_episodes=1, only_eval=False)
    detector_frame = (config.env.detector_size, config.env.detector_size)
    summaries = []
    try:
        with RolloutWriter(Path(run_dir) / "rollouts", config.run.id, 0, to_dict(config), archive_cfg) as writer:
            for episode in range(episodes):
                obs, info = env.reset(seed=seed + episode)
                expert.reset(env)
                episode_return, step = 0.0, 0
                while True:
                    action = np.asarray(expert.act(env), np.float32)
                    next_obs, reward, terminated, truncated, next_info = env.step(action)
                    record = StepRecord(
                        actor_id=0, env_id=0, episode=episode, step=step, action=action.tolist(),
                        reward=float(reward), terminated=bool(terminated), truncated=bool(truncated),
                        proprio=obs["proprio"].tolist(), policy_version=EXPERT_POLICY_VERSION, log_prob=0.0,
                        value=0.0, mask_age=int(info.get("mask_age", 0)), success=bool(next_info["success"]),
                        touched=bool(next_info["touched"]), distance=float(next_info.get("distance", 0.0)))
                    box = info["goal_box"]
                    writer.write_step(0, episode, step, obs, record, boxes=None if box is None else box[None],
                                      box_labels=[info["prompt"]], frame_size=detector_frame)
                    episode_return += float(reward)
                    obs, info, step = next_obs, next_info, step + 1
                    if terminated or truncated:
                        break
                summary = EpisodeSummary(
                    actor_id=0, env_id=0, episode=episode, seed=int(info["seed"]), goal=info["goal"],
                    prompt=info["prompt"], objects=list(info["objects"]), n_objects=int(info["n_objects"]),
                    episode_return=episode_return, length=step, success=bool(info["success"]),
                    touched=bool(info["touched"]), terminated=bool(terminated),
                    policy_version_first=EXPERT_POLICY_VERSION, policy_version_last=EXPERT_POLICY_VERSION)
                writer.end_episode(summary, final_obs=obs)
                summaries.append(summary)
                if on_episode is not None:
                    on_episode(summary)
    finally:
        env.close()
    return summaries


def run_demo_archive(args: Any) -> int:
    """``gcrl demo --archive DIR``: the demo's settings, archived instead of rendered to video."""
    from protocol.config import SystemConfig

    objects = args.objects if args.objects in ("train", "ood", "all") else args.objects.split(",")
    base = SystemConfig()
    # mask_sync gt_local: the masks are the env's ground truth, computed where the episode ran
    # (the config then says env.mask_source = 'gt', as a gt_local run's archive does).
    config = dataclasses.replace(
        base, run=dataclasses.replace(base.run, id=Path(args.archive).name or "demo", dir=str(args.archive)),
        env=dataclasses.replace(base.env, objects=objects, n_objects=args.n_objects, control=args.control,
                                image_size=args.image_size, max_steps=args.max_steps,
                                **({"id": args.env} if getattr(args, "env", None) else {})),
        actors=dataclasses.replace(base.actors, mask_sync="gt_local"))

    def say(s: Any) -> None:
        print(f"episode {s.episode}: goal {s.goal!r} among {s.objects}: "
              f"{'success' if s.success else 'no success'} after {s.length} steps")

    summaries = archive_expert_episodes(config, args.archive, args.episodes, seed=args.seed, on_episode=say)
    wins = sum(s.success for s in summaries)
    print(f"success {wins}/{len(summaries)}")
    print(f"wrote {Path(args.archive) / 'rollouts'} (see `gcrl inspect {args.archive}`; "
          f"`gcrl export {args.archive} --format minari --out DIR` makes a Minari dataset of it)")
    return 0

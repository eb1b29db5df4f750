"""What archiving costs an actor: collection steps/s with the archive on and off, side by side.

Steps the real MuJoCo env (``actors.sim``) with random actions, in alternating rounds of
archive off / archive on (background writer thread, the default) / archive on written
synchronously, so the machine's load hits every mode alike. Random actions skip policy
inference, so the env step is cheaper than in training and the overhead ratio here is an
upper bound. Then, per image encoding (png, jpeg, raw), the synchronous writing time per
step and the bytes per step on disk.

    .venv/bin/python benchmarks/archive_overhead.py [--steps 300] [--rounds 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from protocol.archive import RolloutWriter  # noqa: E402
from protocol.config import ArchiveConfig, EnvConfig  # noqa: E402
from protocol.messages import EpisodeSummary, StepRecord  # noqa: E402


def make_env(cfg: EnvConfig):
    try:
        from actors.sim import ReachGraspEnv
    except ImportError:
        from actors.sim.env import ReachGraspEnv
    return ReachGraspEnv(cfg)


class Collector:
    """An actor's loop reduced to env stepping + (optionally) archiving."""

    def __init__(self, env, seed: int = 0):
        self.env, self.rng = env, np.random.default_rng(seed)
        self.episode, self.step_in_episode, self.ret = 0, 0, 0.0
        self.obs, self.info = env.reset(seed=seed)

    def run(self, steps: int, writer: RolloutWriter | None) -> tuple[float, float]:
        """Collect ``steps`` steps; return (wall seconds, seconds spent inside writer calls)."""
        env, archive_s = self.env, 0.0
        start = time.perf_counter()
        for _ in range(steps):
            action = self.rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            obs, reward, terminated, truncated, info = env.step(action)
            self.ret += float(reward)
            if writer is not None:
                t0 = time.perf_counter()
                record = StepRecord(actor_id=0, env_id=0, episode=self.episode, step=self.step_in_episode,
                                    action=action.tolist(), reward=float(reward), terminated=bool(terminated),
                                    truncated=bool(truncated), proprio=self.obs["proprio"].tolist(),
                                    policy_version=0, log_prob=0.0, value=0.0, mask_age=int(info["mask_age"]))
                box = self.info.get("goal_box")
                writer.write_step(0, self.episode, self.step_in_episode, self.obs, record,
                                  boxes=None if box is None else box[None], box_labels=[self.info["prompt"]],
                                  frame_size=(env.cfg.detector_size, env.cfg.detector_size))
                archive_s += time.perf_counter() - t0
            self.step_in_episode += 1
            self.obs, self.info = obs, info
            if terminated or truncated:
                if writer is not None:
                    t0 = time.perf_counter()
                    writer.end_episode(EpisodeSummary(
                        actor_id=0, env_id=0, episode=self.episode, seed=int(info["seed"]), goal=info["goal"],
                        prompt=info["prompt"], objects=list(info["objects"]), n_objects=int(info["n_objects"]),
                        episode_return=self.ret, length=self.step_in_episode, success=bool(info["success"]),
                        touched=bool(info["touched"]), terminated=bool(terminated), policy_version_first=0,
                        policy_version_last=0), final_obs=obs)
                    archive_s += time.perf_counter() - t0
                self.episode += 1
                self.step_in_episode, self.ret = 0, 0.0
                self.obs, self.info = env.reset(seed=self.episode)
        if writer is not None:
            t0 = time.perf_counter()
            writer.flush()  # the thread's backlog is part of the cost of this round
            archive_s += time.perf_counter() - t0
        return time.perf_counter() - start, archive_s


def bytes_on_disk(directory: Path) -> int:
    return sum(p.stat().st_size for p in directory.glob("*.mcap"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="env steps per mode per round")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds of every mode")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--json", default=None, help="write the figures as one flat JSON object here")
    args = parser.parse_args()

    env = make_env(EnvConfig(image_size=args.image_size, max_steps=100))
    collector = Collector(env)
    collector.run(20, None)  # warm up the renderer
    tmp = Path(tempfile.mkdtemp(prefix="archive-bench-"))
    modes = {"off": None, "thread": True, "sync": False}
    wall = dict.fromkeys(modes, 0.0)
    inside = dict.fromkeys(modes, 0.0)
    try:
        writers = {m: RolloutWriter(tmp / m, "bench", 0, {}, ArchiveConfig(image_encoding="png"), background=bg)
                   for m, bg in modes.items() if bg is not None}
        for _ in range(args.rounds):
            for mode in modes:
                seconds, archive_s = collector.run(args.steps, writers.get(mode))
                wall[mode] += seconds
                inside[mode] += archive_s
        for w in writers.values():
            w.close()
        n = args.steps * args.rounds
        results: dict[str, float] = {
            "env_steps_measured_per_mode": n,
            "image_size": args.image_size,
            "steps_per_s_archive_off": n / wall["off"],
            "steps_per_s_archive_on_thread": n / wall["thread"],
            "steps_per_s_archive_on_sync": n / wall["sync"],
            "ms_per_step_in_actor_thread": 1e3 * inside["thread"] / n,
            "ms_per_step_sync_write": 1e3 * inside["sync"] / n,
        }
        results["throughput_ratio_thread"] = results["steps_per_s_archive_on_thread"] / results["steps_per_s_archive_off"]
        results["throughput_ratio_sync"] = results["steps_per_s_archive_on_sync"] / results["steps_per_s_archive_off"]
        results["bytes_per_step_png"] = bytes_on_disk(tmp / "sync") / writers["sync"].steps_written

        # Per encoding: synchronous writing time and size, on the same recorded observations.
        frames = []
        c = Collector(make_env(EnvConfig(image_size=args.image_size, max_steps=100)), seed=1)
        for _ in range(min(200, args.steps)):
            frames.append(({k: v.copy() for k, v in c.obs.items()}, c.info))
            c.run(1, None)
        for encoding in ("png", "jpeg", "raw"):
            out = tmp / f"enc-{encoding}"
            w = RolloutWriter(out, "bench", 0, {}, ArchiveConfig(image_encoding=encoding), background=False)
            t0 = time.perf_counter()
            for step, (obs, _info) in enumerate(frames):
                record = StepRecord(actor_id=0, env_id=0, episode=0, step=step, action=[0.0] * 7, reward=0.0,
                                    terminated=False, truncated=False, proprio=obs["proprio"].tolist(),
                                    policy_version=0, log_prob=0.0, value=0.0, mask_age=0)
                w.write_step(0, 0, step, obs, record)
            results[f"ms_per_step_write_{encoding}"] = 1e3 * (time.perf_counter() - t0) / len(frames)
            w.close()
            results[f"bytes_per_step_{encoding}"] = bytes_on_disk(out) / len(frames)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    width = max(len(k) for k in results)
    for key, value in results.items():
        print(f"{key:<{width}}  {value:,.3f}" if isinstance(value, float) else f"{key:<{width}}  {value}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()

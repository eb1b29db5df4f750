"""What archiving costs an actor: collection steps/s with the archive on and off, side by side.

Steps the real MuJoCo env (``actors.sim``) with actions from the real policy network
(``protocol.policy``, one torch thread, as an actor runs it; ``--no-policy`` for random
actions, a cheaper step and so a harsher ratio), in short alternating rounds of archive off
/ archive on (background writer thread, the default) / archive on written synchronously, so
the machine's load hits every mode alike. Then, per image encoding (png, jpeg, raw), the synchronous writing time per
step and the bytes per step on disk; per chunk setting (1024, 256, 64 KiB; 256 without chunk
CRCs), the CPU of writing the same frames, in alternating rounds.

Last, the share of a whole actor's step: the launched system (detector service, learner
acknowledging without training, one actor archiving every step of every episode at
``--image-size``), the actor's CPU per env step split as its stats report it
(``actors/cpu_breakdown.py``): the archive's part against the whole step (env, policy,
masks, sending, Zenoh's threads), with the default settings and with ``archive.chunk_crc=false``.
``--system-seconds 0`` skips it.

    .venv/bin/python -m benchmarks.parts.archive_overhead [--steps 300] [--rounds 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from benchmarks.record import write_json
from protocol.archive import RolloutWriter
from protocol.config import ArchiveConfig, EnvConfig
from protocol.messages import EpisodeSummary, StepRecord


def make_env(cfg: EnvConfig):
    from actors.sim import ReachGraspEnv

    return ReachGraspEnv(cfg)


class Collector:
    """An actor's loop reduced to env stepping + (optionally) archiving."""

    def __init__(self, env, seed: int = 0, policy=None):
        self.env, self.rng, self.policy = env, np.random.default_rng(seed), policy
        self.episode, self.step_in_episode, self.ret = 0, 0, 0.0
        self.obs, self.info = env.reset(seed=seed)

    def run(self, steps: int, writer: RolloutWriter | None) -> tuple[float, float, float, float]:
        """Collect ``steps`` steps; return (wall s, process CPU s incl. the writer thread, s inside writer
        calls, s of those spent waiting for the writer thread's backlog at the end)."""
        env, archive_s, flush_s = self.env, 0.0, 0.0
        start, cpu_start = time.perf_counter(), time.process_time()
        for _ in range(steps):
            log_prob = value = 0.0
            if self.policy is None:
                action = self.rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            else:
                actions, log_probs, values = self.policy.act({k: v[None] for k, v in self.obs.items()})
                action = np.clip(actions[0], -1, 1).astype(np.float32)
                log_prob, value = float(log_probs[0]), float(values[0])
            obs, reward, terminated, truncated, info = env.step(action)
            self.ret += float(reward)
            if writer is not None:
                t0 = time.perf_counter()
                record = StepRecord(actor_id=0, env_id=0, episode=self.episode, step=self.step_in_episode,
                                    action=action.tolist(), reward=float(reward), terminated=bool(terminated),
                                    truncated=bool(truncated), proprio=self.obs["proprio"].tolist(),
                                    policy_version=0, log_prob=log_prob, value=value,
                                    mask_age=int(info["mask_age"]))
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
            flush_s = time.perf_counter() - t0
            archive_s += flush_s
        return time.perf_counter() - start, time.process_time() - cpu_start, archive_s, flush_s


def bytes_on_disk(directory: Path) -> int:
    return sum(p.stat().st_size for p in directory.glob("*.mcap"))


def share_of_actor_step(image_size: int, encoding: str, seconds: float,
                        extra: tuple[str, ...] = ()) -> dict[str, float]:
    """One launched actor archiving every step: its CPU per step by part, and the archive's share."""
    from benchmarks.system.system_throughput import CPU_PARTS, system_rate

    parts: dict[str, float] = {}
    system_rate([f"env.image_size={image_size}", "actors.count=1", "learner.epochs=0", "archive.enabled=true",
                 "archive.every_k_episodes=1", f"archive.image_encoding='{encoding}'", *extra], seconds,
                cpu_us_per_step=parts)
    if not parts:
        raise SystemExit("the launched actor collected no steps in the window: see a launch of the same "
                         "overrides with `gcrl launch` for why")
    total = sum(parts[p] for p in CPU_PARTS)
    figures = {f"actor_cpu_us_per_step_{p}": parts[p] for p in CPU_PARTS}
    figures["actor_cpu_us_per_step_total"] = total
    figures["archive_share_of_actor_step"] = parts["archive"] / total
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50, help="env steps per mode per round (short blocks, many"
                        " rounds: a shared machine's load drifts slower than a round)")
    parser.add_argument("--rounds", type=int, default=12, help="alternating rounds of every mode")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--encoding", default=ArchiveConfig().image_encoding, choices=["raw", "png", "jpeg"],
                        help="image encoding of the on/off comparison (default: the config default)")
    parser.add_argument("--no-policy", action="store_true", help="random actions instead of the policy network")
    parser.add_argument("--system-seconds", type=float, default=40.0,
                        help="measurement window of the launched system (0: skip that part)")
    parser.add_argument("--json", default=None, help="write the figures as one flat JSON object here")
    args = parser.parse_args()

    env_cfg = EnvConfig(image_size=args.image_size, max_steps=100)
    env = make_env(env_cfg)
    policy = None
    if not args.no_policy:
        import torch

        from protocol.config import LearnerConfig
        from protocol.policy import build_policy
        from protocol.spaces import action_dim, observation_shapes

        torch.set_num_threads(1)
        policy = build_policy(observation_shapes(env_cfg), action_dim(env_cfg), LearnerConfig())
    collector = Collector(env, policy=policy)
    collector.run(20, None)  # warm up the renderer and the policy
    tmp = Path(tempfile.mkdtemp(prefix="archive-bench-"))
    modes = {"off": None, "thread": True, "sync": False}
    wall = dict.fromkeys(modes, 0.0)
    cpu = dict.fromkeys(modes, 0.0)
    inside = dict.fromkeys(modes, 0.0)
    backlog = dict.fromkeys(modes, 0.0)
    try:
        writers = {m: RolloutWriter(tmp / m, "bench", 0, {}, ArchiveConfig(image_encoding=args.encoding),
                                      background=bg)
                   for m, bg in modes.items() if bg is not None}
        for _ in range(args.rounds):
            for mode in modes:
                seconds, cpu_s, archive_s, flush_s = collector.run(args.steps, writers.get(mode))
                backlog[mode] += flush_s
                wall[mode] += seconds
                cpu[mode] += cpu_s
                inside[mode] += archive_s
        for w in writers.values():
            w.close()
        n = args.steps * args.rounds
        results: dict[str, float] = {
            "env_steps_measured_per_mode": n,
            "image_size": args.image_size,
            "comparison_encoding": args.encoding,
            "policy_inference": policy is not None,
            "steps_per_s_archive_off": n / wall["off"],
            "steps_per_s_archive_on_thread": n / wall["thread"],
            "steps_per_s_archive_on_sync": n / wall["sync"],
            "cpu_ms_per_step_archive_off": 1e3 * cpu["off"] / n,
            "cpu_ms_per_step_archive_on_thread": 1e3 * cpu["thread"] / n,
            "cpu_ms_per_step_archive_on_sync": 1e3 * cpu["sync"] / n,
            "ms_per_step_in_actor_thread": 1e3 * inside["thread"] / n,
            "ms_per_step_thread_backlog_wait": 1e3 * backlog["thread"] / n,
            "ms_per_step_sync_write": 1e3 * inside["sync"] / n,
        }
        results["throughput_ratio_thread"] = results["steps_per_s_archive_on_thread"] / results["steps_per_s_archive_off"]
        results["throughput_ratio_sync"] = results["steps_per_s_archive_on_sync"] / results["steps_per_s_archive_off"]
        # CPU time barely depends on what else the machine runs: the overhead on a core of one's own.
        results["cpu_overhead_fraction_thread"] = cpu["thread"] / cpu["off"] - 1
        results["cpu_overhead_fraction_sync"] = cpu["sync"] / cpu["off"] - 1
        results["bytes_per_step_in_comparison"] = bytes_on_disk(tmp / "sync") / writers["sync"].steps_written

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

        # Per chunk setting: CPU per step of synchronous writing, alternating rounds on the
        # same frames. mcap's chunk buffer grows by reallocation: whether a large chunk of large
        # frames pays for copies depends on the allocator, so the size is measured, not assumed.
        settings = {"1024kib": ArchiveConfig(chunk_kib=1024), "256kib": ArchiveConfig(chunk_kib=256),
                    "64kib": ArchiveConfig(chunk_kib=64), "256kib_no_crc": ArchiveConfig(chunk_kib=256, chunk_crc=False)}
        writers = {name: RolloutWriter(tmp / f"chunk-{name}", "bench", 0, {}, cfg) for name, cfg in settings.items()}
        chunk_cpu = dict.fromkeys(settings, 0.0)
        for episode in range(args.rounds):
            for name, w in writers.items():
                t0 = time.process_time()
                for step, (obs, _info) in enumerate(frames):
                    record = StepRecord(actor_id=0, env_id=0, episode=episode, step=step, action=[0.0] * 7,
                                        reward=0.0, terminated=False, truncated=False,
                                        proprio=obs["proprio"].tolist(), policy_version=0, log_prob=0.0,
                                        value=0.0, mask_age=0)
                    w.write_step(0, episode, step, obs, record)
                chunk_cpu[name] += time.process_time() - t0
        for name, w in writers.items():
            w.close()
            results[f"cpu_us_per_step_write_chunk_{name}"] = 1e6 * chunk_cpu[name] / (args.rounds * len(frames))
        for name in settings:
            results[f"write_cpu_ratio_chunk_{name}_to_default"] = chunk_cpu[name] / chunk_cpu["256kib"]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.system_seconds > 0:
        results.update(share_of_actor_step(args.image_size, args.encoding, args.system_seconds))
        no_crc = share_of_actor_step(args.image_size, args.encoding, args.system_seconds,
                                     ("archive.chunk_crc=false",))
        results.update({f"{k}_no_crc": v for k, v in no_crc.items()})

    width = max(len(k) for k in results)
    for key, value in results.items():
        print(f"{key:<{width}}  {value:,.3f}" if isinstance(value, float) else f"{key:<{width}}  {value}")
    print(f"steps/s archive on / off: thread {results['throughput_ratio_thread']:.3f}, "
          f"sync {results['throughput_ratio_sync']:.3f}; CPU per step on / off: thread "
          f"{1 + results['cpu_overhead_fraction_thread']:.3f}, sync {1 + results['cpu_overhead_fraction_sync']:.3f}")
    if "archive_share_of_actor_step" in results:
        print(f"in a launched actor archiving every step: {results['actor_cpu_us_per_step_archive']:.0f} of "
              f"{results['actor_cpu_us_per_step_total']:.0f} us of CPU per step, "
              f"{100 * results['archive_share_of_actor_step']:.1f}% (chunk CRCs off: "
              f"{100 * results['archive_share_of_actor_step_no_crc']:.1f}%)")
    if args.json:
        write_json(args.json, "archive_overhead", results)


if __name__ == "__main__":
    main()

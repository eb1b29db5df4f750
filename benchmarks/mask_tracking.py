"""What tracking the detector's box between replies costs and gives, on the cpu_learn task.

A detector that answers ``L`` steps late is played exactly: a frame is sent, its
ground-truth box comes back ``L`` steps later (the detector's own errors left out), the
next frame is sent at once (``mask_sync='latest'``), so the mask shown is ``L`` to
``2L - 1`` steps old. The arm is driven by the scripted expert with noise (a policy that
roughly knows where to go). Per age, side by side: how well the mask the policy sees
covers the goal now (pixel IoU with the ground-truth mask of the current frame, and the
share of steps with IoU >= 0.5) for the stale mask and for each way of carrying it
forward, played on the same episodes: ``lk`` (optical flow, ``actors/mask_tracking.py``)
and ``pose`` (the box moved with the camera's pose, ``actors/mask_reprojection.py``), with
each one's losses. Then the cost: each one's milliseconds per env step beside the rest of
an actor's step on the same machine (env step with its 48 px render, the policy's
forward pass per env in a batch of 4), and their ratio. ``--noise`` sets how far the arm
strays from the expert's path: 0.3 a policy that roughly knows where to go, 1.0 or more
the jerky motion of early training.

    .venv/bin/python benchmarks/mask_tracking.py [--episodes 12] [--ages 5 10 20] [--noise 0.3] [--json out.json]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from record import write_json  # noqa: E402

from actors.mask_reprojection import MaskReprojection  # noqa: E402
from actors.mask_tracking import MaskTracking  # noqa: E402
from actors.masks_in_flight import EnvMasks, PendingRequest  # noqa: E402
from actors.sim import ReachGraspEnv  # noqa: E402
from actors.sim.scripted import ScriptedGrasper  # noqa: E402
from protocol.config import SystemConfig  # noqa: E402
from protocol.config_loading import load_config  # noqa: E402
from protocol.masks import boxes_to_mask, scale_boxes  # noqa: E402

CONFIG = "deploy/configs/cpu_learn.toml"


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a > 0, b > 0
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def goal_box(info: dict, config: SystemConfig) -> np.ndarray | None:
    box = info["goal_box"]
    if box is None:
        return None
    d, s = config.env.detector_size, config.env.image_size
    return scale_boxes(np.asarray(box, np.float32), (d, d), (s, s))[0]


def play(config: SystemConfig, age: int, episodes: int, seed: int, noise: float) -> dict[str, float]:
    """Episodes with a detector ``age`` steps late: mask quality stale vs tracked, tracking cost."""
    env, expert = ReachGraspEnv(config.env), ScriptedGrasper()
    size = config.env.image_size
    rng = np.random.default_rng(seed)
    trackers = {"lk": MaskTracking(size, 1), "pose": MaskReprojection(size, 1)}
    ious: dict[str, list[float]] = {"stale": [], **{name: [] for name in trackers}}
    track_s = dict.fromkeys(trackers, 0.0)
    env_s = 0.0
    steps = 0
    for episode in range(episodes):
        obs, info = env.reset(seed=seed * 1000 + episode)
        expert.reset(env)
        state = EnvMasks(size)
        for tracking in trackers.values():
            tracking.new_episode(0)
        in_flight: list[tuple[int, np.ndarray | None]] = []  # (step sent, its true box)
        for step in range(config.env.max_steps):
            truth = goal_box(info, config)
            if not in_flight:  # latest: send the newest frame when nothing is in flight
                in_flight.append((step, truth))
                for tracking in trackers.values():
                    tracking.sent(0, step, obs["rgb"], info["camera_pose"])
                state.pending = PendingRequest(step, episode, step, 0.0, None, [])
            if step - in_flight[0][0] >= age:  # its reply arrives: the box of the frame it was sent with
                sent_step, box = in_flight.pop(0)
                state.boxes = np.zeros((0, 4), np.float32) if box is None else box[None]
                state.frame_size, state.mask_step, state.replies = (size, size), sent_step, state.replies + 1
                state.mask = boxes_to_mask(state.boxes, (size, size))
                state.pending = None
                in_flight.append((step, truth))  # and the newest frame goes out at once
                for tracking in trackers.values():
                    tracking.sent(0, step, obs["rgb"], info["camera_pose"])
                state.pending = PendingRequest(step, episode, step, 0.0, None, [])
            shown = {}
            for name, tracking in trackers.items():
                cpu = time.thread_time()  # tracking is single-threaded; other threads (the renderer's) are not its cost
                shown[name] = tracking.mask(0, state, step, obs["rgb"], info["camera_pose"])
                track_s[name] += time.thread_time() - cpu
            if truth is not None:
                now = boxes_to_mask(truth[None], (size, size))
                ious["stale"].append(mask_iou(state.mask, now))
                for name, mask in shown.items():
                    ious[name].append(mask_iou(mask, now))
            action = expert.act(env) + rng.normal(0.0, noise, env.action_space.shape)
            cpu = time.process_time()  # all its threads (a software renderer may use several)
            obs, _, terminated, truncated, info = env.step(np.clip(action, -1, 1).astype(np.float32))
            env_s += time.process_time() - cpu
            steps += 1
            if terminated or truncated:
                break
    env.close()
    out = {"age": age, "steps": steps, "env_step_cpu_ms": 1000 * env_s / steps}
    for name, tracking in trackers.items():
        out[f"{name}_cpu_ms"] = 1000 * track_s[name] / steps
        out[f"{name}_lost"] = tracking.figures()["mask_track_lost"]
    for kind, values in ious.items():
        out[f"{kind}_iou"] = float(np.mean(values)) if values else float("nan")
        out[f"{kind}_iou_ge_0.5"] = float(np.mean(np.asarray(values) >= 0.5)) if values else float("nan")
    return out


def policy_ms_per_env(config: SystemConfig, n_envs: int, repeats: int = 200) -> float:
    """The actor's batched forward pass (torch, one thread), per env."""
    import torch

    from protocol.policy import build_policy
    from protocol.spaces import action_dim, observation_shapes

    torch.set_num_threads(1)
    shapes = observation_shapes(config.env)
    policy = build_policy(shapes, action_dim(config.env), config.learner).eval()
    batch = {k: np.zeros((n_envs, *shape), np.uint8 if k in ("rgb", "goal_mask", "goal_image") else np.float32)
             for k, shape in shapes.items()}
    policy.act(batch, deterministic=False)
    started = time.process_time()
    for _ in range(repeats):
        policy.act(batch, deterministic=False)
    return 1000 * (time.process_time() - started) / repeats / n_envs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=12, help="episodes per age (default 12)")
    parser.add_argument("--ages", type=int, nargs="+", default=[5, 10, 20],
                        help="detector delays in env steps (default 5 10 20; 120 ms at the issue's rates is ~20)")
    parser.add_argument("--noise", type=float, default=0.3, help="std of the noise added to the expert's actions")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = parser.parse_args()
    config = load_config(SystemConfig, CONFIG, ["actors.mask_sync='latest'"])
    policy_ms = policy_ms_per_env(config, config.actors.envs_per_actor)
    rows = [play(config, age, args.episodes, args.seed, args.noise) for age in args.ages]
    print(f"cpu_learn task ({config.env.image_size} px camera), scripted expert + noise {args.noise}, "
          f"{args.episodes} episodes per age; policy forward {policy_ms:.3f} CPU ms per env")
    print(f"{'age':>4} {'steps':>6} | {'IoU stale':>9} {'lk':>6} {'pose':>6} | {'IoU>=.5 stale':>13} {'lk':>6} "
          f"{'pose':>6} | {'lost lk':>7} {'pose':>5} | {'ms lk':>6} {'pose':>6} {'step':>6} {'lk/step':>7} "
          f"{'pose/step':>9}   (CPU ms per env step)")
    for r in rows:
        step_ms = r["env_step_cpu_ms"] + policy_ms
        r["actor_step_cpu_ms"] = step_ms
        for name in ("lk", "pose"):
            r[f"{name}_over_step"] = r[f"{name}_cpu_ms"] / step_ms
        print(f"{r['age']:>4} {r['steps']:>6} | {r['stale_iou']:>9.3f} {r['lk_iou']:>6.3f} {r['pose_iou']:>6.3f} | "
              f"{r['stale_iou_ge_0.5']:>13.3f} {r['lk_iou_ge_0.5']:>6.3f} {r['pose_iou_ge_0.5']:>6.3f} | "
              f"{r['lk_lost']:>7.0f} {r['pose_lost']:>5.0f} | {r['lk_cpu_ms']:>6.3f} {r['pose_cpu_ms']:>6.3f} "
              f"{step_ms:>6.3f} {r['lk_over_step']:>7.3f} {r['pose_over_step']:>9.3f}")
    if args.json:
        write_json(args.json, "mask_tracking", {"config": CONFIG, "episodes": args.episodes, "noise": args.noise,
                                                "policy_cpu_ms_per_env": policy_ms, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""What tracking the detector's box between replies costs and gives, on the cpu_learn task.

A detector that answers ``L`` steps late is played exactly: a frame is sent, its
ground-truth box comes back ``L`` steps later (the detector's own errors left out), the
next frame is sent at once (``mask_sync='latest'``), so the mask shown is ``L`` to
``2L - 1`` steps old. The arm is driven by the scripted expert with noise (a policy that
roughly knows where to go). Per age, side by side: how well the mask the policy sees
covers the goal now (pixel IoU with the ground-truth mask of the current frame, and the
share of steps with IoU >= 0.5) for the stale mask and for each way of carrying it
forward, played on the same episodes: ``lk`` (optical flow, ``actors/masks/flow.py``)
and ``pose`` (the box moved with the camera's pose, ``actors/masks/pose.py``), with
each one's losses. Then the cost: each one's milliseconds per env step beside the rest of
an actor's step on the same machine (env step with its 48 px render, the policy's
forward pass per env in a batch of 4), and their ratio. ``--noise`` sets how far the arm
strays from the expert's path: 0.3 a policy that roughly knows where to go, 1.0 or more
the jerky motion of early training.

    .venv/bin/python -m benchmarks.experiments.mask_tracking [--episodes 12] [--ages 5 10 20] [--noise 0.3] [--json out.json]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from actors.masks.exchange import EnvMasks, PendingRequest
from actors.masks.flow import MaskTracking
from actors.masks.fusion import MaskFusion
from actors.masks.pose import MaskReprojection
from actors.sim import ReachGraspEnv
from actors.sim.scripted import ScriptedGrasper
from benchmarks.record import write_json
from detector_service.backends.noisy_oracle import NoisyOracleBackend
from protocol.config import SystemConfig
from protocol.config_loading import load_config
from protocol.masks import boxes_to_mask, scale_boxes
from protocol.messages import MaskRequest

CONFIG = "deploy/configs/cpu_learn.toml"
ERROR_KEYS = ("miss_prob", "edge_miss_prob", "finger_box_prob", "confusion_prob_per_distractor",
              "similar_confusion_prob", "jitter_frac", "max_box_area_frac", "seed")


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a > 0, b > 0
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def wrong_object(mask: np.ndarray, goal: np.ndarray | None, distractors: list[np.ndarray], size: int) -> bool:
    """Does ``mask`` lie on a distractor: overlapping one more than it overlaps the goal (true boxes)?"""
    drawn = mask.reshape(size, size) > 0
    if not drawn.any() or not distractors:
        return False
    def overlap(box: np.ndarray) -> int:
        return int(np.logical_and(drawn, boxes_to_mask(box[None], (size, size)).reshape(size, size) > 0).sum())
    on_goal = overlap(goal) if goal is not None else 0
    return max(overlap(d) for d in distractors) > on_goal


def true_boxes(info: dict, config: SystemConfig) -> tuple[np.ndarray | None, list[np.ndarray]]:
    """(the goal's box or None, the visible distractors' boxes), policy-image pixels."""
    d, s = config.env.detector_size, config.env.image_size
    boxes = scale_boxes(np.asarray(info["gt_boxes"], np.float32).reshape(-1, 4), (d, d), (s, s))
    goal, others = None, []
    for box, label in zip(boxes, info["gt_labels"]):
        if label == info["prompt"] and goal is None:
            goal = box
        else:
            others.append(box)
    return goal, others


def detect(backend: NoisyOracleBackend | None, obs: dict, info: dict, config: SystemConfig, request_id: int,
           episode: int) -> np.ndarray:
    """The reply's chosen boxes for this frame: the truth, or the error model's answer (policy-image pixels)."""
    goal, _ = true_boxes(info, config)
    if backend is None:
        return np.zeros((0, 4), np.float32) if goal is None else goal[None]
    d, s = config.env.detector_size, config.env.image_size
    request = MaskRequest(run_id="bench", actor_id=episode, env_id=0, request_id=request_id, prompt=info["prompt"],
                          frame=np.ascontiguousarray(obs["rgb"].transpose(1, 2, 0)), policy_size=s,
                          n_objects=int(info["n_objects"]), gt_labels=list(info["gt_labels"]),
                          gt_boxes=scale_boxes(np.asarray(info["gt_boxes"], np.float32).reshape(-1, 4), (d, d), (s, s)))
    found = backend._one(request)  # the service's own per-image model, without its latency sleep
    return np.asarray(found.boxes, np.float32).reshape(-1, 4)[list(found.chosen)].reshape(-1, 4)


def send(in_flight: list, trackers: dict, state: EnvMasks, boxes: np.ndarray, step: int, obs: dict,
         info: dict) -> None:
    """A request goes out with this step's frame; its reply will hold ``boxes``."""
    in_flight.append((step, boxes))
    for tracking in trackers.values():
        tracking.sent(0, step, obs["rgb"], info["camera_pose"])
    state.pending = PendingRequest(step, 0, step, 0.0, None, [])


def play(config: SystemConfig, age: int, episodes: int, seed: int, noise: float,
         errors: NoisyOracleBackend | None = None) -> dict[str, float]:
    """Episodes with a detector ``age`` steps late: mask quality stale vs carried vs fused, their cost.

    ``errors``: the detector's error model (None: every reply is the true box)."""
    env, expert = ReachGraspEnv(config.env), ScriptedGrasper()
    size = config.env.image_size
    rng = np.random.default_rng(seed)
    trackers = {"lk": MaskTracking(size, 1), "pose": MaskReprojection(size, 1), "fused": MaskFusion(size, 1)}
    ious: dict[str, list[float]] = {"stale": [], **{name: [] for name in trackers}}
    wrong: dict[str, list[bool]] = {name: [] for name in ious}
    track_s = dict.fromkeys(trackers, 0.0)
    env_s = 0.0
    steps = requests = 0
    for episode in range(episodes):
        obs, info = env.reset(seed=seed * 1000 + episode)
        expert.reset(env)
        state = EnvMasks(size)
        for tracking in trackers.values():
            tracking.new_episode(0)
        in_flight: list[tuple[int, np.ndarray]] = []  # (step sent, the boxes its reply will hold)

        for step in range(config.env.max_steps):
            goal, distractors = true_boxes(info, config)
            if not in_flight:  # latest: send the newest frame when nothing is in flight
                requests += 1
                send(in_flight, trackers, state, detect(errors, obs, info, config, requests, episode), step, obs, info)
            if step - in_flight[0][0] >= age:  # its reply arrives: the boxes of the frame it was sent with
                sent_step, boxes = in_flight.pop(0)
                state.boxes = boxes
                state.frame_size, state.mask_step, state.replies = (size, size), sent_step, state.replies + 1
                state.mask = boxes_to_mask(state.boxes, (size, size))
                state.pending = None
                requests += 1  # and the newest frame goes out at once
                send(in_flight, trackers, state, detect(errors, obs, info, config, requests, episode), step, obs, info)
            shown = {"stale": state.mask}
            for name, tracking in trackers.items():
                cpu = time.thread_time()  # tracking is single-threaded; other threads (the renderer's) are not its cost
                shown[name] = tracking.mask(0, state, step, obs["rgb"], info["camera_pose"])
                track_s[name] += time.thread_time() - cpu
            for name, mask in shown.items():
                wrong[name].append(wrong_object(mask, goal, distractors, size))
                if goal is not None:
                    ious[name].append(mask_iou(mask, boxes_to_mask(goal[None], (size, size))))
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
        out[f"{kind}_wrong_object"] = float(np.mean(wrong[kind])) if wrong[kind] else float("nan")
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


KINDS = ("stale", "lk", "pose", "fused")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=12, help="episodes per age (default 12)")
    parser.add_argument("--ages", type=int, nargs="+", default=[5, 10, 20],
                        help="detector delays in env steps (default 5 10 20; a 120 ms detector at an actor's step rate here is ~20)")
    parser.add_argument("--noise", type=float, default=0.3, help="std of the noise added to the expert's actions")
    parser.add_argument("--n-objects", type=int, default=1, help="objects on the table (default 1)")
    parser.add_argument("--errors", metavar="TOML", default=None,
                        help="a config whose [detector] is the error model replies are drawn from (e.g. "
                             "deploy/configs/gdino_errors.toml); default: every reply is the true box")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = parser.parse_args()
    config = load_config(SystemConfig, CONFIG, ["actors.mask_sync='latest'", f"env.n_objects={args.n_objects}"])
    errors = None
    if args.errors:
        errors = NoisyOracleBackend(load_config(SystemConfig, args.errors, []).detector)
    policy_ms = policy_ms_per_env(config, config.actors.envs_per_actor)
    rows = [play(config, age, args.episodes, args.seed, args.noise, errors) for age in args.ages]
    print(f"cpu_learn task ({config.env.image_size} px camera, {args.n_objects} objects), scripted expert + noise "
          f"{args.noise}, {args.episodes} episodes per age, replies {'from ' + args.errors if errors else 'exact'}; "
          f"policy forward {policy_ms:.3f} CPU ms per env")
    head = " ".join(f"{k:>6}" for k in KINDS)
    print(f"{'age':>4} {'steps':>6} | IoU {head} | IoU>=.5 {head} | on a wrong object {head} | "
          f"CPU ms lk pose fused, step")
    for r in rows:
        step_ms = r["env_step_cpu_ms"] + policy_ms
        r["actor_step_cpu_ms"] = step_ms
        for name in KINDS[1:]:
            r[f"{name}_over_step"] = r[f"{name}_cpu_ms"] / step_ms
        cells = [" ".join(f"{r[f'{k}{suffix}']:>6.3f}" for k in KINDS) for suffix in ("_iou", "_iou_ge_0.5",
                                                                                      "_wrong_object")]
        print(f"{r['age']:>4} {r['steps']:>6} | IoU {cells[0]} | IoU>=.5 {cells[1]} | on a wrong object {cells[2]} | "
              f"{r['lk_cpu_ms']:.3f} {r['pose_cpu_ms']:.3f} {r['fused_cpu_ms']:.3f}, {step_ms:.3f}")
    if args.json:
        write_json(args.json, "mask_tracking", {"config": CONFIG, "episodes": args.episodes, "noise": args.noise,
                                                "n_objects": args.n_objects, "errors": args.errors,
                                                "errors_model": None if errors is None else
                                                {k: getattr(errors.config, k) for k in ERROR_KEYS},
                                                "policy_cpu_ms_per_env": policy_ms, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

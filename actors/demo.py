"""``gcrl demo``: the scripted expert grasps; writes what the wrist camera saw.

For each episode the wrist camera's frames get the goal mask tinted green and the
ground-truth goal box drawn; they go into one video (H.264 mp4) and a PNG strip of a few frames per episode (one row each).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from protocol.images import swap_rgb_bgr

FRAMES_PER_ROW = 6


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--episodes", type=int, default=3, help="episodes to run (default 3)")
    parser.add_argument("--out", default="runs/demo", help="directory for the video and strip (default runs/demo)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode; the next ones add 1")
    parser.add_argument("--objects", default="train", help="object set: train, ood, all or a comma-separated list")
    parser.add_argument("--n-objects", type=int, default=5, help="objects on the table (1 to 5)")
    parser.add_argument("--control", default="joint_velocity", help="joint_velocity (the paper's) or ee_delta")
    parser.add_argument("--image-size", type=int, default=224, help="wrist camera side in pixels")
    parser.add_argument("--max-steps", type=int, default=250, help="step limit per episode")
    parser.add_argument("--env", default=None, metavar="ID",
                        help="the env, a gymnasium id as env.id takes it (default the built-in task); the "
                             "scripted expert drives the built-in task's robot, so it must be that task or a variant of it")
    parser.add_argument("--archive", default=None, metavar="DIR",
                        help="write the episodes as a rollout archive under DIR/rollouts (as a run's) instead "
                             "of a video and strip; `gcrl export DIR --format minari` makes a dataset of it")


def annotate(rgb_chw, mask_chw, box, prompt: str):
    """HxWx3 RGB frame with the mask tinted green, the box outlined and the prompt written."""
    import cv2
    import numpy as np

    frame = rgb_chw.transpose(1, 2, 0).copy(order="C")  # never draw on the caller's image
    inside = mask_chw[0] > 0
    frame[inside] = (0.55 * frame[inside] + 0.45 * np.array([40, 220, 60])).astype(np.uint8)
    if box is not None:
        x0, y0, x1, y1 = (int(round(v)) for v in box)
        cv2.rectangle(frame, (x0, y0), (x1 - 1, y1 - 1), (255, 255, 255), 1)
    scale = frame.shape[0] / 448
    cv2.putText(frame, prompt, (4, max(10, int(24 * scale))), cv2.FONT_HERSHEY_SIMPLEX, max(0.3, scale),
                (255, 255, 255), 1, cv2.LINE_AA)
    return frame


def write_video(frames, path_stem: Path, fps: float) -> Path:
    """The frames as an H.264 MP4 (``protocol.video``: plays in browsers, unlike OpenCV's mp4v)."""
    from protocol.video import write_mp4

    return write_mp4(frames, path_stem.with_suffix(".mp4"), fps)


def run(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from actors.env_factory import EXPERT_NEEDS, make_env
    from actors.sim import ScriptedGrasper
    from protocol.config import EnvConfig
    from protocol.masks import scale_boxes
    from protocol.progress import bars_wanted, track

    if args.archive:
        from actors.expert_archive import run_demo_archive

        return run_demo_archive(args)
    objects = args.objects if args.objects in ("train", "ood", "all") else args.objects.split(",")
    cfg = EnvConfig(objects=objects, n_objects=args.n_objects, control=args.control, image_size=args.image_size,
                    max_steps=args.max_steps, **({"id": args.env} if args.env else {}))
    env = make_env(cfg, EXPERT_NEEDS)
    expert = ScriptedGrasper()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    size = cfg.image_size
    video, rows, wins = [], [], 0
    for episode in track(range(args.episodes), "demo: episodes", args.episodes, bars_wanted()):
        obs, info = env.reset(seed=args.seed + episode)
        expert.reset(env)
        frames = []
        done = False
        while True:
            box = None if info["goal_box"] is None else scale_boxes(
                info["goal_box"], (cfg.detector_size,) * 2, (size, size))[0]
            frames.append(annotate(obs["rgb"], obs["goal_mask"], box, info["prompt"]))
            if done:
                break
            obs, _, terminated, truncated, info = env.step(expert.act(env))
            done = terminated or truncated
        wins += bool(info["success"])
        print(f"episode {episode}: goal {info['goal']!r} (prompt {info['prompt']!r}) among {info['objects']}: "
              f"{'success' if info['success'] else 'no success'} after {len(frames) - 1} steps")
        video.extend(frames)
        picks = np.linspace(0, len(frames) - 1, FRAMES_PER_ROW).round().astype(int)
        rows.append(np.concatenate([frames[i] for i in picks], axis=1))
    env.close()
    strip_path = out / "wrist_strip.png"
    cv2.imwrite(str(strip_path), swap_rgb_bgr(np.concatenate(rows, axis=0)))
    video_path = write_video(video, out / "wrist_camera", fps=1.0 / cfg.control_period_s)
    print(f"success {wins}/{args.episodes}")
    print(f"wrote {strip_path} (rows: episodes; columns: frames from first to last)")
    print(f"wrote {video_path} ({len(video)} frames of the wrist camera, goal mask green, goal box white)")
    return 0

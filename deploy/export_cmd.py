"""``gcrl export PATH --episode K --out FILE``: an archived episode as video, gif or contact sheet.

Each frame puts the wrist camera (with the detector's boxes drawn on it) beside the goal
mask (or goal image), with step, reward, return and success written under them. ``K`` is
the ``#`` column of ``gcrl inspect PATH --episodes``. ``.mp4`` (H.264) and ``.gif`` hold every
step; ``.png`` is a contact sheet of ``--frames`` evenly spaced steps.

``--format minari|lerobot --out DIR`` writes episodes as a dataset instead
(:mod:`deploy.dataset_export`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from deploy import dataset_export
from protocol.images import swap_rgb_bgr

PANEL = 224  # pixels per side of each panel in the exported frames
BAR = 40


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", help="a run directory, its rollouts/ directory, or an .mcap file")
    parser.add_argument("--episode", type=int, default=None, metavar="K",
                        help="which episode: the # column of `gcrl inspect PATH --episodes`")
    parser.add_argument("--out", required=True,
                        help="output file: .mp4, .gif or .png (contact sheet); with --format minari|lerobot a "
                             "directory")
    parser.add_argument("--fps", type=float, default=20.0, help="frames per second of .mp4 / .gif")
    parser.add_argument("--frames", type=int, default=16, help="steps shown on a .png contact sheet")
    dataset_export.add_arguments(parser)


def _panel(image_chw: np.ndarray) -> np.ndarray:
    import cv2

    hwc = np.asarray(image_chw).transpose(1, 2, 0)
    if hwc.shape[2] == 1:
        hwc = np.repeat(hwc, 3, axis=2)
    return cv2.resize(np.ascontiguousarray(hwc), (PANEL, PANEL), interpolation=cv2.INTER_NEAREST)


def render_frame(episode: Any, t: int) -> np.ndarray:
    """Step ``t`` of an episode (t == T: the final observation) as one RGB frame."""
    import cv2

    obs = episode.observations
    camera = _panel(obs["rgb"][t]) if "rgb" in obs else np.zeros((PANEL, PANEL, 3), np.uint8)
    side_key = "goal_mask" if "goal_mask" in obs else "goal_image" if "goal_image" in obs else None
    side = _panel(obs[side_key][t]) if side_key else np.zeros_like(camera)
    if t < len(episode.boxes) and "rgb" in obs:
        scale = PANEL / obs["rgb"].shape[-1]
        for box in episode.boxes[t]:
            x0, y0, x1, y1 = (box * scale).round().astype(int).tolist()
            cv2.rectangle(camera, (x0, y0), (x1, y1), (255, 50, 30), 2)
    gap = np.full((PANEL, 4, 3), 90, np.uint8)
    cv2.putText(camera, "camera + detector box", (4, PANEL - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1,
                cv2.LINE_AA)
    cv2.putText(side, side_key or "no goal image", (4, PANEL - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1,
                cv2.LINE_AA)
    frame = np.concatenate([camera, gap, side], axis=1)
    bar = np.zeros((BAR, frame.shape[1], 3), np.uint8)
    steps = len(episode.actions)
    reward = f"{episode.rewards[t]:+.2f}" if t < steps else "final"
    ret = float(episode.rewards[: t + 1].sum())
    s = episode.summary
    outcome = "cut off" if s is None else ("success" if s.success else "failure")
    goal = s.goal if s else "?"
    text1 = f"step {t}/{steps}  r {reward}  R {ret:.2f}"
    text2 = f"goal {goal}  {outcome}" + ("  SUCCESS" if s is not None and s.success and t >= steps - 1 else "")
    cv2.putText(bar, text1, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(bar, text2, (6, 34), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([frame, bar], axis=0)


def contact_sheet(frames: list[np.ndarray], columns: int = 4) -> np.ndarray:
    frames = [np.pad(f, ((0, 6), (0, 6), (0, 0)), constant_values=255) for f in frames]  # white gutters
    rows = [frames[i : i + columns] for i in range(0, len(frames), columns)]
    blank = np.full_like(frames[0], 255)
    rows = [row + [blank] * (columns - len(row)) for row in rows]
    return np.concatenate([np.concatenate(row, axis=1) for row in rows], axis=0)


def write_output(frames: list[np.ndarray], out: Path, fps: float, sheet_frames: int) -> None:
    import cv2

    suffix = out.suffix.lower()
    if suffix == ".png":
        idx = np.unique(np.linspace(0, len(frames) - 1, min(sheet_frames, len(frames))).round().astype(int))
        if not cv2.imwrite(str(out), swap_rgb_bgr(contact_sheet([frames[i] for i in idx]))):
            raise OSError(f"could not write {out}")
    elif suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(out, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    elif suffix == ".mp4":
        from protocol.video import write_mp4

        write_mp4(frames, out, fps)  # H.264: plays in browsers (OpenCV's mp4v does not)


def run(args: argparse.Namespace) -> int:
    from deploy.inspect_cmd import numbered_infos
    from protocol.archive.reader import ArchiveError, load_episode

    if args.format != "video":
        return dataset_export.run(args)
    if args.episode is None:
        print("gcrl export: error: give --episode K (the # column of `gcrl inspect PATH --episodes`), or "
              "--format minari|lerobot for a dataset", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.suffix.lower() not in (".mp4", ".gif", ".png"):
        print(f"gcrl export: error: --out {out} must end in .mp4, .gif or .png", file=sys.stderr)
        return 2
    try:
        infos = numbered_infos(args.path)
        if not 0 <= args.episode < len(infos):
            print(f"gcrl export: error: --episode {args.episode} is not in 0..{len(infos) - 1} "
                  f"(see `gcrl inspect {args.path} --episodes`)", file=sys.stderr)
            return 2
        info = infos[args.episode]
        episode = load_episode(info, include_incomplete=True)
        if episode is None:
            raise ArchiveError(f"episode {args.episode} is no longer in {info.path}")
    except ArchiveError as exc:
        print(f"gcrl export: error: {exc}", file=sys.stderr)
        return 2
    if "rgb" not in episode.observations:
        print(f"gcrl export: error: episode {args.episode} has no camera images", file=sys.stderr)
        return 2
    from protocol.progress import bars_wanted, progress_bar

    steps = len(episode.observations["rgb"])
    frames = []
    with progress_bar(f"export: frames of episode {args.episode}", steps, bars_wanted()) as bar:
        for t in range(steps):
            frames.append(render_frame(episode, t))
            bar.advance()
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        write_output(frames, out, args.fps, args.frames)
    except OSError as exc:
        print(f"gcrl export: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({len(frames)} frames of episode {args.episode}: actor {info.actor_id} env {info.env_id} "
          f"episode {info.episode}, goal {episode.summary.goal if episode.summary else '?'})")
    return 0

"""The end of a launched run: evaluate the policy, and show one grasp it made.

With ``run.finish_eval_episodes > 0``, ``gcrl launch`` ends a run that reached its budget
by running ``gcrl eval`` on the final checkpoint, in distribution (the training objects)
and out of distribution (objects it never saw), with the masks it trained on and the
tracking it trained with, each step waiting for its frame's mask (``--mask-sync block``:
the same timing for every policy). It prints one line per evaluation, writes
``finish.json`` beside ``metrics.csv``, and from the MCAP archive the last successful
episode as ``grasp.mp4`` and ``grasp.png`` (a strip of its steps: the camera with the
detector's box, beside the goal mask).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from protocol.config import SystemConfig

STRIP_FRAMES = 6


def evaluate(config: SystemConfig, objects: str, say: Any) -> dict[str, Any] | None:
    """``gcrl eval`` of the run's final checkpoint; -> its result (None: it failed, and why was said)."""
    run_dir = Path(config.run_dir)
    out = run_dir / "eval" / f"finish-{objects}"
    cmd = [sys.executable, "-m", "deploy.cli", "eval", str(run_dir), "--objects", objects,
           "--episodes", str(config.run.finish_eval_episodes), "--out", str(out), "--json"]
    if config.actors.mask_tracking != "off":
        cmd += ["--set", f"actors.mask_tracking={json.dumps(config.actors.mask_tracking)}"]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        say(f"evaluation ({objects}) failed with exit {done.returncode}: {done.stderr.strip()[-400:]}")
        return None
    return json.loads((out / "result.json").read_text())


def last_success(rollouts: Path) -> Any:
    """The last archived episode that ended in a grasp, with its images; None if none did."""
    from protocol.archive.reader import ArchiveError, load_episode, read_infos

    try:
        infos = [i for i in read_infos(str(rollouts)) if i.summary is not None and i.summary.success]
        return load_episode(infos[-1]) if infos else None
    except ArchiveError:
        return None


def show_a_grasp(config: SystemConfig, say: Any) -> list[str]:
    """grasp.mp4 and grasp.png of the last successful archived episode. -> the files written."""
    import numpy as np

    from deploy.export_cmd import contact_sheet, render_frame, write_output
    from protocol.images import swap_rgb_bgr

    rollouts = Path(config.run_dir) / "rollouts"
    episode = last_success(rollouts) if rollouts.is_dir() else None
    if episode is None or "rgb" not in episode.observations:
        say("no successful episode in the archive to show (archive.enabled, archive.every_k_episodes)")
        return []
    frames = [render_frame(episode, t) for t in range(len(episode.observations["rgb"]))]
    video, strip = Path(config.run_dir) / "grasp.mp4", Path(config.run_dir) / "grasp.png"
    write_output(frames, video, 20.0, len(frames))
    import cv2

    picks = np.unique(np.linspace(0, len(frames) - 1, min(STRIP_FRAMES, len(frames))).round().astype(int))
    cv2.imwrite(str(strip), swap_rgb_bgr(contact_sheet([frames[i] for i in picks], columns=len(picks))))
    return [str(video), str(strip)]


def finish(config: SystemConfig, say: Any) -> dict[str, Any]:
    """Evaluate in and out of distribution, write finish.json and the grasp's video and strip."""
    summary: dict[str, Any] = {"episodes": config.run.finish_eval_episodes, "evaluations": {}}
    for objects, what in (("train", "in distribution"), ("ood", "out of distribution")):
        say(f"evaluating the final policy {what} ({config.run.finish_eval_episodes} episodes) ...")
        result = evaluate(config, objects, say)
        if result is None:
            continue
        both, touched = result["success"], result["touched"]
        summary["evaluations"][objects] = {"success": both["rate"], "success_ci": [both["ci_low"], both["ci_high"]],
                                           "touched": touched["rate"], "episodes": result["episodes"],
                                           "mask_source": result.get("mask_source"),
                                           "mask_timing": result.get("mask_timing", {})}
        say(f"evaluation {what}: grasped {both['rate']:.2f} (95% CI {both['ci_low']:.2f}-{both['ci_high']:.2f}), "
            f"touched {touched['rate']:.2f}, {result['episodes']} episodes, {result.get('mask_source')} masks")
    summary["media"] = show_a_grasp(config, say)
    if summary["media"]:
        say(f"one grasp from the archive: {' and '.join(summary['media'])}")
    path = os.path.join(config.run_dir, "finish.json")
    with open(path, "w") as f:
        json.dump(summary, f, indent=1)
    return summary

"""What the learner tells experiment trackers beyond the per-update scalars.

- **TensorBoard** (``runs/<id>/tensorboard``): the resolved config as text (TEXT tab), the
  hyperparameters (HPARAMS tab, against the success rate and return of the same run), and
  every ``logging.video_every_updates`` updates an episode video (IMAGES tab: an animated
  GIF in an image summary, which is what TensorBoard shows for video; torch's
  ``add_video`` needs moviepy for the same).
- **Weights & Biases** (``logging.wandb``, off by default; the optional ``wandb`` extra):
  the config, every metric against ``env_steps``, and the same videos as H.264 MP4.

The videos come from the run's own archive (``runs/<id>/rollouts``, on the learner's host;
a learner on a host without the archive logs none and says so once): the newest finished
episode of the newest file, wrist camera beside the goal mask, read in a background thread.
Reading it costs one pass over that file without decoding images (to find the newest
episode) and one decoding only that episode's; ``EpisodeVideos.last_cost_s`` keeps the time.
Each video is also kept as ``runs/<id>/videos/update_NNNNNN.mp4``.
"""

from __future__ import annotations

import io
import json
import logging
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from protocol.config_loading import ConfigError, to_dict

log = logging.getLogger(__name__)

# The sections whose settings are hyperparameters of a run (not its networking or tracking).
HPARAM_SECTIONS = ("run", "env", "actors", "detector", "learner")
HPARAM_METRICS = ("recent_success_rate", "recent_episode_return", "recent_touched_rate")
WANDB_INSTALL = ".venv/bin/pip install -e '.[wandb]'"
MIN_SIDE = 128  # small policy images (64 px) are enlarged to this for viewing


# --- config as text and hyperparameters ----------------------------------------------------
SECRETS = (("zenoh", "password"),)  # never written to a tracker (W&B is someone else's server)


def shareable(config: Any) -> dict[str, Any]:
    """The resolved config as a dict, its secrets replaced by '(set)'."""
    values = to_dict(config)
    for section, key in SECRETS:
        if values.get(section, {}).get(key):
            values[section][key] = "(set)"
    return values


def config_text(config: Any) -> str:
    """The resolved config as TOML, indented four spaces (a code block in TensorBoard's markdown)."""
    import tomli_w

    return "\n".join("    " + line for line in tomli_w.dumps(shareable(config)).splitlines())


def hparams(config: Any) -> dict[str, bool | int | float | str]:
    """``section.key`` -> value of the run's hyperparameters; lists and tables as JSON text."""
    flat: dict[str, bool | int | float | str] = {}
    for section, values in to_dict(config).items():
        if section not in HPARAM_SECTIONS:
            continue
        for key, value in values.items():
            if section == "run" and key in ("id", "dir", "log_level"):
                continue
            flat[f"{section}.{key}"] = value if isinstance(value, (bool, int, float, str)) else json.dumps(value)
    return flat


def write_config_and_hparams(writer: Any, config: Any) -> None:
    """The TEXT and HPARAMS entries, written into the run's own event file (torch's
    ``add_hparams`` would start a second run beside it)."""
    from torch.utils.tensorboard.summary import hparams as hparams_summaries

    writer.add_text("config", config_text(config), 0)
    file_writer = writer._get_file_writer()
    for summary in hparams_summaries(hparams(config), {m: 0.0 for m in HPARAM_METRICS}):
        file_writer.add_summary(summary)
    writer.flush()


# --- episode videos -------------------------------------------------------------------------
@dataclass
class EpisodeVideo:
    update: int
    env_steps: int
    frames: np.ndarray  # (N, H, W, 3) RGB uint8
    fps: float
    caption: str
    mp4: Path | None = None


def newest_episode(rollouts: Path) -> Any | None:
    """The newest finished episode of the newest .mcap file under ``rollouts`` that has one."""
    from protocol.archive.reader import ArchiveError, load_episode, read_infos

    files = sorted(rollouts.glob("*.mcap"), key=lambda p: p.stat().st_mtime, reverse=True)
    for file in files[:3]:
        try:
            done = [i for i in read_infos(file) if i.complete and i.steps > 0]
            if not done:
                continue
            episode = load_episode(done[-1])
            if episode is not None:
                return episode
        except (ArchiveError, OSError) as exc:  # a file being rotated or cut: try the next
            log.debug("no video from %s: %s", file, exc)
    return None


def episode_frames(episode: Any, max_frames: int) -> np.ndarray:
    """(N, H, W, 3): the wrist camera beside the goal mask (or goal image), at most ``max_frames``
    evenly spaced steps, small images enlarged (nearest) to ``MIN_SIDE``."""
    obs = episode.observations
    steps = len(obs["rgb"])
    picks = np.unique(np.linspace(0, steps - 1, min(max_frames, steps)).round().astype(int))
    camera = obs["rgb"][picks].transpose(0, 2, 3, 1)
    side_key = "goal_mask" if "goal_mask" in obs else "goal_image" if "goal_image" in obs else None
    panels = [camera]
    if side_key is not None:
        side = obs[side_key][picks].transpose(0, 2, 3, 1)
        panels += [np.full((len(picks), camera.shape[1], 2, 3), 90, np.uint8),
                   np.repeat(side, 3, axis=3) if side.shape[3] == 1 else side]
    frames = np.concatenate(panels, axis=2)
    scale = max(1, int(np.ceil(MIN_SIDE / camera.shape[1])))
    if scale > 1:
        frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)
    return np.ascontiguousarray(frames)


def gif_bytes(frames: np.ndarray, fps: float) -> bytes:
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    buffer = io.BytesIO()
    images[0].save(buffer, format="GIF", save_all=True, append_images=images[1:],
                   duration=max(20, int(round(1000 / fps))), loop=0)
    return buffer.getvalue()


def image_summary(tag: str, frames: np.ndarray, fps: float) -> Any:
    """A TensorBoard image summary holding an animated GIF (what TensorBoard plays as video)."""
    from tensorboard.compat.proto.summary_pb2 import Summary

    height, width = frames.shape[1:3]
    image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=gif_bytes(frames, fps))
    return Summary(value=[Summary.Value(tag=tag, image=image)])


class EpisodeVideos:
    """Every ``every`` updates, one archived episode as a video, made in a background thread;
    :meth:`take` hands over a finished one (at most one in the making at a time)."""

    def __init__(self, run_dir: Path, every: int, max_frames: int, control_period_s: float):
        self.rollouts = Path(run_dir) / "rollouts"
        self.videos_dir = Path(run_dir) / "videos"
        self.every, self.max_frames, self.control_period_s = every, max_frames, control_period_s
        self.thread: threading.Thread | None = None
        self.ready: EpisodeVideo | None = None
        self.lock = threading.Lock()
        self.said_none = False
        self.last_cost_s = 0.0

    def due(self, update: int) -> bool:
        return self.every > 0 and update > 0 and update % self.every == 0

    def start(self, update: int, env_steps: int) -> None:
        if self.thread is not None and self.thread.is_alive():
            return  # the last one is still being made: skip this turn
        self.thread = threading.Thread(target=self._make, args=(update, env_steps), name="episode-video",
                                       daemon=True)
        self.thread.start()

    def _make(self, update: int, env_steps: int) -> None:
        started = time.perf_counter()
        try:
            episode = newest_episode(self.rollouts) if self.rollouts.is_dir() else None
            if episode is None or "rgb" not in episode.observations:
                if not self.said_none:
                    log.info("no episode video at update %d: no finished episode with camera images in %s "
                             "(the archive is written on the actors' hosts)", update, self.rollouts)
                    self.said_none = True
                return
            frames = episode_frames(episode, self.max_frames)
            steps = len(episode.observations["rgb"])
            fps = min(30.0, max(1.0, len(frames) / max(steps * self.control_period_s, 1e-3)))  # real time
            s, i = episode.summary, episode.info
            caption = (f"actor {i.actor_id} env {i.env_id} episode {i.episode}: goal {s.goal}, "
                       f"{'success' if s.success else 'no success'}, return {s.episode_return:.2f}, "
                       f"{steps - 1} steps, policy v{i.policy_versions[0]}-{i.policy_versions[1]}")
            video = EpisodeVideo(update, env_steps, frames, fps, caption)
            try:
                from protocol.video import write_mp4

                self.videos_dir.mkdir(parents=True, exist_ok=True)
                video.mp4 = write_mp4(frames, self.videos_dir / f"update_{update:06d}.mp4", fps)
            except Exception as exc:  # the GIF for TensorBoard needs no encoder
                log.warning("could not write the episode video as mp4: %s", exc)
            with self.lock:
                self.ready = video
        except Exception as exc:  # a tracker's extra: never the learner's end
            log.warning("no episode video at update %d: %s: %s", update, type(exc).__name__, exc)
        finally:
            self.last_cost_s = time.perf_counter() - started

    def take(self) -> EpisodeVideo | None:
        with self.lock:
            video, self.ready = self.ready, None
        return video

    def wait(self, timeout_s: float) -> None:
        if self.thread is not None:
            self.thread.join(timeout_s)


# --- Weights & Biases -------------------------------------------------------------------------
def import_wandb() -> Any:
    try:
        import wandb
    except ImportError:
        raise ConfigError(f"logging.wandb = true needs the 'wandb' package, which is not installed; install the "
                          f"optional extra with: {WANDB_INSTALL} (or set logging.wandb = false)") from None
    return wandb


class WandbLog:
    """One W&B run per gcrl run directory: its id is kept in ``runs/<id>/wandb_run_id``, so a
    resumed learner goes on in the same W&B run. Metrics are plotted against ``env_steps``."""

    def __init__(self, run_dir: Path, config: Any):
        wandb = import_wandb()
        self.wandb = wandb
        id_file = Path(run_dir) / "wandb_run_id"
        run_id = id_file.read_text().strip() if id_file.is_file() else ""
        if not run_id:
            run_id = f"{config.run.id}-{uuid.uuid4().hex[:8]}"
            id_file.write_text(run_id + "\n")
        settings = config.logging
        self.run = wandb.init(project=settings.wandb_project, entity=settings.wandb_entity or None,
                              name=config.run.id, id=run_id, resume="allow", dir=str(run_dir),
                              config=shareable(config), mode=settings.wandb_mode or None, job_type="learner")
        self.run.define_metric("env_steps")
        self.run.define_metric("*", step_metric="env_steps")

    def log(self, row: dict[str, float], video: EpisodeVideo | None = None) -> None:
        data: dict[str, Any] = {k: v for k, v in row.items() if np.isfinite(v)}
        if video is not None and video.mp4 is not None:
            data["episode_video"] = self.wandb.Video(str(video.mp4), caption=video.caption, format="mp4")
        self.run.log(data)

    def close(self) -> None:
        self.run.finish()

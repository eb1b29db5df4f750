"""Per-update learner metrics: CSV, TensorBoard event files and a learning-curve plot
(and, per the run's ``logging`` section, config, hyperparameters, episode videos and W&B:
:mod:`learner.tracking`).

One row per PPO update, keyed by ``env_steps`` (environment steps trained on so far):
throughput, policy lag, losses, approximate KL, clip fraction, explained variance, and
the episodes that finished in the update's chunks (return, length, success, touched,
overall and by goal object), mask age, and detector latency when chunks carry it.
"""

from __future__ import annotations

import csv
import io
import math
from collections import deque
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from protocol.metric_names import PPO, Episodes
from protocol.metric_names import Learner as L
from protocol.metrics_csv import CSV_NAME, read_metrics

PLOT_NAME = "learning_curves.png"
RECENT_EPISODES = 100


def chunk_figures(chunks: Sequence[Any]) -> dict[str, float]:
    """Mask age and detector latency over a batch's chunks (latency only if they carry it)."""
    figures: dict[str, float] = {}
    ages = [c.mask_age for c in chunks if len(c.mask_age)]
    if ages:
        all_ages = np.concatenate(ages)
        figures[L.MASK_AGE_MEAN] = float(all_ages.mean())
        figures[L.MASK_AGE_MAX] = float(all_ages.max())
    latencies = [getattr(c, "detector_latency_ms", None) for c in chunks]
    latencies = [np.asarray(x, dtype=float) for x in latencies if x is not None and np.size(x)]
    if latencies:
        figures[L.DETECTOR_LATENCY_MS] = float(np.concatenate([x.ravel() for x in latencies]).mean())
    collect_s = sum(float(c.collect_s) for c in chunks)
    if collect_s > 0:
        figures[L.ACTOR_STEPS_PER_S] = sum(c.steps for c in chunks) / collect_s
    return figures


def episode_figures(episodes: Iterable[Any], prefix: str = "") -> dict[str, float]:
    """Mean return / length / success / touched, overall and per goal, of EpisodeSummary's."""
    episodes = [e for e in episodes if not e.eval]
    if not episodes:
        return {}
    figures = {
        prefix + Episodes.EPISODES: float(len(episodes)),
        prefix + Episodes.RETURN: float(np.mean([e.episode_return for e in episodes])),
        prefix + Episodes.LENGTH: float(np.mean([e.length for e in episodes])),
        prefix + Episodes.SUCCESS_RATE: float(np.mean([e.success for e in episodes])),
        prefix + Episodes.TOUCHED_RATE: float(np.mean([e.touched for e in episodes])),
    }
    for goal in sorted({e.goal for e in episodes}):
        mine = [e.success for e in episodes if e.goal == goal]
        figures[Episodes.success_by_goal(goal, prefix)] = float(np.mean(mine))
    return figures


class MetricsLog:
    """Collects one row per update; writes CSV + TensorBoard as it goes, the plot at exit.

    Given the run's ``config``, its ``logging`` section decides the trackers
    (:mod:`learner.tracking`): TensorBoard also gets the config as text, the hyperparameters
    and episode videos; W&B, when on, everything."""

    def __init__(self, run_dir: str | Path, tensorboard: bool = True, config: Any = None) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.run_dir / CSV_NAME
        self.rows = read_metrics(self.csv_path, keep_superseded=True)  # continue a resumed run
        self.columns: list[str] = list(self.rows[0]) if self.rows else []  # the file's header (every row has it)
        self.recent_episodes: deque[Any] = deque(maxlen=RECENT_EPISODES)
        self.writer = None
        self.videos = None
        self.wandb = None
        settings = getattr(config, "logging", None)
        if settings is not None:
            tensorboard = tensorboard and settings.tensorboard
        if settings is not None and settings.wandb:
            from learner.tracking import WandbLog

            self.wandb = WandbLog(self.run_dir, config)  # first: a missing package is said before anything
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(self.run_dir / "tensorboard"))
        if config is not None:
            from learner.tracking import EpisodeVideos, write_config_and_hparams

            if self.writer is not None:
                write_config_and_hparams(self.writer, config)
            if settings.video_every_updates and (self.writer is not None or self.wandb is not None):
                self.videos = EpisodeVideos(self.run_dir, settings.video_every_updates, settings.video_max_frames,
                                            config.env.control_period_s)

    def add_episodes(self, episodes: Iterable[Any]) -> None:
        self.recent_episodes.extend(e for e in episodes if not e.eval)

    def recent(self) -> dict[str, float]:
        """Figures over the last 100 episodes (what stats and the live view show)."""
        return episode_figures(self.recent_episodes, prefix=Episodes.RECENT)

    def log(self, row: dict[str, float]) -> None:
        row = {k: float(v) for k, v in row.items()}
        self.rows.append(row)
        video = self.videos.take() if self.videos is not None else None  # made since the last update
        if self.writer is not None:
            step = int(row.get(L.ENV_STEPS, len(self.rows)))
            for key, value in row.items():
                if key != L.ENV_STEPS and math.isfinite(value):
                    self.writer.add_scalar(key, value, step)
            if video is not None:
                self._tensorboard_video(video)
            self.writer.flush()
        if self.wandb is not None:
            self.wandb.log(row, video)
        if self.videos is not None and self.videos.due(int(row.get(L.UPDATE, len(self.rows)))):
            self.videos.start(int(row.get(L.UPDATE, len(self.rows))), int(row.get(L.ENV_STEPS, 0)))
        new_columns = [k for k in row if k not in self.columns]
        if new_columns or not self.csv_path.is_file():
            self.columns.extend(new_columns)
            self._write_csv()
        else:
            self._append_csv(row)

    def _tensorboard_video(self, video: Any) -> None:
        """The video as an animated image (IMAGES tab) at the env steps it was asked at, its caption as text."""
        from learner.tracking import image_summary

        assert self.writer is not None
        self.writer._get_file_writer().add_summary(image_summary("episode_video", video.frames, video.fps),
                                                   video.env_steps)
        self.writer.add_text("episode_video_caption", f"update {video.update}: {video.caption}", video.env_steps)

    def _write_csv(self) -> None:
        # A column can appear later (a goal's first episode): then, and only then, the file is
        # rewritten whole. Rewriting it at every update made a long run's learner slower by the
        # hour: 4x its CPU per env step after 7,000 updates in the soak.
        temporary = self.csv_path.with_suffix(".tmp")
        with temporary.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns, restval="")
            writer.writeheader()
            writer.writerows(self.rows)
        temporary.replace(self.csv_path)

    def _append_csv(self, row: dict[str, float]) -> None:
        line = io.StringIO()
        csv.DictWriter(line, fieldnames=self.columns, restval="").writerow(row)
        with self.csv_path.open("a", newline="") as f:
            f.write(line.getvalue())  # one write: a killed learner leaves whole rows

    def close(self) -> Path:
        """Write the learning-curve PNG (empty axes before the first update); close TensorBoard
        (and W&B), after logging a video still being made."""
        if self.videos is not None:
            self.videos.wait(10.0)
            video = self.videos.take()
            if video is not None and self.writer is not None:
                self._tensorboard_video(video)
            if video is not None and self.wandb is not None:
                self.wandb.log({L.ENV_STEPS: float(video.env_steps)}, video)
            self.videos = None
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.wandb is not None:
            self.wandb.close()
            self.wandb = None
        return plot_learning_curves(self.rows, self.run_dir / PLOT_NAME)


def preload_plotting() -> None:
    """Import matplotlib ahead (in a thread at start): the plot at exit is then a second's
    work, so a learner told to stop (its launcher gone) is done within a Zenoh lease."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401


PLOT_PANELS = [  # (title, the metrics.csv columns it draws); the success panel adds one per goal
    ("success rate (last 100 episodes)", [Episodes.RECENT_SUCCESS_RATE, Episodes.RECENT_TOUCHED_RATE]),
    ("episode return (last 100)", [Episodes.RECENT_RETURN]),
    ("losses", [PPO.POLICY_LOSS, PPO.VALUE_LOSS, PPO.ENTROPY]),
    ("approx KL / clip fraction", [PPO.APPROX_KL, PPO.CLIP_FRACTION]),
    ("policy lag (versions)", [L.LAG_MIN, L.LAG_MEAN, L.LAG_MAX]),
    ("steps/s", [L.COLLECT_STEPS_PER_S, L.LEARN_STEPS_PER_S]),
]


def plot_learning_curves(rows: Sequence[dict[str, float]], path: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    def series(key: str) -> tuple[np.ndarray, np.ndarray]:
        points = [(r[L.ENV_STEPS], r[key]) for r in rows if key in r and math.isfinite(r.get(key, math.nan))]
        return (np.array([p[0] for p in points]), np.array([p[1] for p in points])) if points else (
            np.zeros(0), np.zeros(0))

    by_goal = sorted({k for r in rows for k in r if k.startswith(Episodes.success_by_goal("", Episodes.RECENT))})
    panels = [(title, keys + by_goal if keys[0] == Episodes.RECENT_SUCCESS_RATE else keys)
              for title, keys in PLOT_PANELS]
    figure, axes = plt.subplots(2, 3, figsize=(15, 8))
    for ax, (title, keys) in zip(axes.ravel(), panels):
        for key in keys:
            x, y = series(key)
            if len(x):
                ax.plot(x, y, label=key)
        ax.set_title(title)
        ax.set_xlabel("env steps trained")
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 150k, not 150000 running into its neighbour
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return Path(path)

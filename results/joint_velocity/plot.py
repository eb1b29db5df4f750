"""Training success (both pads), touch rate (one pad) and return of the two joint-velocity
runs against env steps, from their committed metrics.csv files.

    .venv/bin/python results/joint_velocity/plot.py
"""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).resolve().parent
RUNS = {"touch_reward 1 (the default)": HERE / "touch_reward_1", "touch_reward 0.1 (cpu_joint.toml)": HERE / "touch_reward_0.1"}
PANELS = (("recent_success_rate", "training success (both pads, last 100 episodes)"),
          ("recent_touched_rate", "touch rate (one pad: the paper's evaluation criterion)"),
          ("recent_episode_return", "episode return"))


def main() -> None:
    fig, axes = plt.subplots(1, len(PANELS), figsize=(5 * len(PANELS), 3.6))
    for label, run in RUNS.items():
        rows = list(csv.DictReader((run / "metrics.csv").open()))
        steps = [float(r["env_steps"]) / 1e3 for r in rows]
        for ax, (key, title) in zip(axes, PANELS):
            ax.plot(steps, [float(r[key]) for r in rows], label=label)
            ax.set_title(title, fontsize=9)
            ax.set_xlabel("env steps (thousands)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(HERE / "curves.png", dpi=110)


if __name__ == "__main__":
    main()

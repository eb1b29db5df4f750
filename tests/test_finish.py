"""The end of the main job (deploy/finish.py): evaluate the final policy, show one grasp from the archive."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import av
import cv2

from actors.expert_archive import archive_expert_episodes
from deploy.finish import show_a_grasp
from protocol.config import SystemConfig
from protocol.config_loading import load_config
from testkit.launching import SMOKE, launch_command

ROOT = Path(__file__).resolve().parents[1]


def test_the_last_successful_archived_episode_becomes_a_playable_video_and_a_strip(tmp_path: Path) -> None:
    config = load_config(SystemConfig, ROOT / "deploy/configs/cpu_learn.toml", [f"run.dir={json.dumps(str(tmp_path))}"])
    summaries = archive_expert_episodes(config, tmp_path, episodes=2)
    assert any(s.success for s in summaries)  # the scripted expert grasps
    said: list[str] = []
    written = show_a_grasp(config, said.append)
    assert written == [str(tmp_path / "grasp.mp4"), str(tmp_path / "grasp.png")], said
    with av.open(written[0]) as video:
        stream = video.streams.video[0]
        assert stream.codec_context.name == "h264"
        assert sum(1 for _ in video.decode(stream)) > 10
    strip = cv2.imread(written[1])
    assert strip.shape[1] > 4 * strip.shape[0]  # one row of steps, camera | mask each


def test_an_archive_without_a_grasp_says_so_and_writes_nothing(tmp_path: Path) -> None:
    config = load_config(SystemConfig, ROOT / "deploy/configs/cpu_learn.toml", [f"run.dir={json.dumps(str(tmp_path))}"])
    said: list[str] = []
    assert show_a_grasp(config, said.append) == []
    assert "no successful episode" in said[0]


def test_a_launch_with_finish_evaluations_prints_them_and_writes_finish_json(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    cmd = launch_command(SMOKE, ["run.total_steps=1024", "learner.steps_per_update=512", "run.time_budget_s=0",
                                 "run.finish_eval_episodes=2", f"run.dir={json.dumps(str(run_dir))}", "run.id='finish-test'"])
    done = subprocess.run(cmd, cwd=ROOT, env={**os.environ, "MUJOCO_GL": "egl"}, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    summary = json.loads((run_dir / "finish.json").read_text())
    assert set(summary["evaluations"]) == {"train", "ood"}
    for objects in ("train", "ood"):
        assert summary["evaluations"][objects]["episodes"] == 2
    assert "evaluation in distribution: grasped" in done.stdout
    assert "evaluation out of distribution: grasped" in done.stdout

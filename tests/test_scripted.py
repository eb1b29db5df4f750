"""The privileged scripted expert solves the task, so the task is solvable and success is detected right."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from actors.sim import ReachGraspEnv, ScriptedGrasper  # noqa: E402
from protocol.config import ALL_OBJECTS  # noqa: E402

EPISODES = 50


def run_episode(env, expert, seed, goal):
    _, info = env.reset(seed=seed, options={"goal": goal})
    expert.reset(env)
    terminated = truncated = False
    steps = 0
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(expert.act(env))
        steps += 1
    return info, terminated, reward, steps


def test_expert_grasps_every_object_in_at_least_90_percent_of_50_episodes():
    # State-only expert: the camera is not needed, so it is off (the physics is the same).
    env = ReachGraspEnv(objects="all", n_objects=5, control="ee_delta", camera=False, image_size=32)
    expert = ScriptedGrasper()
    rates = {}
    for k, goal in enumerate(ALL_OBJECTS):
        wins = 0
        for episode in range(EPISODES):
            info, terminated, reward, _ = run_episode(env, expert, seed=1000 * k + episode, goal=goal)
            assert terminated == info["success"]
            if info["success"]:
                wins += 1
                assert info["touched"] and reward > 10.0 - info["distance"]
                assert env.pad_contacts().all()
        rates[goal] = wins / EPISODES
    assert all(rate >= 0.9 for rate in rates.values()), rates


def test_expert_succeeds_with_the_papers_joint_velocity_control():
    env = ReachGraspEnv(objects="all", n_objects=5, camera=False, image_size=32)
    expert = ScriptedGrasper()
    results = [run_episode(env, expert, seed=77 + k, goal=goal) for k, goal in enumerate(ALL_OBJECTS)]
    assert sum(info["success"] for info, *_ in results) >= 7, [(i["goal"], i["success"]) for i, *_ in results]
    assert all(steps < 250 for info, _, _, steps in results if info["success"])


def test_doing_nothing_never_succeeds():
    env = ReachGraspEnv(max_steps=40, camera=False, image_size=32)
    env.reset(seed=0)
    for _ in range(40):
        _, reward, terminated, truncated, info = env.step(np.zeros(7))
        assert not info["touched"] and not terminated
        assert reward == pytest.approx(-info["distance"])
    assert truncated


def test_one_pad_is_touched_but_not_success():
    # Close on the goal from the side so only one pad can reach it: touched, not success.
    env = ReachGraspEnv(objects=["block"], n_objects=1, control="ee_delta", camera=False, image_size=32)
    env.reset(seed=0)
    expert = ScriptedGrasper()
    expert.reset(env)
    block = env.grasp_point("block")
    touched_only = False
    for _ in range(200):
        pinch = env.pinch_position()
        target = block + np.array([0.035, 0.0, 0.0])  # one finger right over the block's side
        if np.linalg.norm((target - pinch)[:2]) > 0.004:
            target[2] = pinch[2]
        move = np.clip((target - pinch) * 0.2 / env.cfg.ee_step_m, -1, 1)
        _, reward, terminated, _, info = env.step(np.append(move, -1.0))
        if info["touched"] and not info["success"]:
            touched_only = True
            assert reward == pytest.approx(-info["distance"] + 1.0)
            break
        assert not terminated
    assert touched_only


def test_gcrl_demo_writes_a_video_and_a_strip(tmp_path, capsys):
    from deploy.cli import main

    assert main(["demo", "--episodes", "2", "--image-size", "64", "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out
    assert "episode 0" in printed and "episode 1" in printed and "success" in printed
    import cv2

    strip = cv2.imread(str(tmp_path / "wrist_strip.png"))
    assert strip.shape == (2 * 64, 6 * 64, 3)
    videos = list(tmp_path.glob("wrist_camera.*"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000
    assert str(videos[0]) in printed
    from protocol.video import video_codec

    codec, frames = video_codec(videos[0])  # H.264, which browsers play (not OpenCV's mp4v)
    assert videos[0].suffix == ".mp4" and codec == "h264" and frames > 2


def test_reward_pays_touch_reward_per_touching_step_and_ten_for_the_grasp():
    env = ReachGraspEnv(control="ee_delta", camera=False, image_size=32, touch_reward=0.25)
    expert = ScriptedGrasper()
    env.reset(seed=3)
    expert.reset(env)
    touching_steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(expert.act(env))
        expected = -info["distance"] + 0.25 * info["touched"] + 10.0 * info["success"]
        assert reward == pytest.approx(expected)
        touching_steps += int(info["touched"])
    assert info["success"] and touching_steps >= 1


def test_the_gt_mask_count_covers_every_step_of_the_scripted_grasps():
    from benchmarks.experiments.gt_mask_empty import count_empty

    figures = count_empty(2)
    assert figures["successes"] == 2
    for table in ("by_phase", "by_distance"):
        assert sum(row["steps"] for row in figures[table].values()) == figures["steps"]
        assert sum(row["empty"] for row in figures[table].values()) == figures["empty_steps"]
    assert set(figures["by_phase"]) == {"hover", "descend", "close"}

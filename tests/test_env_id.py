"""``env.id``: the env as an extension point (docs/ARCHITECTURE.md, "Env"; ``actors/env_factory.py``).

The second env is ``tests/envs/scenes.py``'s dark-table scene, a plain gymnasium env of its
own id; one test trains on it through a real ``gcrl launch``. An env that lacks what a run
reads of it is refused as it is built, naming what is missing, in a test and in a real
actor process.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from actors.env_factory import (  # noqa: E402
    BUILT_IN_ENV_ID,
    INFO_DETECTOR,
    INFO_EVERY_RUN,
    INFO_EXPERT,
    INFO_POSE,
    EnvContractError,
    EnvNeeds,
    make_env,
    make_envs,
    needs_of,
)
from protocol.config import EnvConfig, SystemConfig  # noqa: E402
from protocol.config_loading import ConfigError, load_config  # noqa: E402
from testkit.launching import ROOT, finish, launch, log_text

DARK_TABLE = "tests.envs.scenes:gcrl_test/DarkTable-v0"
NO_BOXES = "tests.envs.scenes:gcrl_test/NoBoxes-v0"
SMALL = {"image_size": 32, "n_objects": 2, "control": "ee_delta", "max_steps": 20}
DETECTOR_RUN = ["env.image_size=32", "env.n_objects=2", "env.control='ee_delta'", "actors.mask_sync='latest'",
                "detector.backend='oracle'"]


def mean_colour(rgb_chw: np.ndarray) -> np.ndarray:
    return np.asarray(rgb_chw, np.float64).reshape(3, -1).mean(axis=1)


def test_the_default_is_the_built_in_task_and_it_keeps_every_part_of_the_contract() -> None:
    from actors.sim import ReachGraspEnv

    config = EnvConfig(**SMALL)
    assert config.id == BUILT_IN_ENV_ID
    everything = EnvNeeds({**INFO_EVERY_RUN, **INFO_DETECTOR, **INFO_POSE, **INFO_EXPERT},
                          {"render_detector_frame": "this test"})
    env = make_env(config, everything)
    try:
        assert isinstance(env, ReachGraspEnv)  # its own step_deferring_frames: built as it is
    finally:
        env.close()


def test_another_scene_is_built_from_its_id_and_stepped_the_way_the_actor_steps() -> None:
    config = load_config(SystemConfig, None, [*DETECTOR_RUN, f"env.id='{DARK_TABLE}'", "actors.mask_tracking='pose'"])
    dark = make_envs(config, 2)
    plain = make_env(EnvConfig(**SMALL))
    try:
        assert type(dark[0].unwrapped).__name__ == "DarkTableEnv" and len(dark) == 2
        obs, info = dark[0].reset(seed=3)
        reference, _ = plain.reset(seed=3)
        assert set(obs) == set(reference)
        red, _, blue = mean_colour(obs["rgb"])
        assert blue > 2 * red, "the wrist camera should see the dark blue table"
        red, _, blue = mean_colour(reference["rgb"])
        assert red > blue  # the built-in table is wood
        # No step_deferring_frames of its own: the factory's adapter steps it, frames and all.
        stepped = dark[0].step_deferring_frames(np.zeros(4, np.float32))
        dark[0].render_frames(stepped[0], stepped[4])
        assert stepped[0]["rgb"].shape == (3, 32, 32) and "camera_pose" in stepped[4]
    finally:
        for env in (*dark, plain):
            env.close()


def test_an_env_without_an_info_key_the_run_reads_is_refused_at_start_naming_it() -> None:
    config = load_config(SystemConfig, None, [*DETECTOR_RUN, f"env.id='{NO_BOXES}'"])
    assert "gt_boxes" in needs_of(config).info
    with pytest.raises(EnvContractError) as refused:
        make_envs(config, 2)
    message = str(refused.value)
    assert "'gt_boxes'" in message and "mask requests" in message, message
    assert "NoBoxesEnv" in message and 'docs/ARCHITECTURE.md, "Env"' in message, message
    assert isinstance(refused.value, ConfigError)  # a role exits 78 on it; the launcher stops the run
    # A run that never asks the detector does not read gt_boxes: the same env is fine there.
    gt_run = load_config(SystemConfig, None, [*DETECTOR_RUN, f"env.id='{NO_BOXES}'", "actors.mask_sync='gt_local'"])
    for env in make_envs(gt_run, 1):
        env.close()


def test_an_actor_process_on_such_an_env_exits_78_with_what_is_missing() -> None:
    args = [sys.executable, "-m", "deploy.cli", "actor", "--set", f"env.id='{NO_BOXES}'",
            "--set", "zenoh.gossip_scouting=false"]
    for item in DETECTOR_RUN:
        args += ["--set", item]
    done = subprocess.run(args, cwd=ROOT, env=dict(os.environ, MUJOCO_GL="egl"), capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 78, done.stdout[-2000:] + done.stderr[-2000:]
    assert "info after reset lacks 'gt_boxes'" in done.stderr, done.stderr[-2000:]


def test_an_id_gymnasium_does_not_know_says_how_to_name_one() -> None:
    for wrong in ("tests.envs.nowhere:gcrl_test/Gone-v0", "gcrl_test/NeverRegistered-v0"):
        with pytest.raises(ConfigError, match="module:Namespace/Name-v0"):
            make_env(EnvConfig(id=wrong, **SMALL))


@pytest.mark.slow
def test_the_second_env_trains_through_a_launch(tmp_path: Path) -> None:
    from protocol.archive import iter_episodes

    run_dir = tmp_path / "dark"
    proc = launch(tmp_path, "dark", [f"env.id='{DARK_TABLE}'", "run.total_steps=256", "run.time_budget_s=150"])
    out = finish(proc, 240)
    assert proc.returncode == 0, out[-4000:]
    assert "learner reached its step budget" in out, out[-3000:]
    assert f"1 x env {DARK_TABLE}" in log_text(run_dir / "logs" / "actor0.log")
    episodes = list(iter_episodes(run_dir / "rollouts"))
    assert episodes, "the actor archived no episode"
    red, _, blue = mean_colour(episodes[0].observations["rgb"][0])
    assert blue > 2 * red, "the archived frames should show the dark table"

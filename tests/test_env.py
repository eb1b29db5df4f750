"""The reach-and-grasp env: gymnasium's checker, seeding, GT masks, kinematics, contract, errors."""

from __future__ import annotations

import os
import subprocess
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402

from actors.sim import ReachGraspEnv, robot  # noqa: E402
from protocol.config import ALL_OBJECTS, EnvConfig  # noqa: E402
from protocol.config_loading import ConfigError  # noqa: E402
from protocol.spaces import action_dim, observation_shapes  # noqa: E402

SMALL = dict(image_size=48, detector_size=96)


@pytest.mark.parametrize("control", ["joint_velocity", "ee_delta"])
@pytest.mark.parametrize("goal_mode", ["onehot", "image", "mask"])
def test_gymnasium_check_env_passes(goal_mode, control):
    env = ReachGraspEnv(goal_mode=goal_mode, control=control, **SMALL)
    check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("goal_mode", ["onehot", "image", "mask"])
@pytest.mark.parametrize("control", ["joint_velocity", "ee_delta"])
def test_spaces_match_protocol(goal_mode, control):
    cfg = EnvConfig(goal_mode=goal_mode, control=control, proprio_time=(control == "ee_delta"), **SMALL)
    env = ReachGraspEnv(cfg)
    shapes = observation_shapes(cfg)
    assert set(env.observation_space.spaces) == set(shapes)
    for key, shape in shapes.items():
        assert env.observation_space[key].shape == shape
    assert env.action_space.shape == (action_dim(cfg),)
    obs, _ = env.reset(seed=0)
    for key, shape in shapes.items():
        assert obs[key].shape == shape
        assert obs[key].dtype == env.observation_space[key].dtype
    env.close()


def _rollout(env, seed, steps=15):
    obs, info = env.reset(seed=seed)
    trace = [obs, info["objects"], info["goal"]]
    rng = np.random.default_rng(123)
    for _ in range(steps):
        obs, reward, *_ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        trace.append((obs["proprio"].copy(), reward, obs["rgb"].copy()))
    return trace


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return all(np.array_equal(a[k], b[k]) for k in a)
    if isinstance(a, tuple):
        return all(_same(x, y) for x, y in zip(a, b))
    return bool(np.array_equal(a, b))


def test_seeded_reset_is_deterministic_across_envs():
    a, b = ReachGraspEnv(**SMALL), ReachGraspEnv(**SMALL)
    ta, tb = _rollout(a, 7), _rollout(b, 7)
    assert all(_same(x, y) for x, y in zip(ta, tb))
    # The same env replays an episode from its seed after other episodes.
    a.reset(seed=99)
    assert all(_same(x, y) for x, y in zip(_rollout(a, 7), tb))


def test_different_seeds_give_different_episodes():
    env = ReachGraspEnv(camera=False, **SMALL)
    layouts = set()
    for seed in range(20):
        env.reset(seed=seed)
        xy = env.data.qpos[env.obj_qpos[:, None] + np.arange(2)].round(4)
        layouts.add((env.goal, tuple(env.on_table), xy.tobytes()))
    assert len(layouts) == 20
    # Unseeded resets after one seeded one walk on: no two episodes repeat.
    env.reset(seed=5)
    seeds = [env.reset()[1]["seed"] for _ in range(10)]
    assert len(set(seeds)) == 10


def _segmentation(env, size):
    renderer = mujoco.Renderer(env.model, size, size)
    renderer.enable_segmentation_rendering()
    renderer.update_scene(env.data, camera=env.cam)
    seg = renderer.render()
    renderer.close()
    goal_body = env.obj_body[env.names.index(env.goal)]
    geoms = np.flatnonzero(env.model.geom_bodyid == goal_body)
    return (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM) & np.isin(seg[..., 0], geoms)


def test_gt_mask_covers_the_goal_pixels():
    size = 128
    env = ReachGraspEnv(image_size=size, detector_size=256, objects="all")
    for seed in range(12):
        obs, info = env.reset(seed=seed)
        goal_pixels = _segmentation(env, size)
        mask = obs["goal_mask"][0] > 0
        assert goal_pixels.sum() > 5, "the goal starts in the camera's view"
        covered = (goal_pixels & mask).sum() / goal_pixels.sum()
        assert covered >= 0.97, (seed, info["goal"], covered)
        rows, cols = np.nonzero(goal_pixels)
        seg_box_area = (np.ptp(rows) + 1) * (np.ptp(cols) + 1)
        assert mask.sum() <= 3.0 * seg_box_area + 40, "the box is the object's, not much more"
        assert info["goal_box"] is not None and info["goal_box"].dtype == np.float32
        assert info["goal"] in info["gt_names"]
        assert info["gt_boxes"].shape == (len(info["gt_names"]), 4)
        assert np.all(np.isin(np.unique(obs["goal_mask"]), [0, 255]))
    env.close()


def test_gt_mask_is_empty_when_the_goal_is_out_of_view_or_hidden():
    env = ReachGraspEnv(image_size=64, objects=["block", "cup"], n_objects=2)
    env.reset(seed=0, options={"goal": "block"})
    # Turn the wrist so the camera looks at the sky.
    env.data.qpos[env.arm_qpos[3]] += np.pi * 0.8
    mujoco.mj_forward(env.model, env.data)
    assert not env.observation()["goal_mask"].any()
    assert np.isnan(env.visible_boxes(800)[env.names.index("block")]).all()

    # Put the cup between the camera and the block: fully occluded.
    env.reset(seed=0, options={"goal": "block"})
    cam = env.data.cam_xpos[env.cam].copy()
    block = env.object_centres()[env.names.index("block")]
    adr = env.obj_qpos[env.names.index("cup")]
    env.data.qpos[adr:adr + 3] = 0.5 * (cam + block) - np.array([0, 0, 0.05])
    mujoco.mj_forward(env.model, env.data)
    assert _segmentation(env, 64).sum() == 0, "the scene really hides the block"
    assert not env.observation()["goal_mask"].any()


def test_paper_code_mask_style_is_a_square_on_the_goal():
    env = ReachGraspEnv(image_size=96, mask_style="paper_code")
    obs, info = env.reset(seed=3)
    rows, cols = np.nonzero(obs["goal_mask"][0])
    assert abs(np.ptp(rows) - np.ptp(cols)) <= 1
    half = 4.0 / info["distance"] * 96 / 224
    assert abs((np.ptp(cols) + 1) / 2 - half) <= 1.0
    box = info["goal_box"] * 96 / 800
    assert box[0] - 1 <= cols.mean() <= box[2] + 1 and box[1] - 1 <= rows.mean() <= box[3] + 1


@pytest.mark.parametrize("framing, red_share", [("table", (0.0, 0.3)), ("object", (0.6, 1.0))])
def test_goal_image_framing_object_fills_the_picture_with_the_object(framing, red_share):
    env = ReachGraspEnv(goal_mode="image", goal_image_framing=framing, **SMALL)
    env.reset(seed=0)
    picture = env.goal_image("apple").astype(int)
    assert picture.shape == (3, 48, 48)
    red = (picture[0] > picture[1] + picture[2]).mean()  # the apple is red; table and wall are not
    assert red_share[0] <= red <= red_share[1], (framing, red)
    env.close()


def test_few_boxes_are_projected_in_floats_to_the_bit_of_numpys():
    """Up to camera.FEW_BOXES boxes take a plain-float path: the same boxes as the vectorised
    one, to the bit, in view, clipped at the edges, reaching behind the camera and wholly behind it."""
    from actors.sim import camera

    rng = np.random.default_rng(0)
    cam_pos = np.array([0.5, 0.0, 1.0])
    angle = 0.3
    cam_mat = np.array([[1.0, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    kinds = {"in view": 0, "clipped": 0, "reaching behind": 0, "none": 0}
    for _ in range(3000):
        count = int(rng.integers(1, camera.FEW_BOXES + 1))
        centres = cam_pos + np.array([0, 0, -0.8]) + rng.normal(0, 0.6, (count, 1, 3))
        corners = centres + rng.uniform(-1, 1, (count, 8, 3)) * rng.uniform(0.02, 0.2, (count, 1, 1))
        size = int(rng.choice([48, 224, 800]))
        floats = camera.project_boxes(corners, cam_pos, cam_mat, robot.CAMERA_FOVY, size)
        vectorised = camera.project_boxes(np.concatenate([corners] * (camera.FEW_BOXES + 1)), cam_pos, cam_mat,
                                          robot.CAMERA_FOVY, size)[: len(corners)]
        assert np.array_equal(floats, vectorised, equal_nan=True)
        for box in floats:
            kind = ("none" if np.isnan(box[0]) else "reaching behind" if (box == (0, 0, size, size)).all()
                    else "clipped" if (box == 0).any() or (box == size).any() else "in view")
            kinds[kind] += 1
    assert min(kinds.values()) > 20, kinds  # every case was met


def test_forward_kinematics_match_ur10e_dh_parameters():
    env = ReachGraspEnv(camera=False, **SMALL)
    m, d = env.model, env.data
    flange = m.body("flange").id
    rng = np.random.default_rng(0)
    for _ in range(25):
        q = rng.uniform(-np.pi, np.pi, 6)
        d.qpos[env.arm_qpos] = q
        mujoco.mj_kinematics(m, d)
        expected = robot.dh_forward_kinematics(q)
        assert np.linalg.norm(d.xpos[flange] - robot.BASE_POS - expected[:3, 3]) < 1e-3
        assert np.abs(d.xmat[flange].reshape(3, 3) - expected[:3, :3]).max() < 1e-3


def test_robot_facts():
    env = ReachGraspEnv(camera=False, **SMALL)
    m = env.model
    lows, highs = m.jnt_range[[m.joint(j).id for j in robot.ARM_JOINTS]].T
    assert np.allclose(highs, [2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi], atol=1e-5)
    assert np.allclose(lows, -highs)
    assert np.allclose(m.actuator_forcerange[:6, 1], robot.TORQUE_LIMITS)
    masses = [m.body_mass[m.body(f"link{i + 1}").id] for i in range(6)]
    assert np.allclose(masses, robot.LINK_MASSES)
    assert m.cam_fovy[env.cam] == pytest.approx(65.0)
    assert np.allclose(m.opt.timestep, 0.024 / 12)
    for name in env.names:
        assert m.body_subtreemass[m.body(name).id] == pytest.approx(0.09)


def test_info_contract_and_detector_frame():
    env = ReachGraspEnv(detector_frame=True, image_size=48, detector_size=200, prompts={"apple": "red apple"})
    obs, info = env.reset(seed=1, options={"goal": "apple"})
    for key in ("success", "touched", "goal", "prompt", "objects", "n_objects", "distance", "seed",
                "goal_box", "gt_boxes", "gt_labels", "gt_names", "detector_frame", "mask_age"):
        assert key in info
    assert info["goal"] == "apple" and info["prompt"] == "red apple" and "red apple" in info["gt_labels"]
    assert info["detector_frame"].shape == (200, 200, 3) and info["detector_frame"].dtype == np.uint8
    assert env.render_detector_frame().shape == (200, 200, 3)
    assert info["n_objects"] == 5 and len(info["objects"]) == 5
    assert np.all((info["gt_boxes"] >= 0) & (info["gt_boxes"] <= 200))
    _, reward, terminated, truncated, info = env.step(np.zeros(7))
    assert reward == pytest.approx(-info["distance"]) and not terminated and not truncated


def test_envs_stepped_first_and_rendered_after_see_what_step_gives():
    # What an actor with several envs does: step them all, then render them all.
    settings = dict(detector_frame=True, n_objects=3, **SMALL)
    envs, references = ([ReachGraspEnv(**settings) for _ in range(2)] for _ in range(2))
    for k in range(2):
        envs[k].reset(seed=k)
        references[k].reset(seed=k)
    for step_actions in np.random.default_rng(0).uniform(-1, 1, (4, 2, 7)):
        stepped = [env.step_deferring_frames(a) for env, a in zip(envs, step_actions)]
        assert all(obs["rgb"] is None and info["detector_frame"] is None for obs, *_, info in stepped)
        for env, (obs, *_, info) in zip(envs, stepped):
            env.render_frames(obs, info)
        for (obs, *outcome, info), reference, a in zip(stepped, references, step_actions):
            expected_obs, *expected_outcome, expected_info = reference.step(a)
            for key in expected_obs:
                np.testing.assert_array_equal(obs[key], expected_obs[key])
            np.testing.assert_array_equal(info["detector_frame"], expected_info["detector_frame"])
            assert outcome == expected_outcome


def test_a_step_whose_frames_were_not_rendered_stops_the_next_one():
    env = ReachGraspEnv(**SMALL)
    env.reset(seed=0)
    obs, _, _, _, info = env.step_deferring_frames(np.zeros(7))
    for call in (lambda: env.step(np.zeros(7)), lambda: env.reset(seed=1), env.observation):
        with pytest.raises(RuntimeError, match="render_frames"):
            call()
    env.render_frames(obs, info)
    with pytest.raises(RuntimeError, match="no step is waiting"):
        env.render_frames(obs, info)
    env.step(np.zeros(7))


def test_truncates_at_max_steps():
    env = ReachGraspEnv(max_steps=5, camera=False, **SMALL)
    env.reset(seed=0)
    flags = [env.step(np.zeros(7))[3] for _ in range(5)]
    assert flags == [False] * 4 + [True]


def test_external_masks_arrive_with_their_age():
    env = ReachGraspEnv(mask_source="external", image_size=32)
    obs, info = env.reset(seed=0)
    assert not obs["goal_mask"].any() and info["mask_age"] == -1
    mask = np.zeros((32, 32), np.uint8)
    mask[4:10, 5:12] = 1
    env.set_goal_mask(mask, age_steps=2)
    assert env.observation()["goal_mask"][0, 4:10, 5:12].min() == 255
    obs, _, _, _, info = env.step(np.zeros(7))
    assert obs["goal_mask"].sum() == 255 * 42 and info["mask_age"] == 3
    env.set_goal_mask(None)
    assert not env.step(np.zeros(7))[0]["goal_mask"].any()
    with pytest.raises(ValueError, match="expected"):
        env.set_goal_mask(np.zeros((10, 10)))


@pytest.mark.parametrize(
    "overrides, words",
    [
        ({"objects": ["apple", "pear"]}, ["pear", "banana"]),
        ({"n_objects": 0}, ["between 1 and 5"]),
        ({"n_objects": 6}, ["between 1 and 5"]),
        ({"image_size": 0}, ["image_size"]),
        ({"goal_mode": "text"}, ["'onehot'", "'image'", "'mask'"]),
        ({"control": "torque"}, ["'joint_velocity'", "'ee_delta'"]),
        ({"mask_style": "circle"}, ["'bbox'", "'paper_code'"]),
        ({"colour": "red"}, ["colour", "goal_mode"]),
        ({"objects": "ood", "n_objects": 4}, ["only 3"]),
    ],
)
def test_bad_settings_raise_clear_errors(overrides, words):
    with pytest.raises(ConfigError) as err:
        ReachGraspEnv(**overrides)
    for word in words:
        assert word in str(err.value)


def test_ood_set_keeps_the_goal_on_the_table():
    env = ReachGraspEnv(objects="ood", n_objects=2, camera=False, **SMALL)
    for seed in range(10):
        _, info = env.reset(seed=seed)
        assert info["goal"] in info["objects"] and set(info["objects"]) <= {"banana", "alarm_clock", "cup"}
    env = ReachGraspEnv(goal_mode="onehot", camera=False, **SMALL)
    obs, info = env.reset(seed=4)
    assert obs["goal_onehot"][ALL_OBJECTS.index(info["goal"])] == 1.0 and obs["goal_onehot"].sum() == 1.0


def test_gymnasium_make_from_a_fresh_interpreter():
    code = (
        "import gymnasium as gym\n"
        "env = gym.make('actors.sim:gcrl/ReachGrasp-v0', image_size=32, n_objects=2)\n"
        "obs, info = env.reset(seed=0)\n"
        "assert obs['rgb'].shape == (3, 32, 32) and info['n_objects'] == 2\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env={**os.environ, "MUJOCO_GL": "egl"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")


def test_robot_assets_dir_that_lacks_the_models_is_named(tmp_path):
    with pytest.raises(ConfigError, match="ur10e.xml"):
        ReachGraspEnv(robot_assets_dir=str(tmp_path))


def test_ee_delta_moves_the_pinch_point_as_commanded_and_keeps_the_tool_down():
    env = ReachGraspEnv(control="ee_delta", camera=False, **SMALL)
    env.reset(seed=0)
    for _ in range(5):  # let the servos settle
        env.step(np.zeros(4))
    for axis in range(3):
        action = np.zeros(4)
        action[axis] = -1.0 if axis == 2 else 1.0
        for _ in range(4):  # get going: the arm has inertia
            env.step(action)
        start = env.pinch_position()
        for _ in range(8):
            env.step(action)
        moved = env.pinch_position() - start
        # Full action: up to ee_step_m per step once moving (less where a joint is at vmax).
        assert 0.5 * 8 * env.cfg.ee_step_m < abs(moved[axis]) < 1.1 * 8 * env.cfg.ee_step_m, (axis, moved)
        assert np.sign(moved[axis]) == action[axis]
        assert np.delete(np.abs(moved), axis).max() < 0.3 * abs(moved[axis])
    tool_z = env.data.site_xmat[env.pinch].reshape(3, 3)[:, 2]
    assert tool_z[2] < -0.99


def test_joint_velocity_action_turns_the_joint_at_the_servo_speed():
    env = ReachGraspEnv(camera=False, **SMALL)
    env.reset(seed=0)
    q0 = env.data.qpos[env.arm_qpos[0]]
    action = np.zeros(7)
    action[0] = 1.0
    for _ in range(20):
        env.step(action)
    speed = (env.data.qpos[env.arm_qpos[0]] - q0) / (20 * env.cfg.control_period_s)
    # target = q + a vmax dt: the kp 5000 / kv 500 servo settles at kp/kv * dt * vmax
    assert speed == pytest.approx(robot.VMAX[0] * env.cfg.control_period_s * robot.SERVO_KP / robot.SERVO_KV, rel=0.15)


def test_render_mode_rgb_array_shows_the_scene():
    env = ReachGraspEnv(render_mode="rgb_array", **SMALL)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8 and frame.std() > 10

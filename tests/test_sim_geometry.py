"""The env's per-step geometry against the plain formulas it implements."""

from __future__ import annotations

import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from actors.sim import ReachGraspEnv  # noqa: E402
from actors.sim.camera import NEAR, box_corners, project_boxes  # noqa: E402
from actors.sim.env import DOWN, EE_BOX, INVERSE_VMAX  # noqa: E402


def rotation(angles: np.ndarray) -> np.ndarray:
    (ca, cb, cc), (sa, sb, sc) = np.cos(angles), np.sin(angles)
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    return rz @ ry @ rx


def pinhole_box(corners_world: np.ndarray, cam_pos: np.ndarray, cam_rot: np.ndarray, fovy: float,
                size: int) -> list[float]:
    """The box one object's 8 world corners make in the image, corner by corner."""
    f = size / 2 / math.tan(math.radians(fovy) / 2)
    us, vs, behind = [], [], 0
    for corner in corners_world:
        x, y, z = cam_rot.T @ (corner - cam_pos)
        depth = -z
        behind += depth < NEAR
        depth = max(depth, NEAR)
        us.append(size / 2 + f * x / depth)
        vs.append(size / 2 - f * y / depth)
    if behind == 8:
        return [math.nan] * 4
    if behind:
        return [0.0, 0.0, float(size), float(size)]
    box = [min(max(v, 0.0), size) for v in (min(us), min(vs), max(us), max(vs))]
    return box if box[2] > box[0] and box[3] > box[1] else [math.nan] * 4


@settings(max_examples=200, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), spread=st.sampled_from([0.3, 1.0, 3.0]))
def test_object_boxes_are_the_pinhole_boxes_of_their_corners(seed, spread):
    # Objects in front of, beside, across and behind the camera; boxes in view, clipped and gone.
    rng = np.random.default_rng(seed)
    corners = np.stack([box_corners(rng.uniform(0.01, 0.3, 3), rng.normal(0, spread, 3)) for _ in range(5)])
    cam_pos, cam_rot = rng.normal(0, 0.2, 3), rotation(rng.uniform(-np.pi, np.pi, 3))
    fovy, size = float(rng.uniform(30, 90)), int(rng.choice([64, 224, 800]))
    boxes = project_boxes(corners, cam_pos, cam_rot, fovy, size)
    for box, world in zip(boxes, corners):
        np.testing.assert_allclose(box, pinhole_box(world, cam_pos, cam_rot, fovy, size), rtol=1e-9, atol=1e-9)


def test_ee_delta_joint_speeds_are_damped_least_squares_within_vmax():
    env = ReachGraspEnv(image_size=32, camera=False, control="ee_delta")
    rng = np.random.default_rng(0)
    d = env.data
    for _ in range(30):
        env.reset(seed=int(rng.integers(1000)))
        d.qpos[env.arm_qpos] += rng.uniform(-0.4, 0.4, 6)
        mujoco.mj_forward(env.model, d)
        velocity, dt = rng.normal(0, 0.5, 3), env.cfg.control_period_s
        speeds = env._ik_velocity(velocity)

        pinch, rot = d.site_xpos[env.pinch], d.site_xmat[env.pinch].reshape(3, 3)
        move = (np.clip(pinch + velocity * dt, *EE_BOX) - pinch) / dt
        turn = sum(np.cross(rot[:, n], DOWN[:, n]) for n in range(3))  # each tool axis to its wanted one
        wanted = np.concatenate([move, 0.2 / dt * turn])
        jacp, jacr = np.zeros((3, env.model.nv)), np.zeros((3, env.model.nv))
        mujoco.mj_jacSite(env.model, d, jacp, jacr, env.pinch)
        j = np.vstack([jacp, jacr])[:, env.arm_dof]
        qdot = j.T @ np.linalg.solve(j @ j.T + 1e-4 * np.eye(6), wanted)
        np.testing.assert_allclose(speeds, qdot / max(1.0, np.max(np.abs(qdot) * INVERSE_VMAX)), rtol=1e-7,
                                   atol=1e-10)
    env.close()


def test_outline_boxes_fit_the_objects_pixels_and_corner_boxes_do_not():
    """A GT box fitted to the object's outline is the box a perfect detector draws around its
    pixels (to a pixel in the median, at the detector's 224 px, along five scripted grasps); the
    box of its 3D bounding box's corners holds the object with a margin."""
    from actors.sim.scripted import ScriptedGrasper
    from benchmarks.experiments.gt_box_fit import pixel_box

    size = 224
    excess = {}
    for fit in ("outline", "corners"):
        env = ReachGraspEnv(image_size=48, goal_mode="mask", objects="train", n_objects=1, control="ee_delta",
                            gt_box_fit=fit, detector_size=size)
        renderer = mujoco.Renderer(env.model, size, size)
        renderer.enable_segmentation_rendering()
        expert, rows = ScriptedGrasper(), []
        for episode in range(5):
            env.reset(seed=episode)
            expert.reset(env)
            for step in range(60):
                _, _, terminated, truncated, info = env.step(expert.act(env))
                if terminated or truncated:
                    break
                seen = pixel_box(env, renderer) if step % 5 == 0 else None
                if seen is not None and info["goal_box"] is not None:
                    rows.append((info["goal_box"] - seen) * (-1, -1, 1, 1))  # > 0: the box is wider
        renderer.close()
        env.close()
        excess[fit] = np.array(rows)
    assert len(excess["outline"]) >= 30
    assert np.all(np.abs(np.median(excess["outline"], axis=0)) <= 1.0), np.median(excess["outline"], axis=0)
    assert excess["outline"].min() >= -2.5  # never cuts into the object by more than its sampling allows
    assert np.median(excess["corners"], axis=0).max() >= 3.0  # the margin the outline fit takes away

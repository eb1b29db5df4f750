"""The env's compiled per-step geometry against the plain formulas it implements."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from actors.sim.camera import NEAR, box_corners, project_object_boxes
from actors.sim.control import ee_joint_speeds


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
    k = 5
    xmat = np.stack([rotation(rng.uniform(-np.pi, np.pi, 3)).ravel() for _ in range(k + 2)])
    xpos = rng.normal(0, spread, (k + 2, 3))
    bodies = rng.permutation(k + 2)[:k]
    local = np.stack([box_corners(rng.uniform(0.01, 0.3, 3), rng.normal(0, 0.05, 3)) for _ in range(k)])
    cam_pos, cam_rot = rng.normal(0, 0.2, 3), rotation(rng.uniform(-np.pi, np.pi, 3))
    fovy, size = float(rng.uniform(30, 90)), int(rng.choice([64, 224, 800]))

    rows = rng.permutation(k + 3)[:k]  # each object's row of the answer; the other rows stay
    out = np.full((k + 3, 4), -7.0)
    project_object_boxes(xmat, xpos, bodies, local, cam_pos, cam_rot.ravel(), fovy, size, rows, out)
    for i, b in enumerate(bodies):
        world = local[i] @ xmat[b].reshape(3, 3).T + xpos[b]
        np.testing.assert_allclose(out[rows[i]], pinhole_box(world, cam_pos, cam_rot, fovy, size), rtol=1e-9,
                                   atol=1e-9)
    assert (np.delete(out, rows, axis=0) == -7.0).all()


def test_ik_joint_speeds_are_damped_least_squares_within_vmax():
    rng = np.random.default_rng(0)
    for _ in range(50):
        nv = 14
        jacobian = rng.normal(0, 0.5, (6, nv))
        dofs = np.sort(rng.permutation(nv)[:6])
        pinch, rot = rng.normal(0, 0.5, 3), rotation(rng.uniform(-0.5, 0.5, 3))
        velocity, dt = rng.normal(0, 0.3, 3), 0.024
        low, high = pinch - rng.uniform(0, 0.01, 3), pinch + rng.uniform(0, 0.01, 3)
        inverse_vmax, damping = 1 / rng.uniform(1, 3, 6), 1e-4
        out = np.empty(6)
        ee_joint_speeds(jacobian, dofs, pinch, rot.ravel(), velocity, dt, low, high, inverse_vmax, damping, out)

        wanted_position = np.clip(pinch + velocity * dt, low, high)
        down = np.diag([1.0, -1.0, -1.0])  # the tool frame pointing down
        turn = sum(np.cross(rot[:, n], down[:, n]) for n in range(3))  # from each tool axis to its wanted one
        wanted = np.concatenate([(wanted_position - pinch) / dt, 0.2 / dt * turn])
        j = jacobian[:, dofs]
        qdot = j.T @ np.linalg.solve(j @ j.T + damping * np.eye(6), wanted)
        qdot /= max(1.0, np.max(np.abs(qdot) * inverse_vmax))
        np.testing.assert_allclose(out, qdot, rtol=1e-7, atol=1e-10)

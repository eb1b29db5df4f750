"""Ground-truth boxes: project objects' bounding boxes into the wrist camera.

Pinhole model consistent with MuJoCo's renderer: the camera looks down its -z axis,
f = (H/2) / tan(fovy/2), u = W/2 + f x / (-z), v = H/2 - f y / (-z) (v grows downwards).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

NEAR = 0.01  # m; a corner closer than this to the camera plane makes the box the whole image


def box_corners(half: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box in an object's local frame."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    return centre + signs * half


@njit(cache=True)
def project_object_boxes(xmat: np.ndarray, xpos: np.ndarray, bodies: np.ndarray, local_corners: np.ndarray,
                         cam_pos: np.ndarray, cam_mat: np.ndarray, fovy_deg: float, size: int,
                         rows: np.ndarray, out: np.ndarray) -> None:
    """Each object's box x0, y0, x1, y1 in a ``size`` x ``size`` image, written into row ``rows[i]``
    of ``out`` (N, 4) for object ``i``; the other rows are left as they are.

    Object ``i`` is body ``bodies[i]`` (its pose from MuJoCo's ``xmat``, ``xpos``), with the
    (8, 3) bounding-box corners ``local_corners[i]`` in its own frame; ``cam_mat`` is the
    camera's row-major rotation. Boxes are clipped to the image. A box with no area left (out
    of view) is NaNs, one with every corner behind the camera's near plane too; one with only
    some there reaches past the camera and fills the view.

    Compiled (numba, cached on disk): as numpy expressions this was some thirty calls on
    arrays of a few rows, every env step, each call's dispatch costing more than its arithmetic.
    """
    f = (size / 2) / math.tan(math.radians(fovy_deg) / 2)
    for i in range(bodies.shape[0]):
        r, p = xmat[bodies[i]], xpos[bodies[i]]
        x0 = y0 = np.inf
        x1 = y1 = -np.inf
        near = 0
        for c in range(8):
            lx, ly, lz = local_corners[i, c, 0], local_corners[i, c, 1], local_corners[i, c, 2]
            # The corner in the world, relative to the camera; then in camera axes: R_cam^T (p - c).
            wx = r[0] * lx + r[1] * ly + r[2] * lz + p[0] - cam_pos[0]
            wy = r[3] * lx + r[4] * ly + r[5] * lz + p[1] - cam_pos[1]
            wz = r[6] * lx + r[7] * ly + r[8] * lz + p[2] - cam_pos[2]
            x = cam_mat[0] * wx + cam_mat[3] * wy + cam_mat[6] * wz
            y = cam_mat[1] * wx + cam_mat[4] * wy + cam_mat[7] * wz
            depth = -(cam_mat[2] * wx + cam_mat[5] * wy + cam_mat[8] * wz)
            if depth < NEAR:
                near += 1
            depth = max(depth, NEAR)
            u, v = x / depth * f + size / 2, y / depth * -f + size / 2
            x0, x1, y0, y1 = min(x0, u), max(x1, u), min(y0, v), max(y1, v)
        x0, x1 = min(max(x0, 0.0), size), min(max(x1, 0.0), size)
        y0, y1 = min(max(y0, 0.0), size), min(max(y1, 0.0), size)
        if near == 8 or (near == 0 and (x1 <= x0 or y1 <= y0)):
            x0 = y0 = x1 = y1 = np.nan
        elif near > 0:
            x0, y0, x1, y1 = 0.0, 0.0, float(size), float(size)
        row = out[rows[i]]
        row[0], row[1], row[2], row[3] = x0, y0, x1, y1


def project_points(points: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray, fovy_deg: float, size: int):
    """(K, 3) world points -> (K, 2) pixel coordinates and (K,) depths (m, along the view)."""
    f = (size / 2) / math.tan(math.radians(fovy_deg) / 2)
    p_cam = (points - cam_pos) @ cam_mat
    depth = -p_cam[:, 2]
    safe = np.where(depth > NEAR, depth, NEAR)
    uv = np.stack([size / 2 + f * p_cam[:, 0] / safe, size / 2 - f * p_cam[:, 1] / safe], axis=1)
    return uv, depth

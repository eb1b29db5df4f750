"""Ground-truth boxes: project objects' bounding boxes into the wrist camera.

Pinhole model consistent with MuJoCo's renderer: the camera looks down its -z axis,
f = (H/2) / tan(fovy/2), u = W/2 + f x / (-z), v = H/2 - f y / (-z) (v grows downwards).
"""

from __future__ import annotations

import math

import numpy as np

NEAR = 0.01  # m; a corner closer than this to the camera plane makes the box the whole image


def box_corners(half: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box in an object's local frame."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    return centre + signs * half


def project_boxes(
    corners_world: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray, fovy_deg: float, size: int
) -> np.ndarray:
    """(K, 8, 3) world corners -> (K, 4) boxes x0, y0, x1, y1 in a ``size`` x ``size`` image.

    Boxes are clipped to the image; a box with no area left (out of view, behind the
    camera) comes back as NaNs.
    """
    f = (size / 2) / math.tan(math.radians(fovy_deg) / 2)
    p_cam = (corners_world - cam_pos) @ cam_mat  # R^T (p - c) for every corner
    depth = -p_cam[..., 2]
    near = depth < NEAR
    safe = np.where(near, NEAR, depth)
    u = size / 2 + f * p_cam[..., 0] / safe
    v = size / 2 - f * p_cam[..., 1] / safe
    boxes = np.empty((len(u), 4))
    u.min(1, out=boxes[:, 0])
    v.min(1, out=boxes[:, 1])
    u.max(1, out=boxes[:, 2])
    v.max(1, out=boxes[:, 3])
    np.minimum(np.maximum(boxes, 0.0, out=boxes), float(size), out=boxes)  # np.clip's dispatch costs more
    if near.any():
        boxes[near.any(1)] = (0.0, 0.0, size, size)  # reaches behind the camera: it fills the view
    empty = (boxes[:, 2] <= boxes[:, 0]) | (boxes[:, 3] <= boxes[:, 1]) | near.all(1)
    boxes[empty] = np.nan
    return boxes


def project_points(points: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray, fovy_deg: float, size: int):
    """(K, 3) world points -> (K, 2) pixel coordinates and (K,) depths (m, along the view)."""
    f = (size / 2) / math.tan(math.radians(fovy_deg) / 2)
    p_cam = (points - cam_pos) @ cam_mat
    depth = -p_cam[:, 2]
    safe = np.where(depth > NEAR, depth, NEAR)
    uv = np.stack([size / 2 + f * p_cam[:, 0] / safe, size / 2 - f * p_cam[:, 1] / safe], axis=1)
    return uv, depth

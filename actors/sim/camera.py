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
    """(K, P, 3) world points (a box's 8 corners, an object's outline) -> (K, 4) boxes x0, y0,
    x1, y1 around each set's image in a ``size`` x ``size`` image.

    Boxes are clipped to the image; a box with no area left (out of view, behind the
    camera) comes back as NaNs.
    """
    f = (size / 2) / math.tan(math.radians(fovy_deg) / 2)
    p_cam = (corners_world - cam_pos) @ cam_mat  # R^T (p - c) for every corner
    if len(p_cam) <= FEW_BOXES and p_cam.shape[1] <= 8:
        return _boxes_in_floats(p_cam.tolist(), f, size)
    depth = -p_cam[..., 2]
    near = depth < NEAR
    # (K, 8, 2) pixel coordinates u, v in one expression: numpy's per-call cost is most of this
    # function's, so it makes as few calls as it can.
    uv = p_cam[..., :2] / np.maximum(depth, NEAR)[..., None] * np.array((f, -f)) + size / 2
    boxes = np.concatenate((uv.min(1), uv.max(1)), axis=1)  # x0, y0, x1, y1
    np.minimum(np.maximum(boxes, 0.0, out=boxes), float(size), out=boxes)  # np.clip's dispatch costs more
    if near.any():
        boxes[near.any(1)] = (0.0, 0.0, size, size)  # reaches behind the camera: it fills the view
        boxes[near.all(1)] = np.nan
    boxes[(boxes[:, 2] <= boxes[:, 0]) | (boxes[:, 3] <= boxes[:, 1])] = np.nan  # no area left
    return boxes


# Up to this many boxes of 8 corners, plain floats cost less than numpy's calls (1 box: 10 us
# against 27, 3: 22 against 29); the arithmetic is the same, so are the boxes, to the bit.
FEW_BOXES = 3


def _boxes_in_floats(p_cam: list, f: float, size: int) -> np.ndarray:
    """``project_boxes``' rule from the corners in camera coordinates, one box at a time."""
    half, s = size / 2, float(size)
    boxes = []
    for corners in p_cam:
        us, vs, near = [], [], 0
        for x, y, z in corners:
            depth = -z
            near += depth < NEAR
            depth = depth if depth > NEAR else NEAR
            us.append(x / depth * f + half)
            vs.append(y / depth * -f + half)
        if near == len(corners):
            boxes.append((math.nan,) * 4)  # all behind the camera
        elif near:
            boxes.append((0.0, 0.0, s, s))  # reaches behind the camera: it fills the view
        else:
            x0, y0, x1, y1 = (min(max(v, 0.0), s) for v in (min(us), min(vs), max(us), max(vs)))
            boxes.append((x0, y0, x1, y1) if x1 > x0 and y1 > y0 else (math.nan,) * 4)  # no area left: NaN
    return np.array(boxes, np.float64).reshape(-1, 4)


def project_points(points: np.ndarray, cam_pos: np.ndarray, cam_mat: np.ndarray, fovy_deg: float, size: int):
    """(K, 3) world points -> (K, 2) pixel coordinates and (K,) depths (m, along the view)."""
    f = (size / 2) / math.tan(math.radians(fovy_deg) / 2)
    p_cam = (points - cam_pos) @ cam_mat
    depth = -p_cam[:, 2]
    safe = np.where(depth > NEAR, depth, NEAR)
    uv = np.stack([size / 2 + f * p_cam[:, 0] / safe, size / 2 - f * p_cam[:, 1] / safe], axis=1)
    return uv, depth

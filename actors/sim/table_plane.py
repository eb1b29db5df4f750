"""A box's corners lifted onto the table plane from one camera pose and projected from another.

The geometry of carrying a detection with the camera's pose (``actors.mask_tracking =
"pose"``, ``actors/masks/pose.py``) and of the env's late ground-truth masks
(``env.gt_mask_delay_steps``, ``actors/sim/late_masks.py``): one place, so both move a box
the same way.
"""

from __future__ import annotations

import math

import numpy as np

from actors.sim.camera import project_points
from actors.sim.robot import CAMERA_FOVY, TABLE_Z

# Half the height of a typical object: where a box's corners are lifted to. The best
# constant over the scripted grasps of the training objects (0.02-0.06 m all within 0.05 IoU).
PLANE_Z = TABLE_Z + 0.03
NEAR = 0.01  # m; a lifted corner this close to (or behind) the camera plane has left the view


def camera_rays(boxes: np.ndarray, size: int) -> np.ndarray:
    """(K, 4) boxes in a ``size`` image -> (K, 4, 3) rays through their corners, camera frame."""
    f = (size / 2) / math.tan(math.radians(CAMERA_FOVY) / 2)
    x0, y0, x1, y1 = (boxes[:, i] for i in range(4))
    us = np.stack([x0, x1, x0, x1], axis=1)
    vs = np.stack([y0, y0, y1, y1], axis=1)
    return np.stack([(us - size / 2) / f, -(vs - size / 2) / f, -np.ones_like(us)], axis=2)


def lift_to_table(boxes: np.ndarray, pose: np.ndarray, size: int) -> np.ndarray | None:
    """The corners of ``boxes`` (seen from ``pose``: position, then rotation row-major) on the table plane.

    -> (K, 4, 3) world points, or None when a corner's ray does not meet the plane ahead."""
    position, rotation = pose[:3], pose[3:12].reshape(3, 3)
    directions = camera_rays(boxes, size) @ rotation.T  # camera frame -> world
    down = directions[..., 2]
    if not (down < -1e-6).all():
        return None
    reach = (PLANE_Z - position[2]) / down
    if not (reach > 0).all():
        return None
    return position + reach[..., None] * directions


def project_to_box(points: np.ndarray, pose: np.ndarray, size: int) -> np.ndarray:
    """(K, 4, 3) world points seen from ``pose`` -> (K', 4) boxes around each set, those still in view."""
    uv, depth = project_points(points.reshape(-1, 3), pose[:3], pose[3:12].reshape(3, 3), CAMERA_FOVY, size)
    uv, depth = uv.reshape(-1, 4, 2), depth.reshape(-1, 4)
    boxes = np.concatenate([uv.min(axis=1), uv.max(axis=1)], axis=1).clip(0.0, float(size))
    visible = (depth > NEAR).all(axis=1) & (boxes[:, 2] - boxes[:, 0] >= 1.0) & (boxes[:, 3] - boxes[:, 1] >= 1.0)
    return boxes[visible].astype(np.float32)

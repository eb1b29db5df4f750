"""Leave out of a frame the geoms its camera cannot see.

The software renderer (llvmpipe) pays a fixed cost for every geom in the scene, seen or
not: about 5 us each here. At the policy's 48 px that is most of a frame, and most of a
scene's geoms lie outside the wrist camera's view (the arm behind it, the objects parked
off the table). ``OutOfView`` finds, every frame, the geoms whose bounding sphere lies
wholly outside the camera's view pyramid and moves them, for ``mjv_updateScene`` only,
into a geom group that the camera's ``MjvOption`` hides. A geom wholly outside the view
draws no pixel, so the frame is the same, pixel for pixel (``tests/test_frames.py``), and
the model is left as it was.

It culls by the view's four sides and by what lies behind the camera, never by its near
or far plane: a near plane clips a geom, and a missed cull costs time, a wrong one pixels.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

SPHERE_MARGIN = (1.01, 1e-3)  # bounding radii scaled and padded (m): the tessellated shapes lie inside


class OutOfView:
    """The geoms of ``model`` outside fixed camera ``camera_id``'s view at ``aspect`` = width / height.

    ``usable`` is False (and every geom is drawn) where the camera's view is not the pyramid
    of its ``fovy`` (an orthographic camera, one with sensor intrinsics or lens distortion) or
    every geom group is taken.
    """

    def __init__(self, model: mujoco.MjModel, camera_id: int, aspect: float, option: mujoco.MjvOption) -> None:
        self.model, self.camera_id = model, camera_id
        taken = set(model.geom_group.tolist())
        free = [g for g in range(mujoco.mjNGROUP) if g not in taken]
        perspective = int(model.cam_projection[camera_id]) == int(mujoco.mjtProjection.mjPROJ_PERSPECTIVE)
        pyramid = perspective and not model.cam_sensorsize[camera_id].any() and not model.cam_distortion[camera_id].any()
        self.usable = bool(free) and pyramid
        self.group = free[-1] if free else -1  # where the geoms out of view go, for the scene only
        if not self.usable:
            return
        option.geomgroup[self.group] = 0
        tan_y = math.tan(math.radians(float(model.cam_fovy[camera_id])) / 2)
        tan_x = tan_y * aspect
        # A point (x, y, z) in the camera's frame (it looks down -z) is in view when
        # |x| <= tan_x (-z) and |y| <= tan_y (-z): four planes through the camera.
        self._tan = (tan_x, tan_y)
        self._norm = (math.sqrt(1 + tan_x * tan_x), math.sqrt(1 + tan_y * tan_y))
        unbounded = (model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE) | (model.geom_type == mujoco.mjtGeom.mjGEOM_HFIELD)
        radius = model.geom_rbound * SPHERE_MARGIN[0] + SPHERE_MARGIN[1]
        self._radius = np.where(unbounded | (model.geom_rbound <= 0), np.inf, radius)

    def outside(self, data: mujoco.MjData) -> np.ndarray:
        """(ngeom,) bool: the geoms whose bounding sphere lies wholly outside the view."""
        p = (data.geom_xpos - data.cam_xpos[self.camera_id]) @ data.cam_xmat[self.camera_id].reshape(3, 3)
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        (tan_x, tan_y), (norm_x, norm_y) = self._tan, self._norm
        beyond_x = (np.abs(x) + tan_x * z) / norm_x  # signed distance past the nearer side plane
        beyond_y = (np.abs(y) + tan_y * z) / norm_y
        return (np.maximum(np.maximum(beyond_x, beyond_y), z) > self._radius)

    def update_scene(self, data: mujoco.MjData, option: mujoco.MjvOption, camera: mujoco.MjvCamera,
                     scene: mujoco.MjvScene) -> None:
        """``mjv_updateScene`` with the geoms outside the view left out; the model's groups restored."""
        hidden = np.flatnonzero(self.outside(data)) if self.usable else np.zeros(0, np.int64)
        groups = self.model.geom_group
        kept = groups[hidden]
        groups[hidden] = self.group
        try:
            mujoco.mjv_updateScene(self.model, data, option, None, camera, mujoco.mjtCatBit.mjCAT_ALL, scene)
        finally:
            groups[hidden] = kept

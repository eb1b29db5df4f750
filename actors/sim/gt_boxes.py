"""Ground-truth boxes: which objects on the table the wrist camera sees, and where.

Every env step projects each object's points into the camera (``camera.project_boxes``) and
boxes them: the points on its outline (``env.gt_box_fit = "outline"``, ``scene.object_outline``)
or the eight corners of its 3D bounding box (``"corners"``). Then it casts a ray from the
camera to the object's geom centres, so an object hidden behind another, or behind the arm,
has no box. The env's GT masks, the oracle detector's answers and
the archive's true boxes all come from here.
"""

from __future__ import annotations

import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402

from actors.sim import robot  # noqa: E402
from actors.sim.camera import project_boxes  # noqa: E402


class VisibleBoxes:
    """The boxes of ``object_bodies`` (one body per object name) seen by camera ``camera``.

    ``local_points`` are each object's (P_k, 3) points in its own frame that its box is fitted
    to; ``start_episode`` names the objects on the table, the only ones that can be seen.
    """

    def __init__(self, model: mujoco.MjModel, object_bodies: np.ndarray, local_points: list[np.ndarray],
                 camera: int) -> None:
        self.model, self.camera = model, camera
        self.object_bodies, self.local_points = object_bodies, local_points
        self.object_geoms = [np.flatnonzero(model.geom_bodyid == b) for b in object_bodies]  # the rays' targets
        object_of_geom = np.full(model.ngeom, -1, np.int64)
        for k, geoms in enumerate(self.object_geoms):
            object_of_geom[geoms] = k
        self._object_of_geom = object_of_geom.tolist() + [-1]  # [-1]: mj_ray's "no geom hit"
        self._hit = np.zeros(1, np.int32)
        self._no_boxes = np.full((len(object_bodies), 4), np.nan)
        self.start_episode(np.zeros(0, np.int64))

    def start_episode(self, on_table: np.ndarray) -> None:
        """What every step of an episode reads about its objects, worked out once."""
        self._on_table, self._on_table_list = on_table, on_table.tolist()
        self._bodies = self.object_bodies[on_table]
        # One array of equal rows: each object's points padded with copies of its first, which
        # leave its box as it is, so a step projects every object in one set of numpy calls.
        chosen = [self.local_points[k] for k in self._on_table_list]
        most = max((len(p) for p in chosen), default=0)
        self._points = np.stack([np.concatenate([p, np.repeat(p[:1], most - len(p), axis=0)]) for p in chosen]) \
            if chosen else np.zeros((0, 8, 3))
        self._first_geoms = np.array([self.object_geoms[k][0] for k in self._on_table_list], np.int64)

    def boxes(self, data: mujoco.MjData, size: int) -> tuple[np.ndarray, list[int]]:
        """-> ((n_objects, 4) boxes at ``size`` pixels, NaN rows for objects out of view, occluded
        or off the table; the indices of the objects seen, ascending)."""
        d, boxes = data, self._no_boxes.copy()
        points = self._points @ d.xmat[self._bodies].reshape(-1, 3, 3).transpose(0, 2, 1)
        points += d.xpos[self._bodies][:, None, :]
        cam_pos = d.cam_xpos[self.camera]
        boxes[self._on_table] = project_boxes(points, cam_pos, d.cam_xmat[self.camera].reshape(3, 3),
                                              robot.CAMERA_FOVY, size)
        in_view = (boxes[:, 0] == boxes[:, 0]).tolist()  # NaN rows are out of view, or off the table
        first_rays = d.geom_xpos[self._first_geoms] - cam_pos  # every object's first ray at once
        seen = []
        for row, k in enumerate(self._on_table_list):
            if in_view[k]:
                if self._in_sight(d, k, cam_pos, first_rays[row]):
                    seen.append(k)
                else:
                    boxes[k] = np.nan
        seen.sort()
        return boxes, seen

    def _in_sight(self, d: mujoco.MjData, k: int, cam_pos: np.ndarray, first_ray: np.ndarray) -> bool:
        """Does a ray from the camera to one of object ``k``'s geom centres meet ``k`` first?

        Much cheaper than a segmentation render. One ray at a time, stopping at the first that
        sees the object: a visible object usually costs one ray (1 us), where mj_multiRay's
        set-up alone costs 15 us on this model. ``first_ray`` aims at its first geom.
        """
        if self._ray_meets(d, k, cam_pos, first_ray):
            return True
        return any(self._ray_meets(d, k, cam_pos, ray) for ray in d.geom_xpos[self.object_geoms[k][1:]] - cam_pos)

    def _ray_meets(self, d: mujoco.MjData, k: int, cam_pos: np.ndarray, ray: np.ndarray) -> bool:
        mujoco.mj_ray(self.model, d, cam_pos, ray, None, True, -1, self._hit)
        return self._object_of_geom[self._hit[0]] == k  # -1 (nothing hit) is no object's

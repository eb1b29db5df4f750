"""A mask that keeps up through the arm's own motion: move the box with the camera.

The detector's box belongs to the frame that was sent, ``age`` steps ago. Between that
frame and now the wrist camera moved, and the robot knows exactly how: the camera's pose
comes from the arm's forward kinematics every step (here ``info["camera_pose"]``, on a
real arm the joint encoders and the hand-eye calibration). The objects lie on the table,
whose height is known. So each corner of the box is lifted, along its camera ray, onto a
plane just above the table top, from the pose the frame was taken at; every step those
four points are projected from the current pose, and the mask is the box around them.

Unlike optical flow (:mod:`actors.masks.flow`) it needs no corners in a 48 px image,
costs about 0.1 ms a step (flow 0.5-0.7), and does not lose the track when the arm moves
fast. ``benchmarks/experiments/mask_tracking.py`` (``results/benchmarks/mask_tracking*.json``): with the
mask 20 steps stale, on the scripted grasp's path with noise 1.0, the mask shown matches
the current frame's true mask with IoU 0.54, against 0.45 moved by optical flow and 0.13
as it is (0.59 / 0.51 / 0.26 with noise 0.3). It is exact for a flat object on the table
and off by the object's height otherwise, so it is weakest very close to a tall object.
A box that leaves the view gives an empty mask while it is out (counted once each time it
leaves), and comes back with the camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from actors.masks.carried import CarriedMasks
from actors.sim.table_plane import lift_to_table, project_to_box
from protocol.masks import boxes_to_mask, scale_boxes


@dataclass
class EnvReprojection:
    poses: dict[int, np.ndarray] = field(default_factory=dict)  # step -> camera pose, from the request in flight on
    points: np.ndarray | None = None  # the last detection's corners on the table plane
    seen: tuple[int, int] = (0, 0)  # (replies, mask_step) of the detection last lifted
    anchored_step: int = -1
    in_view: int = 0  # of the lifted boxes, how many the last step saw
    tracked: bool = False


class MaskReprojection(CarriedMasks):
    """Per env: keep the camera poses of frames in flight, lift each reply's box, project it every step."""

    def __init__(self, image_size: int, n_envs: int) -> None:
        super().__init__(image_size, [EnvReprojection() for _ in range(n_envs)])

    def _remember(self, env: EnvReprojection, step: int, frame: np.ndarray, pose: np.ndarray | None) -> None:
        if pose is not None:
            env.poses.setdefault(step, np.asarray(pose, np.float64))

    def _mask(self, env: EnvReprojection, state: Any, step: int, frame: np.ndarray,
              pose: np.ndarray | None) -> np.ndarray:
        if pose is None:
            raise ValueError("mask_tracking = 'pose' needs the camera pose of every step (info['camera_pose'])")
        self._remember(env, step, frame, pose)
        if (state.replies, state.mask_step) != env.seen:  # a new detection (or a refusal that emptied it)
            env.seen = (state.replies, state.mask_step)
            env.points, env.anchored_step = None, -1
            boxes = np.asarray(state.boxes, np.float32).reshape(-1, 4)
            frame_size = (int(state.frame_size[0]), int(state.frame_size[1]))
            seen_from = env.poses.get(state.mask_step)
            if len(boxes) and min(frame_size) > 0 and seen_from is not None:
                scaled = np.asarray(scale_boxes(boxes, frame_size, (self.size, self.size)), np.float64)
                env.points = lift_to_table(scaled.reshape(-1, 4), seen_from, self.size)
                env.in_view = 0 if env.points is None else len(env.points)
                if env.points is None:
                    self._count_lost("above_horizon")
                env.anchored_step = state.mask_step
        oldest = min(step, state.pending.step) if state.pending is not None else step
        env.poses = {s: p for s, p in env.poses.items() if s >= oldest}
        if env.anchored_step < 0 or step <= env.anchored_step:
            env.tracked = False
            return state.mask
        env.tracked = True
        if env.points is None:
            return np.zeros((1, self.size, self.size), np.uint8)
        # Points out of view stay: the object is still on the table, and in view again when the camera turns back.
        boxes = project_to_box(env.points, np.asarray(pose, np.float64), self.size)
        if len(boxes) < env.in_view:
            self._count_lost("left_frame")
        env.in_view = len(boxes)
        return boxes_to_mask(boxes, (self.size, self.size))

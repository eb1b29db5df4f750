"""Ground-truth masks as a late, imprecise detector would give them, without running one.

``env.gt_mask_delay_steps = K`` (K > 0): the mask a policy sees through the detector service
with ``actors.mask_tracking = "pose"``, reproduced in the env. A box is "sent" with its
frame's camera pose; K steps later it "arrives" and is shown from then on, lifted onto the
table plane from the pose it was seen from and projected from each step's pose
(``actors/sim/table_plane.py``, the geometry ``actors/masks/pose.py`` uses), until the next one
arrives; the next is sent the step one arrives, as ``actors.mask_sync = "latest"`` sends. An episode's first step sees its own
frame's box, as ``actors.first_frame = "wait"`` gives it. So the mask shown is 1 to 2K steps
old (mean about 1.5K), and the env's ``info["mask_age"]`` says how old.
``env.gt_mask_late_tracking = "off"`` holds each box where it was in its own frame's pixels
instead, as ``actors.mask_tracking = "off"`` shows a detector's: the same schedule and ages,
with the carry (and the plane's shape of it) left out.

``env.gt_box_jitter_frac = f`` (f > 0): every step, each edge of the box shown moves by
normal noise of f times the box's side (a detector's imprecision, drawn anew each step from
the episode's seed).

Why both: through a 120 ms detector with pose tracking (mean mask age 23 steps) the policy
learned to grasp in fewer env steps than with exact masks in the actors (results/README.md
section 16). These say which part of that mask does it, and let a ground-truth run train on
the mask its deployment's detector will give.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from actors.sim.table_plane import lift_to_table, project_to_box


@dataclass
class LateGoalBox:
    """One env's late GT box: the one shown (lifted onto the table plane, or held in its frame's pixels) and
    the one in flight."""

    delay: int
    size: int  # the policy image's side: boxes here are in its pixels
    carried: bool = True  # False: the box is held in its own frame's pixels (no pose carry)
    points: np.ndarray | None = None  # (1, 4, 3) the box shown, on the table plane; None: no box
    held: np.ndarray | None = None  # the box shown as it was seen, when not carried
    anchor_step: int = 0  # the step whose frame the box shown was seen in
    sent: tuple[int, np.ndarray | None, np.ndarray] | None = None  # (step, box, pose) in flight

    def _lift(self, box: np.ndarray | None, pose: np.ndarray) -> np.ndarray | None:
        if box is None:
            return None
        return lift_to_table(np.asarray(box, np.float64).reshape(1, 4), pose, self.size)

    def shown(self, step: int, box: np.ndarray | None, pose: np.ndarray) -> np.ndarray | None:
        """The box to show at ``step`` (this frame's true box is ``box``, None when unseen; the
        camera is at ``pose``) -> [x0, y0, x1, y1] in policy-image pixels, or None (an empty mask)."""
        if step == 0:
            self._show(box, pose, 0)
            self.sent = None
            return box
        if self.sent is None:
            self.sent = (step, box, pose)
        elif step - self.sent[0] >= self.delay:
            sent_step, sent_box, sent_pose = self.sent
            self._show(sent_box, sent_pose, sent_step)
            self.sent = (step, box, pose)
        if not self.carried:
            return self.held
        if self.points is None:
            return None
        boxes = project_to_box(self.points, pose, self.size)
        return boxes[0] if len(boxes) else None

    def _show(self, box: np.ndarray | None, pose: np.ndarray, seen_at: int) -> None:
        self.anchor_step = seen_at
        if self.carried:
            self.points = self._lift(box, pose)
        else:
            self.held = None if box is None else np.asarray(box, np.float32)

    def age(self, step: int) -> int:
        return step - self.anchor_step


def jittered(box: np.ndarray | None, frac: float, rng: np.random.Generator) -> np.ndarray | None:
    """``box`` ([x0, y0, x1, y1]) with each edge moved by N(0, frac x its side); edges that cross are swapped."""
    if box is None or frac <= 0:
        return box
    x0, y0, x1, y1 = (float(v) for v in box)
    w, h = x1 - x0, y1 - y0
    dx0, dy0, dx1, dy1 = rng.normal(0.0, frac, 4)
    x0, x1 = sorted((x0 + dx0 * w, x1 + dx1 * w))
    y0, y1 = sorted((y0 + dy0 * h, y1 + dy1 * h))
    return np.array([x0, y0, x1, y1], np.float32)

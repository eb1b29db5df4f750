"""Fused detector masks: one estimate per episode of where the goal lies, built from every reply.

A grounded detector is wrong as well as slow: it misses the goal (often when the goal is
cut off by the frame's edge), boxes the gripper's own fingers, and boxes a distractor
under the goal's prompt. Pose tracking (:mod:`actors.masks.pose`) carries the last
reply forward, right or wrong, and a miss empties it. Here every reply is evidence about
one static fact, where the goal object lies on the table, and the mask drawn each step is
the best-supported answer projected into the current frame.

The rule, per env and episode (the objects are re-placed every episode):

1. **Lift.** A reply's box is lifted onto the table plane from the camera pose its frame
   was taken at (:func:`actors.sim.table_plane.lift_to_table`): four world points.
2. **Associate.** Every place seen so far is a *hypothesis* (its lifted corners, a score,
   its hits). The reply goes to the nearest hypothesis whose centre lies within
   :data:`GATE_M` of the reply's (the training objects stand :data:`~actors.sim.objects.SLOT_SPACING`
   = 15 cm apart, so two objects never share a gate); else it starts a new one. Every
   reply first decays every score by :data:`DECAY`, so old evidence weighs less.
3. **Weigh.** A full view adds 1 to its hypothesis's score and moves its corners towards
   the reply's by :data:`NEW_WEIGHT`. A box cut off by the frame's edge is a partial view: it adds
   :data:`EDGE_SUPPORT` and leaves the corners alone (its centre is biased inwards).
4. **Choose.** The mask shows one hypothesis. The first one seen is shown at once
   (nothing better is known). Once the shown one is *confirmed* (a score of
   :data:`CONFIRM_SCORE`: two agreeing replies in a row, not two with a doubt between), another replaces it only when it is confirmed too and
   has a higher score; an unconfirmed one gives way to any with a higher score. So one box on a distractor is held
   as a candidate and never drawn while the goal keeps being seen, and an object that
   really moved is followed once two replies in a row agree.
5. **Keep, or doubt.** A reply without a box (a miss, an edge cut-off dropped by the
   detector, a finger box removed by ``detector.max_box_area_frac``) keeps the estimate,
   where pose tracking would draw an empty mask until the next reply. Only a hypothesis
   that frame showed whole (inside the frame, clear of its edges) is doubted: its score is
   multiplied by :data:`MISS_DECAY`, since a detector seldom misses a goal in full view
   but does box a distractor while the goal is out of view. A hypothesis whose score
   falls below :data:`SHOW_MIN` is not drawn (an empty mask) until replies support it
   again. So a confirmed estimate survives a miss, and a lone box on a distractor (the
   goal out of view) is dropped at the next empty reply.

Why not a tracking-by-detection library (SORT, ByteTrack in ``supervision``, ``norfair``):
they associate boxes in image space frame to frame, with a motion model for objects that
move in the picture. Here the picture moves because the camera does, by a pose the arm
knows exactly, and the objects stand still: in world coordinates association is a
distance check and the motion model is "none", a dozen lines that a Kalman filter in
pixel space would only approximate.

``mask_age`` keeps its meaning (steps since the frame the newest reply was made on);
``tracked`` marks the steps whose mask was drawn from the estimate. Figures:
``mask_fusion_switches`` (the shown hypothesis changed), ``mask_fusion_held`` (replies
held as a candidate against the shown estimate), ``mask_fusion_kept_on_miss`` and
``mask_fusion_dropped_on_miss`` (replies without a box that left the estimate drawn, or
doubted it below :data:`SHOW_MIN`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from actors.masks.carried import CarriedMasks
from actors.masks.pose import MaskReprojection
from actors.sim.camera import project_points
from actors.sim.robot import CAMERA_FOVY
from actors.sim.table_plane import lift_to_table, project_to_box
from protocol.masks import boxes_to_mask, scale_boxes
from protocol.metric_names import Actor as A

GATE_M = 0.06  # a reply's centre this near a hypothesis's (on the table plane) belongs to it; objects stand 0.15 m apart
DECAY = 0.8  # every reply multiplies every score by this: old evidence weighs less
CONFIRM_SCORE = 1.5  # a hypothesis is confirmed at this score: two agreeing replies in a row (1 x 0.8 + 1)
EDGE_SUPPORT = 0.5  # what a box cut off by the frame's edge adds to its hypothesis's score
NEW_WEIGHT = 1.0  # a full view's corners replace this share of its hypothesis's (the newest view is the nearest)
MISS_DECAY = 0.5  # an empty reply multiplies the score of each hypothesis that frame showed whole by this
SHOW_MIN = 0.5  # a hypothesis is drawn only with at least this score
MIN_SCORE = 0.05  # a hypothesis decayed below this is forgotten
MAX_HYPOTHESES = 4
EDGE_PX = 1.0  # a box within this (policy-image pixels) of the border is cut off by it


@dataclass(eq=False)  # compared by identity: which hypothesis is shown
class Hypothesis:
    """One place on the table that replies have pointed at."""

    points: np.ndarray  # (4, 3) the lifted corners of its box
    score: float
    hits: int = 1

    @property
    def centre(self) -> np.ndarray:
        return self.points[:, :2].mean(axis=0)


@dataclass
class EnvFusion:
    poses: dict[int, np.ndarray] = field(default_factory=dict)  # step -> camera pose, from the request in flight on
    hypotheses: list[Hypothesis] = field(default_factory=list)
    shown: Hypothesis | None = None
    seen: tuple[int, int] = (0, 0)  # (replies, mask_step) of the reply last taken in
    tracked: bool = False


def touches_edge(box: np.ndarray, size: int) -> bool:
    x0, y0, x1, y1 = (float(v) for v in box)
    return x0 <= EDGE_PX or y0 <= EDGE_PX or x1 >= size - EDGE_PX or y1 >= size - EDGE_PX


class GoalEstimate:
    """The hypotheses of one episode and the rule that picks the one shown (pure: no frames, no poses)."""

    def __init__(self, env: EnvFusion) -> None:
        self.env = env

    def observe(self, points: np.ndarray, partial: bool) -> str:
        """Take in one reply's lifted corners. -> 'new', 'support', 'held' or 'switched'."""
        env = self.env
        for h in env.hypotheses:
            h.score *= DECAY
        centre = points[:, :2].mean(axis=0)
        distances = [float(np.linalg.norm(h.centre - centre)) for h in env.hypotheses]
        support = EDGE_SUPPORT if partial else 1.0
        if distances and min(distances) <= GATE_M:
            match = env.hypotheses[int(np.argmin(distances))]
            match.score += support
            match.hits += 1
            match.points = (1.0 - NEW_WEIGHT) * match.points + NEW_WEIGHT * points
            outcome = "support"
        else:
            match = Hypothesis(points=np.asarray(points, np.float64), score=support)
            env.hypotheses.append(match)
            outcome = "new"
        self._forget()
        before = env.shown
        self._choose()
        if env.shown is not before and before is not None:
            return "switched"
        return "held" if match is not env.shown else outcome

    def doubt(self, in_full_view: Any) -> None:
        """An empty reply: doubt each hypothesis ``in_full_view(points)`` says its frame showed whole."""
        for h in self.env.hypotheses:
            h.score *= DECAY * (MISS_DECAY if in_full_view(h.points) else 1.0)
        self._forget()
        self._choose()

    def _forget(self) -> None:
        env = self.env
        env.hypotheses = sorted((h for h in env.hypotheses if h.score >= MIN_SCORE),
                                key=lambda h: -h.score)[:MAX_HYPOTHESES]

    def _choose(self) -> None:
        env = self.env
        if env.shown is not None and (env.shown not in env.hypotheses or env.shown.score < SHOW_MIN):
            env.shown = None
        if env.shown is None:  # nothing drawn: the best-supported place, confirmed or not
            env.shown = next((h for h in env.hypotheses if h.score >= SHOW_MIN), None)
            return
        best = env.hypotheses[0]
        # Against a confirmed estimate a new place must be confirmed too; two unconfirmed ones weigh as they are.
        confirmed = best.score >= CONFIRM_SCORE or env.shown.score < CONFIRM_SCORE
        if best is not env.shown and confirmed and best.score > env.shown.score:
            env.shown = best


def whole_in_frame(points: np.ndarray, pose: np.ndarray, size: int) -> bool:
    """Would the frame seen from ``pose`` show these (4, 3) world points whole, clear of its edges?"""
    uv, depth = project_points(points.reshape(-1, 3), pose[:3], pose[3:12].reshape(3, 3), CAMERA_FOVY, size)
    return bool((depth > 0.01).all() and (uv > EDGE_PX).all() and (uv < size - EDGE_PX).all())


class MaskFusion(MaskReprojection):
    """Per env: keep the camera poses of frames in flight, fuse each reply, project the estimate every step."""

    def __init__(self, image_size: int, n_envs: int) -> None:
        CarriedMasks.__init__(self, image_size, [EnvFusion() for _ in range(n_envs)])
        self.outcomes = {"switched": 0, "held": 0, "kept_on_miss": 0, "dropped_on_miss": 0}

    def _take_reply(self, env: EnvFusion, state: Any) -> None:
        boxes = np.asarray(state.boxes, np.float32).reshape(-1, 4)
        frame_size = (int(state.frame_size[0]), int(state.frame_size[1]))
        seen_from = env.poses.get(state.mask_step)
        if seen_from is None:
            return  # its frame's pose is gone (an old reply): nothing to lift it with or check it against
        if not len(boxes) or min(frame_size) <= 0:
            shown = env.shown
            GoalEstimate(env).doubt(lambda points: whole_in_frame(points, seen_from, self.size))
            if shown is not None:
                self.outcomes["kept_on_miss" if env.shown is shown else "dropped_on_miss"] += 1
            return
        scaled = np.asarray(scale_boxes(boxes, frame_size, (self.size, self.size)), np.float64).reshape(-1, 4)
        estimate = GoalEstimate(env)
        for box in scaled:
            points = lift_to_table(box[None], seen_from, self.size)
            if points is None:
                self._count_lost("above_horizon")
                continue
            outcome = estimate.observe(points[0], partial=touches_edge(box, self.size))
            if outcome in self.outcomes:
                self.outcomes[outcome] += 1

    def _mask(self, env: EnvFusion, state: Any, step: int, frame: np.ndarray,
              pose: np.ndarray | None) -> np.ndarray:
        if pose is None:
            raise ValueError("mask_tracking = 'fused' needs the camera pose of every step (info['camera_pose'])")
        self._remember(env, step, frame, pose)
        if (state.replies, state.mask_step) != env.seen:  # a new reply (or a refusal, which holds no box)
            env.seen = (state.replies, state.mask_step)
            self._take_reply(env, state)
        oldest = min(step, state.pending.step) if state.pending is not None else step
        env.poses = {s: p for s, p in env.poses.items() if s >= oldest}
        if env.shown is None:
            env.tracked = False
            return state.mask
        env.tracked = True
        boxes = project_to_box(env.shown.points[None], np.asarray(pose, np.float64), self.size)
        return boxes_to_mask(boxes, (self.size, self.size))

    def figures(self) -> dict[str, float]:
        return {**super().figures(), **{A.mask_fusion(k): float(v) for k, v in self.outcomes.items()}}

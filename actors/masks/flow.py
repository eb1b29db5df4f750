"""A mask that keeps up: carry the last detected box forward between detector replies.

The detector answers for the frame that was sent, ``age`` steps ago; by then the wrist
camera has moved. :class:`BoxTracker` moves that box onto each new camera frame with
pyramidal Lucas-Kanade optical flow (OpenCV): corners inside the box
(``cv2.goodFeaturesToTrack``) are followed to the new frame
(``cv2.calcOpticalFlowPyrLK``, kept only when the backward flow returns them to where
they started), and the box moves by their median displacement and scales by the median
change of their pairwise distances (the object grows as the gripper closes in).

:class:`MaskTracking` holds one tracker per env. Each detector reply re-anchors it: the
reply's box belongs to the frame sent with the request, ``age`` steps ago, so every frame
since the one in flight is kept (grayscale, a few KB at 48 px) and the box is followed
through each of them in turn to the current frame (small steps, which optical flow
follows far better than one jump); from then on it is tracked frame to frame. Tracking
works on the policy's camera image, which every step renders anyway: no extra render.

A lost track (too few corners or flow points, the box collapsing or leaving the frame)
gives an empty mask until the next reply, is counted, and never raises. ``mask_age``
keeps its meaning: steps since the frame the detector saw; ``tracked`` says the mask
shown was carried forward from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from actors.masks.carried import CarriedMasks
from protocol.masks import boxes_to_mask, scale_boxes

# Flow on a 48x48 image sees a 4-pixel object as one or two corners: tracking runs on
# the frame enlarged to at least this side (linear interpolation), where corner
# detection and LK's window find enough structure. Images this large or larger are used as they are.
WORK_SIDE = 96
MIN_POINTS = 3  # fewer than this cannot give a robust median motion (or any scale)
MAX_FB_ERROR_PX = 1.0  # forward-backward error (working pixels) beyond which a point is dropped
MIN_SIDE_PX = 1.0  # a box narrower than this (policy-image pixels) has collapsed
MAX_HOPS = 4  # a reply is followed to now through at most this many of the frames between (cost per reply)
SCALE_LIMITS = (0.5, 2.0)  # per update: a larger jump in size is a flow failure, not motion


def _gray(rgb_chw: np.ndarray, factor: int) -> np.ndarray:
    import cv2

    gray = cv2.cvtColor(np.ascontiguousarray(np.asarray(rgb_chw, np.uint8).transpose(1, 2, 0)), cv2.COLOR_RGB2GRAY)
    if factor > 1:
        gray = cv2.resize(gray, None, fx=factor, fy=factor, interpolation=cv2.INTER_LINEAR)
    return gray


def track_box(before: np.ndarray, after: np.ndarray, box: np.ndarray) -> tuple[np.ndarray | None, str]:
    """Move ``box`` ([x0, y0, x1, y1], pixels of ``before``) onto ``after`` (both grayscale).

    -> (the new box, '') or (None, why it was lost: 'collapsed', 'no_corners',
    'flow_failed', 'left_frame').
    """
    import cv2

    h, w = before.shape
    x0, y0, x1, y1 = (float(v) for v in box)
    c0, r0 = max(0, int(math.floor(x0))), max(0, int(math.floor(y0)))
    c1, r1 = min(w, int(math.ceil(x1))), min(h, int(math.ceil(y1)))
    if c1 - c0 < 2 or r1 - r0 < 2:
        return None, "collapsed"
    # Corners of the box's crop only: the corner response of the whole frame would cost several times more.
    corners = cv2.goodFeaturesToTrack(np.ascontiguousarray(before[r0:r1, c0:c1]), maxCorners=20,
                                      qualityLevel=0.01, minDistance=2, blockSize=3)
    if corners is None or len(corners) < MIN_POINTS:
        return None, "no_corners"
    corners = (corners + np.array([c0, r0], np.float32)).astype(np.float32)
    side = 9  # LK window (the pyramid, 3 levels, reaches 8x as far)

    def flow(a: np.ndarray, b: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
        moved, found, _ = cv2.calcOpticalFlowPyrLK(a, b, points, None, winSize=(side, side), maxLevel=3,
                                                   criteria=criteria)
        return np.asarray(moved, np.float32), np.asarray(found).ravel() == 1

    try:
        moved, found = flow(before, after, corners)
        back, found_back = flow(after, before, moved)
    except cv2.error:  # e.g. every point lost in a degenerate pyramid: a lost track, never a crash
        return None, "flow_failed"
    fb_error = np.linalg.norm((back - corners).reshape(-1, 2), axis=1)
    good = found & found_back & np.isfinite(fb_error) & (fb_error < MAX_FB_ERROR_PX)
    if good.sum() < MIN_POINTS:
        return None, "flow_failed"
    old, new = corners.reshape(-1, 2)[good], moved.reshape(-1, 2)[good]
    i, j = np.triu_indices(len(old), 1)
    old_d = np.linalg.norm(old[i] - old[j], axis=1)
    new_d = np.linalg.norm(new[i] - new[j], axis=1)
    usable = old_d > 2.0
    scale = float(np.clip(np.median(new_d[usable] / old_d[usable]), *SCALE_LIMITS)) if usable.any() else 1.0
    # Each point says where the centre went under "shift and scale about the centre": new =
    # centre' + scale * (old - centre). Their median is robust to the few that flowed wrong.
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2], np.float32)
    cx, cy = np.median(new - scale * (old - centre), axis=0)
    half_w, half_h = (x1 - x0) / 2 * scale, (y1 - y0) / 2 * scale
    out = np.array([cx - half_w, cy - half_h, cx + half_w, cy + half_h], np.float32)
    if out[2] <= 0 or out[3] <= 0 or out[0] >= w or out[1] >= h:
        return None, "left_frame"
    return np.clip(out, 0, [w, h, w, h]).astype(np.float32), ""


class BoxTracker:
    """The boxes of one env, carried from frame to frame (pixels of the working image)."""

    def __init__(self) -> None:
        self.boxes = np.zeros((0, 4), np.float32)
        self.gray: np.ndarray | None = None

    def anchor(self, gray: np.ndarray, boxes: np.ndarray) -> None:
        """Start from a detection: ``boxes`` seen in ``gray``."""
        self.boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
        self.gray = gray

    def clear(self) -> None:
        self.boxes = np.zeros((0, 4), np.float32)
        self.gray = None

    def follow(self, gray: np.ndarray, min_side: float = MIN_SIDE_PX) -> list[str]:
        """Move every box onto ``gray``; a lost box is dropped. -> why each lost box was lost."""
        if self.gray is None or not len(self.boxes):
            return []
        kept, lost = [], []
        for box in self.boxes:
            moved, why = track_box(self.gray, gray, box)
            if moved is not None and min(moved[2] - moved[0], moved[3] - moved[1]) < min_side:
                moved, why = None, "collapsed"  # e.g. clipped to a sliver at the frame's edge
            if moved is None:
                lost.append(why)
            else:
                kept.append(moved)
        self.boxes = np.asarray(kept, np.float32).reshape(-1, 4)
        self.gray = gray
        return lost


@dataclass
class EnvTracking:
    tracker: BoxTracker = field(default_factory=BoxTracker)
    # Working-resolution frames of this episode from the oldest one a reply may still be for
    # (the request in flight) to now: a reply's box is followed through each of them in turn,
    # small steps that optical flow follows far better than one jump over `age` steps.
    frames: dict[int, np.ndarray] = field(default_factory=dict)
    seen: tuple[int, int] = (0, 0)  # (replies, mask_step) of the detection last anchored on
    anchored_step: int = -1
    last_step: int = -1
    tracked: bool = False  # the mask shown now was carried forward from an older frame


class MaskTracking(CarriedMasks):
    """Per env: keep recent frames, re-anchor on each reply, give the tracked mask for a step."""

    def __init__(self, image_size: int, n_envs: int) -> None:
        import cv2

        cv2.setNumThreads(1)  # many actors share the cores; like torch in the actor, one thread each
        super().__init__(image_size, [EnvTracking() for _ in range(n_envs)])
        self.factor = max(1, math.ceil(WORK_SIDE / image_size))

    def _remember(self, env: EnvTracking, step: int, frame: np.ndarray, pose: np.ndarray | None) -> None:
        if step not in env.frames:
            env.frames[step] = _gray(frame, self.factor)

    def _follow(self, env: EnvTracking, gray: np.ndarray) -> None:
        for why in env.tracker.follow(gray, MIN_SIDE_PX * self.factor):
            self._count_lost(why)

    def _mask(self, env: EnvTracking, state: Any, step: int, frame: np.ndarray,
              pose: np.ndarray | None) -> np.ndarray:
        self._remember(env, step, frame, pose)
        # A new detection (or, with actors.on_mask_error = 'empty', a refusal that emptied the mask):
        # follow it from the frame it was made on.
        if (state.replies, state.mask_step) != env.seen:
            env.seen = (state.replies, state.mask_step)
            made_on = env.frames.get(state.mask_step)
            boxes = np.asarray(state.boxes, np.float32).reshape(-1, 4)
            frame_size = (int(state.frame_size[0]), int(state.frame_size[1]))
            env.tracker.clear()
            env.anchored_step = env.last_step = -1
            if len(boxes) and min(frame_size) > 0 and made_on is not None:  # else nothing to carry forward
                work = (self.size * self.factor, self.size * self.factor)
                env.tracker.anchor(made_on, scale_boxes(boxes, frame_size, work))
                env.anchored_step = env.last_step = state.mask_step
                later = sorted(s for s in env.frames if state.mask_step < s <= step)
                hops = max(1, math.ceil(len(later) / MAX_HOPS))  # evenly spaced, the current frame last
                for s in later[::-1][::hops][::-1]:
                    self._follow(env, env.frames[s])
                    env.last_step = s
        oldest = min(step, state.pending.step) if state.pending is not None else step
        env.frames = {s: f for s, f in env.frames.items() if s >= oldest}
        if env.anchored_step < 0 or step <= env.anchored_step:
            env.tracked = False
            return state.mask
        if step != env.last_step:  # a lost box stays lost (empty mask) until the next reply re-anchors
            self._follow(env, env.frames[step])
            env.last_step = step
        env.tracked = True
        return boxes_to_mask(env.tracker.boxes / self.factor, (self.size, self.size))

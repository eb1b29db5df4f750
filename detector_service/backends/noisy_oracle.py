"""``noisy_oracle``: ground truth degraded the way a grounded detector errs.

Per image, with the settings of :class:`protocol.config.DetectorConfig`:

1. **miss** - a visible goal is not detected with probability ``miss_prob``, or
   ``edge_miss_prob`` where larger when its box touches the frame's edge (a partial view:
   the paper saw G.DINO's boxes worsen with the object's completeness in the wrist view).
   The reply has no box and the mask is empty.
2. **fingers** - otherwise, with probability ``finger_box_prob``, the box lands on the
   gripper's own fingers: the lower 90% of the frame, where a wrist camera that sees its
   fingers has them (this env's camera does not see them; the follow-up work filters such
   boxes with ``max_box_area_frac``, which applies here too).
3. **confusion** - otherwise, with probability ``min(1, confusion_prob_per_distractor *
   visible distractors + similar_confusion_prob * similar ones)``, a visible distractor's
   box is returned under the goal's prompt (similar: box area within a factor 2 of the
   goal's, or any when the goal is out of view). More objects on the table make confusion
   more likely, as the paper observed with G.DINO (success fell from 0.82 to 0.67 going
   from one to three out-of-distribution objects). An out-of-view goal can be confused
   the same way (a detector rarely says "nothing").
4. **jitter** - each corner of the returned box moves by Gaussian noise with standard
   deviation ``jitter_frac`` times the box's width (x) or height (y), then is clipped to
   the frame.
5. **latency** - every call sleeps ``latency_ms + latency_per_image_ms * len(batch)``,
   which makes it a stand-in for a real model's cost (the benchmark runs it with no
   errors, 20 ms a call and 2 ms an image).

Modes 1 (edge), 2 and the similar-distractor term of 3 are off by default; the values
that make a ground-truth-trained policy follow the paper's Table 2 are a calibrated model
of G.DINO's failures on this task, not a measurement of G.DINO: see
``deploy/configs/gdino_errors.toml`` and docs/detectors.md.

Scores are drawn uniformly between ``box_threshold`` and 1. Each request draws its
errors from its own random stream, seeded by ``seed`` and the request's (actor, env,
request id): the same request gets the same errors whether it arrives alone or in a
batch, early or late, so an evaluation with synchronous masks is reproducible.
"""

from __future__ import annotations

import time

import numpy as np

from detector_service.backends import Detection, goal_box, select_boxes
from protocol.config import DetectorConfig
from protocol.messages import MaskRequest

FINGER_BOX = (0.0, 0.1, 1.0, 1.0)  # x0, y0, x1, y1 as fractions of the frame
EDGE_PX = 1.0  # a box within this of the frame's border is cut off by it


def touches_edge(box: np.ndarray, frame_hw: tuple[int, int]) -> bool:
    """Is the (clipped) box cut off by the frame: a partial view of its object?"""
    h, w = frame_hw
    x0, y0, x1, y1 = (float(v) for v in box)
    return x0 <= EDGE_PX or y0 <= EDGE_PX or x1 >= w - EDGE_PX or y1 >= h - EDGE_PX


def similar_size(box: np.ndarray, other: np.ndarray) -> bool:
    """Box areas within a factor 2 of each other: a detector's likelier confusion."""
    def area(b: np.ndarray) -> float:
        return max(float(b[2] - b[0]), 0.0) * max(float(b[3] - b[1]), 0.0)

    small, large = sorted((area(box), area(other)))
    return large > 0 and small * 2 >= large


class NoisyOracleBackend:
    name = "noisy_oracle"

    def __init__(self, config: DetectorConfig):
        self.config = config

    def detect(self, batch: list[MaskRequest]) -> list[Detection]:
        started = time.perf_counter()
        detections = [self._one(request) for request in batch]
        cost_s = (self.config.latency_ms + self.config.latency_per_image_ms * len(batch)) / 1000.0
        remaining = cost_s - (time.perf_counter() - started)
        if remaining > 0:
            time.sleep(remaining)
        return detections

    def _one(self, request: MaskRequest) -> Detection:
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, request.actor_id, request.env_id, request.request_id])
        goal = goal_box(request)
        distractors = [
            np.asarray(box, np.float32)
            for box, label in zip(request.gt_boxes, request.gt_labels)
            if label != request.prompt
        ]
        frame_hw = request.frame.shape[:2]
        miss = cfg.miss_prob
        if goal is not None and touches_edge(goal, frame_hw):
            miss = max(miss, cfg.edge_miss_prob)
        if goal is not None and rng.random() < miss:
            return Detection()
        # Drawn only when asked for, so the default model's random streams stay as they were.
        if cfg.finger_box_prob > 0 and rng.random() < cfg.finger_box_prob:
            fingers = (np.array(FINGER_BOX) * np.tile(frame_hw[::-1], 2)).astype(np.float32)
            score = self._score(rng)
            # A real backend's filter (select_boxes) sees this box as it would see G.DINO's.
            chosen = select_boxes(fingers, np.array([score]), frame_hw, cfg)
            return Detection(boxes=fingers.reshape(1, 4), scores=np.array([score], np.float32),
                             labels=[request.prompt], chosen=chosen)
        box = goal
        similar = [d for d in distractors if goal is None or similar_size(d, goal)]
        confusion = cfg.confusion_prob_per_distractor * len(distractors) + cfg.similar_confusion_prob * len(similar)
        if distractors and rng.random() < min(1.0, confusion):
            box = distractors[int(rng.integers(len(distractors)))]
        if box is None:
            return Detection()
        box = self._jitter(box, frame_hw, rng)
        return Detection(boxes=box.reshape(1, 4), scores=np.array([self._score(rng)], np.float32),
                         labels=[request.prompt], chosen=[0])

    def _score(self, rng: np.random.Generator) -> float:
        return float(rng.uniform(min(self.config.box_threshold, 1.0), 1.0))

    def _jitter(self, box: np.ndarray, frame_hw: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
        if self.config.jitter_frac <= 0:
            return box.astype(np.float32)
        w, h = box[2] - box[0], box[3] - box[1]
        noise = rng.normal(0.0, self.config.jitter_frac, 4) * np.array([w, h, w, h])
        out = box + noise
        out[[0, 2]] = np.clip(np.sort(out[[0, 2]]), 0, frame_hw[1])
        out[[1, 3]] = np.clip(np.sort(out[[1, 3]]), 0, frame_hw[0])
        return out.astype(np.float32)

    def close(self) -> None:
        pass


def build_noisy_oracle(config: DetectorConfig) -> NoisyOracleBackend:
    return NoisyOracleBackend(config)

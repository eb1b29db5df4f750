"""``noisy_oracle``: ground truth degraded the way a grounded detector errs.

Per image, with the settings of :class:`protocol.config.DetectorConfig`:

1. **miss** - a visible goal is not detected with probability ``miss_prob``: the
   reply has no box and the mask is empty.
2. **confusion** - otherwise, with probability
   ``min(1, confusion_prob_per_distractor * visible distractors)`` a uniformly drawn
   visible distractor's box is returned under the goal's prompt. More objects on the
   table make confusion more likely, as the paper observed with G.DINO (success fell
   from 0.82 to 0.67 going from one to three out-of-distribution objects). An out-of-view
   goal can be confused the same way (a detector rarely says "nothing").
3. **jitter** - each corner of the returned box moves by Gaussian noise with standard
   deviation ``jitter_frac`` times the box's width (x) or height (y), then is clipped to
   the frame.
4. **latency** - every call sleeps ``latency_ms + latency_per_image_ms * len(batch)``,
   which makes it a stand-in for a real model's cost (the benchmark runs it with no
   errors, 20 ms a call and 2 ms an image).

Scores are drawn uniformly between ``box_threshold`` and 1. Each request draws its
errors from its own random stream, seeded by ``seed`` and the request's (actor, env,
request id): the same request gets the same errors whether it arrives alone or in a
batch, early or late, so an evaluation with synchronous masks is reproducible.
"""

from __future__ import annotations

import time

import numpy as np

from detector_service.backends import Detection, goal_box, register_backend
from protocol.config import DetectorConfig
from protocol.messages import MaskRequest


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
        if goal is not None and rng.random() < cfg.miss_prob:
            return Detection()
        box = goal
        if distractors and rng.random() < min(1.0, cfg.confusion_prob_per_distractor * len(distractors)):
            box = distractors[int(rng.integers(len(distractors)))]
        if box is None:
            return Detection()
        box = self._jitter(box, request.frame.shape[:2], rng)
        score = float(rng.uniform(min(cfg.box_threshold, 1.0), 1.0))
        return Detection(
            boxes=box.reshape(1, 4), scores=np.array([score], np.float32), labels=[request.prompt], chosen=[0]
        )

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


@register_backend("noisy_oracle")
def build_noisy_oracle(config: DetectorConfig) -> NoisyOracleBackend:
    return NoisyOracleBackend(config)

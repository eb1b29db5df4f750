"""``oracle``: the simulator's ground-truth box of the goal, through the detector's path.

The request carries the visible objects' true boxes and prompts (``gt_boxes``,
``gt_labels``); the oracle answers with the one whose prompt is the request's prompt,
score 1. An occluded or out-of-view goal has no box, so the mask is empty - exactly
what a perfect detector would give. This is the paper's GT-mask condition served
through the same queue, batching and wire as a real detector.
"""

from __future__ import annotations

import numpy as np

from detector_service.backends import Detection, goal_box
from protocol.config import DetectorConfig
from protocol.messages import MaskRequest


class OracleBackend:
    name = "oracle"

    def detect(self, batch: list[MaskRequest]) -> list[Detection]:
        return [oracle_detection(request) for request in batch]

    def close(self) -> None:
        pass


def oracle_detection(request: MaskRequest) -> Detection:
    box = goal_box(request)
    if box is None:
        return Detection()
    return Detection(
        boxes=box.reshape(1, 4), scores=np.ones(1, np.float32), labels=[request.prompt], chosen=[0]
    )


def build_oracle(config: DetectorConfig) -> OracleBackend:
    return OracleBackend()

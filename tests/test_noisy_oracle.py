"""The noisy oracle's G.DINO-like failure modes: partial views, finger boxes, similar distractors."""

from __future__ import annotations

import numpy as np

from detector_service.backends.noisy_oracle import FINGER_BOX, NoisyOracleBackend
from protocol.config import DetectorConfig
from protocol.messages import MaskRequest

EXACT = dict(miss_prob=0.0, confusion_prob_per_distractor=0.0, jitter_frac=0.0)
FRAME = np.full((200, 200, 3), 90, np.uint8)


def ask(backend: NoisyOracleBackend, goal, others=(), request_id: int = 0):
    boxes = np.array([goal, *others], np.float32).reshape(-1, 4)
    labels = ["apple"] + [f"object {i}" for i in range(len(others))]
    request = MaskRequest(run_id="t", actor_id=0, env_id=0, request_id=request_id, prompt="apple", frame=FRAME,
                          gt_boxes=boxes, gt_labels=labels, n_objects=len(boxes))
    return backend.detect([request])[0]


def chosen(detection) -> list[np.ndarray]:
    return [detection.boxes[i] for i in detection.chosen]


def test_a_goal_cut_off_by_the_frame_is_missed_where_a_whole_one_is_found():
    backend = NoisyOracleBackend(DetectorConfig(**EXACT, edge_miss_prob=1.0))
    inside, at_edge = [40, 50, 120, 150], [0, 50, 60, 150]
    assert [b.tolist() for b in chosen(ask(backend, inside))] == [inside]
    assert chosen(ask(backend, at_edge)) == []
    # without the partial-view mode, the cut-off goal is found as before
    assert len(chosen(ask(NoisyOracleBackend(DetectorConfig(**EXACT)), at_edge))) == 1


def test_finger_boxes_cover_the_lower_frame_and_the_area_filter_drops_them():
    unfiltered = NoisyOracleBackend(DetectorConfig(**EXACT, finger_box_prob=1.0, max_box_area_frac=1.0))
    boxes = chosen(ask(unfiltered, [40, 50, 120, 150]))
    np.testing.assert_allclose(boxes[0], np.array(FINGER_BOX) * 200)
    filtered = NoisyOracleBackend(DetectorConfig(**EXACT, finger_box_prob=1.0, max_box_area_frac=0.8))
    assert chosen(ask(filtered, [40, 50, 120, 150])) == []


def test_similar_distractors_are_confused_more_than_dissimilar_ones():
    backend = NoisyOracleBackend(DetectorConfig(**EXACT, similar_confusion_prob=1.0))
    goal, similar, huge = [40, 50, 80, 90], [120, 20, 165, 60], [0, 100, 200, 200]
    assert [b.tolist() for b in chosen(ask(backend, goal, [similar]))] == [similar]
    assert [b.tolist() for b in chosen(ask(backend, goal, [huge]))] == [goal]
    # more similar distractors, more confusion, at a per-distractor chance of 0.3
    backend = NoisyOracleBackend(DetectorConfig(**EXACT, similar_confusion_prob=0.3))
    others = [[120 + 10 * k, 20, 160 + 10 * k, 60] for k in range(2)]

    def confused_fraction(distractors) -> float:
        replies = [chosen(ask(backend, goal, distractors, request_id=i))[0] for i in range(400)]
        return float(np.mean([b.tolist() != goal for b in replies]))

    one, two = confused_fraction(others[:1]), confused_fraction(others)
    assert 0.2 < one < 0.4 and 0.5 < two < 0.7, (one, two)

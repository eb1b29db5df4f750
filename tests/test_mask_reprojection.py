"""Moving a stale box with the camera's pose (actors.mask_tracking = 'pose'), in the real env."""

from __future__ import annotations

import numpy as np
import pytest

from actors.masks.exchange import EnvMasks
from actors.masks.pose import MaskReprojection
from protocol.masks import boxes_to_mask, scale_boxes

SIZE = 48


def iou(a: np.ndarray | None, b: np.ndarray) -> float:
    if a is None:
        return 0.0
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - w * h
    return float(w * h / union) if union > 0 else 0.0


def shown_box(mask: np.ndarray) -> np.ndarray | None:
    rows, cols = np.nonzero(mask[0])
    return np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1], np.float32) if len(rows) else None


def detected(state: EnvMasks, box: np.ndarray, step: int) -> None:
    """What the mask exchange records when the reply for the frame of ``step`` brings ``box``."""
    state.boxes, state.frame_size, state.mask_step = box.reshape(-1, 4), (SIZE, SIZE), step
    state.mask = boxes_to_mask(state.boxes, (SIZE, SIZE))
    state.replies += 1


def goal_box(env, info: dict) -> np.ndarray | None:
    if info["goal_box"] is None:
        return None
    detector = (env.unwrapped.cfg.detector_size,) * 2
    return np.asarray(scale_boxes(np.asarray(info["goal_box"]).reshape(1, 4), detector, (SIZE, SIZE)))[0]


def test_a_stale_box_moved_by_the_camera_pose_matches_the_object_where_the_stale_box_does_not():
    from actors.sim.env import ReachGraspEnv

    env = ReachGraspEnv(image_size=SIZE, n_objects=1, objects="train", control="ee_delta", max_steps=100)
    env.action_space.seed(0)
    stale_age, moved, stale = 12, [], []
    for episode in range(3):
        obs, info = env.reset(seed=episode)
        state, reprojection = EnvMasks(SIZE), MaskReprojection(SIZE, 1)
        history = []
        for step in range(60):
            history.append((goal_box(env, info), info["camera_pose"]))
            if step % stale_age == 0 and history[step][0] is not None:  # a reply for this frame
                reprojection.sent(0, step, obs["rgb"], info["camera_pose"])
                detected(state, history[step][0], step)
            truth = history[step][0]
            mask = reprojection.mask(0, state, step, obs["rgb"], info["camera_pose"])
            if truth is not None and step > state.mask_step:
                moved.append(iou(shown_box(mask), truth))
                stale.append(iou(history[state.mask_step][0], truth))
            obs, _, terminated, truncated, info = env.step(env.action_space.sample())  # jerky, as early training
            if terminated or truncated:
                break
    assert len(moved) > 60
    assert np.mean(moved) > 0.75, f"reprojected boxes match the object poorly: mean IoU {np.mean(moved):.2f}"
    assert np.mean(moved) > np.mean(stale) + 0.2, (np.mean(moved), np.mean(stale))
    figures = reprojection.figures()
    assert figures["mask_tracked_steps"] > 0 and figures["mask_track_cpu_ms"] < 1.0


def looking(pitch_down: float, x: float = 0.55) -> np.ndarray:
    """A camera 0.4 m above the table at ``x``, tilted from straight down by ``pitch_down`` radians."""
    from actors.sim.robot import TABLE_Z

    c, s = np.cos(pitch_down), np.sin(pitch_down)
    rotation = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # camera axes as columns
    return np.concatenate([[x, 0.0, TABLE_Z + 0.4], rotation.ravel()])


def test_a_box_that_leaves_the_view_is_an_empty_counted_mask_and_comes_back_with_the_camera():
    state, reprojection = EnvMasks(SIZE), MaskReprojection(SIZE, 1)
    frame = np.zeros((3, SIZE, SIZE), np.uint8)
    reprojection.sent(0, 0, frame, looking(0.0))
    detected(state, np.array([20, 20, 28, 28], np.float32), 0)
    centred = shown_box(reprojection.mask(0, state, 1, frame, looking(0.0)))
    np.testing.assert_allclose(centred, [20, 20, 28, 28], atol=1.0)  # the camera did not move
    shifted = shown_box(reprojection.mask(0, state, 2, frame, looking(0.0, x=0.58)))
    assert shifted is not None and abs(shifted[0] - centred[0]) >= 2  # it moved: the box moves across the image
    assert not reprojection.mask(0, state, 3, frame, looking(0.9)).any()  # turned away: empty
    assert not reprojection.mask(0, state, 4, frame, looking(0.9)).any()
    assert reprojection.figures()["mask_track_lost"] == 1  # counted once, when it left
    back = shown_box(reprojection.mask(0, state, 5, frame, looking(0.0)))
    np.testing.assert_allclose(back, [20, 20, 28, 28], atol=1.0)


def test_without_the_camera_pose_it_says_what_it_needs():
    state, reprojection = EnvMasks(SIZE), MaskReprojection(SIZE, 1)
    frame = np.zeros((3, SIZE, SIZE), np.uint8)
    detected(state, np.array([20, 20, 28, 28], np.float32), 0)
    with pytest.raises(ValueError, match="camera_pose"):
        reprojection.mask(0, state, 1, frame, None)

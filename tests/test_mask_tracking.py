"""Box tracking between detector replies (actors.mask_tracking) on synthetic frames."""

from __future__ import annotations

import numpy as np
import pytest

from actors.masks.exchange import EnvMasks
from actors.masks.flow import MaskTracking
from protocol.masks import boxes_to_mask


def textured(side: int, seed: int) -> np.ndarray:
    """A blotchy RGB texture (smooth enough for optical flow, with corners everywhere)."""
    import cv2

    noise = np.random.default_rng(seed).integers(0, 256, (side // 3 + 1, side // 3 + 1, 3), dtype=np.uint8)
    return cv2.resize(noise, (side, side), interpolation=cv2.INTER_CUBIC)


class Scene:
    """A textured object on a textured table, seen through a window that moves (the wrist camera)."""

    def __init__(self, size: int, object_side: int) -> None:
        self.size, self.object_side = size, object_side
        self.canvas = (textured(4 * size, 1) // 2 + 60).astype(np.uint8)  # dimmer table
        self.at = np.array([2 * size, 2 * size])  # the object's top-left corner on the canvas
        self.canvas[self.at[1]:self.at[1] + object_side, self.at[0]:self.at[0] + object_side] = textured(object_side, 2)

    def frame(self, view: np.ndarray) -> np.ndarray:
        """3xHxW RGB seen with the window's top-left corner at canvas point ``view`` (x, y)."""
        x, y = int(view[0]), int(view[1])
        return self.canvas[y:y + self.size, x:x + self.size].transpose(2, 0, 1).copy()

    def box(self, view: np.ndarray) -> np.ndarray:
        x0, y0 = self.at - view
        return np.array([x0, y0, x0 + self.object_side, y0 + self.object_side], np.float32)


def detected(state: EnvMasks, box: np.ndarray, step: int, size: int) -> None:
    """What the mask exchange records when a reply for the frame of ``step`` arrives with ``box``."""
    state.boxes, state.frame_size, state.mask_step = box.reshape(-1, 4), (size, size), step
    state.mask = boxes_to_mask(state.boxes, (size, size))
    state.replies += 1


def shown_box(mask: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(mask[0])
    return np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1], np.float32)


@pytest.mark.parametrize("size, object_side, speed", [(48, 10, 1), (224, 40, 4)])
def test_a_box_that_moves_with_the_image_is_followed(size, object_side, speed):
    scene = Scene(size, object_side)
    view = scene.at - np.array([size // 3, size // 3])
    state, tracking = EnvMasks(size), MaskTracking(size, 1)
    tracking.sent(0, 0, scene.frame(view))
    detected(state, scene.box(view), 0, size)
    for step in range(1, 13):
        view = view + np.array([-speed, speed // 2 + 1])  # the camera pans: everything shifts in the image
        mask = tracking.mask(0, state, step, scene.frame(view))
        np.testing.assert_allclose(shown_box(mask), scene.box(view), atol=1.0 + size / 48)
    assert tracking.figures()["mask_track_lost"] == 0 and tracking.figures()["mask_tracked_steps"] == 12


def test_a_box_that_grows_as_the_camera_closes_in_grows_too():
    import cv2

    size, side = 224, 40
    texture = textured(side, 3)
    state, tracking = EnvMasks(size), MaskTracking(size, 1)
    for step, grown in enumerate(range(side, side + 30, 3)):
        image = np.full((size, size, 3), 90, np.uint8)
        image[60:60 + grown, 60:60 + grown] = cv2.resize(texture, (grown, grown), interpolation=cv2.INTER_LINEAR)
        truth = np.array([60, 60, 60 + grown, 60 + grown], np.float32)
        if step == 0:
            tracking.sent(0, 0, image.transpose(2, 0, 1))
            detected(state, truth, 0, size)
        mask = tracking.mask(0, state, step, image.transpose(2, 0, 1))
    np.testing.assert_allclose(shown_box(mask), truth, atol=4.0)


def test_a_box_leaving_the_frame_or_a_blank_frame_is_a_counted_loss_and_an_empty_mask():
    size = 48
    scene = Scene(size, 10)
    view = scene.at - np.array([30, 20])
    state, tracking = EnvMasks(size), MaskTracking(size, 1)
    tracking.sent(0, 0, scene.frame(view))
    detected(state, scene.box(view), 0, size)
    step = 0
    while tracking.mask(0, state, step, scene.frame(view)).any():  # pan until the object leaves on the left
        view = view + np.array([3, 0])
        step += 1
        assert step < 30, "the track never left the frame"
    assert scene.box(view)[2] < 6, "lost while the object was still well inside the frame"
    assert tracking.figures()["mask_track_lost"] == 1  # as flow_failed, left_frame or collapsed: all count
    assert not tracking.mask(0, state, step + 1, scene.frame(view)).any()  # stays empty, not counted again
    assert tracking.figures()["mask_track_lost"] == 1
    # a reply re-anchors it; then a blank frame (lens covered) loses it without raising
    view = scene.at - np.array([20, 20])
    tracking.sent(0, step + 2, scene.frame(view))
    detected(state, scene.box(view), step + 2, size)
    assert tracking.mask(0, state, step + 2, scene.frame(view)).any()
    blank = np.zeros((3, size, size), np.uint8)
    assert not tracking.mask(0, state, step + 3, blank).any()
    assert tracking.figures()["mask_track_lost"] == 2
    assert tracking.mask(0, state, step + 4, np.full((3, size, size), 255, np.uint8)).sum() == 0


def test_a_reply_is_tracked_from_the_frame_it_was_sent_with():
    """The reply for the frame of step 2 arrives at step 5: its box is moved over the three steps between."""
    size = 48
    scene = Scene(size, 10)
    views = [scene.at - np.array([15 - 2 * k, 10]) for k in range(8)]
    state, tracking = EnvMasks(size), MaskTracking(size, 1)
    for step in range(6):  # the actor sees every frame; the one of step 2 went to the detector
        tracking.sent(0, step, scene.frame(views[step]))
    detected(state, scene.box(views[2]), 2, size)
    shown = tracking.mask(0, state, 5, scene.frame(views[5]))
    np.testing.assert_array_equal(shown, boxes_to_mask(scene.box(views[5])[None], (size, size)))
    assert not np.array_equal(shown, state.mask), "the stale box was shown"
    assert state.age(5) == 3  # mask_age stays the detection's age
    for step in (6, 7):  # then frame to frame
        shown = tracking.mask(0, state, step, scene.frame(views[step]))
        np.testing.assert_array_equal(shown, boxes_to_mask(scene.box(views[step])[None], (size, size)))
    assert tracking.figures()["mask_tracked_steps"] == 3
    # a reply with no box: nothing to carry, the (empty) mask is shown as it came
    detected(state, np.zeros((0, 4), np.float32), 7, size)
    assert not tracking.mask(0, state, 7, scene.frame(views[7])).any()
    assert tracking.figures()["mask_track_lost"] == 0


def test_a_refusal_that_empties_the_mask_stops_the_track():
    """actors.on_mask_error = 'empty': the exchange empties the mask without a reply; tracking must not refill it."""
    size = 48
    scene = Scene(size, 10)
    view = scene.at - np.array([15, 10])
    state, tracking = EnvMasks(size), MaskTracking(size, 1)
    tracking.sent(0, 0, scene.frame(view))
    detected(state, scene.box(view), 0, size)
    assert tracking.mask(0, state, 1, scene.frame(view + np.array([1, 0]))).any()
    state.mask, state.boxes, state.mask_step = np.zeros_like(state.mask), np.zeros((0, 4), np.float32), 1  # refused
    assert not tracking.mask(0, state, 2, scene.frame(view + np.array([2, 0]))).any()

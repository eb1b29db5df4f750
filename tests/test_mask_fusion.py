"""Fused detector masks (actors/masks/fusion.py) on scripted reply sequences.

A camera looks straight down at the table; objects are squares on the table plane. Each
reply is the box a detector would give for one of them (or none), from the frame the
request was sent with. The fused mask must hold a lone box on a distractor until a second
reply confirms it, keep the estimate through a miss, and follow an object that moved.
"""

from __future__ import annotations

import numpy as np
import pytest

from actors.masks.exchange import EnvMasks, PendingRequest
from actors.masks.fusion import MaskFusion
from actors.masks.pose import MaskReprojection
from actors.sim.table_plane import PLANE_Z, project_to_box
from protocol.masks import boxes_to_mask

SIZE = 48
POSE = np.concatenate([[0.8, 0.0, PLANE_Z + 0.6], np.eye(3).ravel()])  # looking down -z, world x to the right
GOAL, DISTRACTOR, MOVED = (0.8, 0.0), (0.8, 0.15), (0.87, -0.08)


def box_of(xy: tuple[float, float], half: float = 0.03) -> np.ndarray:
    """The box a camera at POSE sees for a square of side 2 * ``half`` at ``xy`` on the plane."""
    x, y = xy
    corners = np.array([[[x - half, y - half, PLANE_Z], [x + half, y - half, PLANE_Z],
                         [x - half, y + half, PLANE_Z], [x + half, y + half, PLANE_Z]]])
    return project_to_box(corners, POSE, SIZE)[0]


def on(mask: np.ndarray, xy: tuple[float, float]) -> bool:
    """Is the mask drawn over the object at ``xy`` (most of its box covered)?"""
    truth = boxes_to_mask(box_of(xy)[None], (SIZE, SIZE)) > 0
    return bool((mask > 0)[truth].mean() > 0.8)


class Replies:
    """Plays replies, one per step, through a carrier of detections (fused or pose)."""

    def __init__(self, carrier: MaskReprojection) -> None:
        self.carrier, self.state, self.step = carrier, EnvMasks(SIZE), 0
        carrier.new_episode(0)
        self.frame = np.zeros((3, SIZE, SIZE), np.uint8)

    def reply(self, xy: tuple[float, float] | None) -> np.ndarray:
        """The frame of the previous step was sent; its reply boxes ``xy`` (None: no box). -> this step's mask."""
        sent = self.step
        self.carrier.sent(0, sent, self.frame, POSE)
        self.state.pending = PendingRequest(sent, 0, sent, 0.0, None, [])
        self.step += 1
        boxes = np.zeros((0, 4), np.float32) if xy is None else box_of(xy)[None]
        self.state.boxes, self.state.frame_size = boxes, (SIZE, SIZE)
        self.state.mask_step, self.state.replies = sent, self.state.replies + 1
        self.state.mask = boxes_to_mask(boxes, (SIZE, SIZE))
        self.state.pending = None
        return self.carrier.mask(0, self.state, self.step, self.frame, POSE)


def test_a_lone_box_on_a_distractor_is_held_until_a_second_reply_confirms_it() -> None:
    replies = Replies(MaskFusion(SIZE, 1))
    replies.reply(GOAL)
    assert on(replies.reply(GOAL), GOAL)  # the estimate is confirmed
    held = replies.reply(DISTRACTOR)  # one box elsewhere: a candidate, not drawn
    assert on(held, GOAL) and not on(held, DISTRACTOR)
    assert replies.carrier.figures()["mask_fusion_held"] == 1
    assert on(replies.reply(GOAL), GOAL)  # the goal seen again: the candidate fades


def test_pose_tracking_draws_the_distractor_that_fusion_holds() -> None:
    # The same sequence through pose tracking: what fusion adds.
    replies = Replies(MaskReprojection(SIZE, 1))
    replies.reply(GOAL)
    replies.reply(GOAL)
    assert on(replies.reply(DISTRACTOR), DISTRACTOR)


def test_a_miss_keeps_the_estimate() -> None:
    fused, pose = Replies(MaskFusion(SIZE, 1)), Replies(MaskReprojection(SIZE, 1))
    for replies in (fused, pose):
        replies.reply(GOAL)
        replies.reply(GOAL)
    assert on(fused.reply(None), GOAL)
    assert not pose.reply(None).any()  # pose tracking empties the mask on a miss
    assert fused.carrier.figures()["mask_fusion_kept_on_miss"] == 1


def test_a_lone_box_in_view_is_dropped_when_the_next_frame_finds_nothing_there() -> None:
    # The goal out of view, the detector boxes a distractor once, then says nothing for a frame
    # that shows that distractor whole: a detector seldom misses what it sees, so the box goes.
    replies = Replies(MaskFusion(SIZE, 1))
    assert on(replies.reply(DISTRACTOR), DISTRACTOR)
    assert not replies.reply(None).any()
    assert replies.carrier.figures()["mask_fusion_dropped_on_miss"] == 1


def test_an_object_that_really_moved_is_followed_once_two_replies_agree() -> None:
    replies = Replies(MaskFusion(SIZE, 1))
    for _ in range(3):
        replies.reply(GOAL)
    assert on(replies.reply(MOVED), GOAL)  # one reply: held
    followed = replies.reply(MOVED)  # two in a row: the move is real
    assert on(followed, MOVED) and not on(followed, GOAL)
    assert replies.carrier.figures()["mask_fusion_switched"] == 1


def test_an_unconfirmed_first_box_gives_way_to_the_next_place_seen() -> None:
    # The first reply boxed a distractor; the goal comes into view: neither is confirmed, the newer wins.
    replies = Replies(MaskFusion(SIZE, 1))
    replies.reply(DISTRACTOR)
    assert on(replies.reply(GOAL), GOAL)


def test_fusion_needs_the_camera_pose() -> None:
    carrier = MaskFusion(SIZE, 1)
    state = EnvMasks(SIZE)
    with pytest.raises(ValueError, match="camera pose"):
        carrier.mask(0, state, 0, np.zeros((3, SIZE, SIZE), np.uint8), None)

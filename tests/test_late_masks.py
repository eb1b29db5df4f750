"""Ground-truth masks as a late detector gives them (env.gt_mask_delay_steps, env.gt_box_jitter_frac)."""

from __future__ import annotations

import numpy as np
import pytest

from actors.masks.exchange import EnvMasks, PendingRequest
from actors.masks.pose import MaskReprojection
from protocol.config_loading import ConfigError
from tests.test_mask_reprojection import SIZE, detected, goal_box, iou, shown_box

DELAY = 6


def make_env(**settings):
    from actors.sim.env import ReachGraspEnv

    return ReachGraspEnv(image_size=SIZE, n_objects=1, objects="train", control="ee_delta", max_steps=100,
                         **settings)


def test_a_late_gt_mask_is_what_the_detector_path_with_pose_tracking_shows_that_many_steps_late():
    """The env's late mask against the actor's own tracker fed the exact boxes on the service's
    schedule (first frame waited for; then a frame goes out whenever the last reply came, and
    its reply comes DELAY steps later): the same mask, step for step."""
    late, exact = make_env(gt_mask_delay_steps=DELAY), make_env()
    rng = np.random.default_rng(0)
    compared = ages = 0
    for episode in range(2):
        obs_late, info_late = late.reset(seed=episode)
        obs, info = exact.reset(seed=episode)
        state, tracker = EnvMasks(SIZE), MaskReprojection(SIZE, 1)
        tracker.sent(0, 0, obs["rgb"], info["camera_pose"])
        box = goal_box(exact, info)
        detected(state, box if box is not None else np.zeros((0, 4), np.float32), 0)
        in_flight: tuple[int, np.ndarray | None] | None = None
        for step in range(100):
            if step > 0 and in_flight is not None and step - in_flight[0] >= DELAY:  # the reply comes in
                sent_box = in_flight[1]
                detected(state, sent_box if sent_box is not None else np.zeros((0, 4), np.float32), in_flight[0])
                in_flight, state.pending = None, None
            if step > 0 and in_flight is None:  # nothing in flight: this frame goes out
                tracker.sent(0, step, obs["rgb"], info["camera_pose"])
                in_flight = (step, goal_box(exact, info))
                state.pending = PendingRequest(step, episode, step, 0.0, None, [])  # its frame's pose is kept
            shown = tracker.mask(0, state, step, obs["rgb"], info["camera_pose"])
            np.testing.assert_array_equal(obs_late["goal_mask"], shown, err_msg=f"episode {episode} step {step}")
            assert info_late["mask_age"] == state.age(step)
            compared += 1
            ages += info_late["mask_age"]
            action = rng.uniform(-1.0, 1.0, 4)
            obs_late, _, done_late, cut_late, info_late = late.step(action)
            obs, _, done, cut, info = exact.step(action)
            assert (done, cut) == (done_late, cut_late)  # the mask is all that differs
            if done or cut:
                break
    assert compared > 150
    assert DELAY < ages / compared < 2 * DELAY  # 1 to 2 DELAY old, 0 at an episode's first step


def test_a_late_gt_mask_without_tracking_is_its_own_frames_mask_held_until_the_next_arrives():
    """gt_mask_late_tracking = 'off': every step shows exactly the mask the current-frame env showed
    mask_age steps before, on the same schedule and ages as the pose-carried box."""
    held = make_env(gt_mask_delay_steps=DELAY, gt_mask_late_tracking="off")
    carried, exact = make_env(gt_mask_delay_steps=DELAY), make_env()
    rng = np.random.default_rng(1)
    compared = changed = 0
    for episode in range(2):
        (obs_held, info_held), (_, info_carried), (obs, _) = (env.reset(seed=episode) for env in (held, carried, exact))
        exact_masks = []
        for step in range(100):
            exact_masks.append(obs["goal_mask"])
            age = info_held["mask_age"]
            assert age == info_carried["mask_age"]
            np.testing.assert_array_equal(obs_held["goal_mask"], exact_masks[step - age],
                                          err_msg=f"episode {episode} step {step}")
            compared += 1
            changed += step > 0 and age > 0 and not np.array_equal(exact_masks[step - age], obs["goal_mask"])
            action = rng.uniform(-1.0, 1.0, 4)
            (obs_held, _, _, _, info_held), (_, _, _, _, info_carried), (obs, _, done, cut, _) = (
                env.step(action) for env in (held, carried, exact))
            if done or cut:
                break
    assert compared > 150
    assert changed > compared / 2  # the held mask is not the current frame's


def test_jittered_gt_boxes_stay_near_the_object_and_repeat_with_the_episode_seed():
    def masks(env, seed):
        obs, info = env.reset(seed=seed)
        rng = np.random.default_rng(1)
        out = []
        for _ in range(40):
            out.append((obs["goal_mask"], goal_box(env, info)))
            obs, _, done, cut, info = env.step(rng.uniform(-1.0, 1.0, 4))
            if done or cut:
                break
        return out

    env = make_env(gt_box_jitter_frac=0.1)
    first, again = masks(env, 3), masks(env, 3)
    for (a, _), (b, _) in zip(first, again):
        np.testing.assert_array_equal(a, b)
    overlaps = [iou(shown_box(mask), truth) for mask, truth in first if truth is not None]
    assert len(overlaps) > 20
    assert 0.5 < np.mean(overlaps) < 0.95, np.mean(overlaps)  # moved, and still on the object


def test_late_or_jittered_gt_masks_say_where_they_do_not_apply():
    from protocol.config import EnvConfig, SystemConfig
    from protocol.config_loading import load_config

    with pytest.raises(ConfigError, match="mask_style"):
        EnvConfig(gt_mask_delay_steps=3, mask_style="paper_code")
    with pytest.raises(ConfigError, match="gt_local"):
        load_config(SystemConfig, None, ["env.gt_box_jitter_frac=0.1", "actors.mask_sync='latest'"])


def test_an_actor_with_ground_truth_records_the_late_masks_age_in_its_transitions():
    from types import SimpleNamespace

    from actors.process import Actor

    env = make_env(gt_mask_delay_steps=DELAY)
    obs, info = env.reset(seed=0)
    for _ in range(DELAY + 2):
        obs, _, _, _, info = env.step(np.zeros(4))
    seen, age = Actor._observe(SimpleNamespace(masks=None), 0, obs, info)  # a gt_local actor: no mask exchange
    assert seen is obs and age == info["mask_age"] and DELAY <= age <= 2 * DELAY

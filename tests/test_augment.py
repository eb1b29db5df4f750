"""The update's random shift moves camera and mask together, and stays off unless asked."""

import dataclasses

import numpy as np
import torch

from learner.augment import random_shift
from learner.ppo import assemble_batch, make_optimizer, ppo_update
from protocol.config import EnvConfig, LearnerConfig
from protocol.metric_names import PPO
from protocol.policy import build_policy
from protocol.spaces import action_dim, observation_shapes
from testkit.chunks import make_chunk


def test_camera_and_mask_move_by_the_same_offset_within_the_pad():
    generator = torch.Generator().manual_seed(0)
    images = torch.zeros((64, 4, 16, 16), dtype=torch.uint8)
    images[:, :3, 6, 9] = 200  # one bright camera pixel
    images[:, 3, 6, 9] = 1  # the mask's pixel at the same place
    shifted = random_shift(images, 2, generator)
    assert shifted.shape == images.shape and shifted.dtype == torch.uint8
    assert shifted.is_contiguous(memory_format=torch.channels_last)
    offsets = set()
    for sample in shifted:
        camera = torch.nonzero(sample[0] == 200).tolist()
        mask = torch.nonzero(sample[3] == 1).tolist()
        assert camera == mask and len(camera) == 1
        (row, col), = camera
        assert abs(row - 6) <= 2 and abs(col - 9) <= 2
        offsets.add((row - 6, col - 9))
    assert len(offsets) > 5  # samples get their own offsets


def test_a_shift_repeats_the_border_into_the_gap():
    image = torch.arange(16, dtype=torch.uint8).reshape(1, 1, 4, 4)
    shifted = random_shift(image.repeat(200, 1, 1, 1), 1, torch.Generator().manual_seed(1))
    values = set(shifted.flatten().tolist())
    assert values <= set(range(16))  # no zero fill: only pixels of the image itself


def test_no_shift_leaves_the_update_as_it_was():
    cfg = LearnerConfig(hidden=16, minibatch_size=32, epochs=1, steps_per_update=64)
    shifted_cfg = dataclasses.replace(cfg, random_shift_px=2)
    env = EnvConfig(image_size=48)
    shapes, actions = observation_shapes(env), action_dim(env)
    chunk = make_chunk(steps=64, action_dim=actions, shapes=shapes, rng=np.random.default_rng(0),
                       rewards=np.random.default_rng(1).standard_normal(64).astype(np.float32))
    results = []
    for config in (cfg, cfg, shifted_cfg):
        torch.manual_seed(0)
        policy = build_policy(shapes, actions, config)
        batch = assemble_batch([chunk], [np.ones(64, bool)], 0, 0.99, 0.95)
        metrics = ppo_update(policy, make_optimizer(policy, config), batch, config, 3e-4, 0.2,
                             torch.Generator().manual_seed(0))
        results.append((metrics[PPO.VALUE_LOSS], torch.cat([p.detach().flatten() for p in policy.parameters()])))
    assert results[0][0] == results[1][0] and torch.equal(results[0][1], results[1][1])  # pad 0: the same to the bit
    assert results[2][0] != results[0][0] and not torch.equal(results[2][1], results[0][1])

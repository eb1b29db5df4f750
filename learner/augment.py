"""Image augmentation for the PPO update: random shifts, as DrQ and RAD apply them.

Every image channel of a sample (the camera and its goal mask) moves by the same offset,
so the mask still covers the object it names. Applied to the minibatch the loss sees;
the behaviour policy's log-probabilities stay those of the unshifted frame, as in RAD's PPO.
"""

from __future__ import annotations

import torch


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Each sample of ``images`` (N, C, H, W) shifted by its own offset of up to ``pad`` pixels
    in each direction, the border pixels repeated into the gap (DrQ's replicate padding then a
    random crop, done as one gather). Keeps the dtype and returns the channels-last layout.
    """
    if pad <= 0:
        return images
    n, _, height, width = images.shape
    offsets = torch.randint(-pad, pad + 1, (n, 2), generator=generator).to(images.device)
    rows = (torch.arange(height, device=images.device)[None, :] + offsets[:, :1]).clamp_(0, height - 1)
    cols = (torch.arange(width, device=images.device)[None, :] + offsets[:, 1:]).clamp_(0, width - 1)
    samples = torch.arange(n, device=images.device)[:, None, None]
    # Advanced indices on dims 0, 2, 3 with a slice between them: the result is (N, H, W, C),
    # whose permuted view is (N, C, H, W) in channels-last memory, the CNN's layout.
    shifted = images[samples, :, rows[:, :, None], cols[:, None, :]]
    return shifted.permute(0, 3, 1, 2)

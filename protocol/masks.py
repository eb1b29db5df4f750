"""Boxes to binary masks: how every goal mask in the system is drawn."""

from __future__ import annotations

import math

import numpy as np


def scale_boxes(boxes: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """Rescale [x0, y0, x1, y1] boxes from an (H, W) image to another (H, W)."""
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
    sy = to_size[0] / from_size[0]
    sx = to_size[1] / from_size[1]
    return boxes * np.array([sx, sy, sx, sy], dtype=np.float32)


def boxes_to_mask(boxes: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Filled boxes (pixel coordinates of an image of ``size`` = (H, W)) -> 1xHxW uint8 0/255.

    A pixel (column i, row j) is inside when its centre (i + 0.5, j + 0.5) is inside
    the box, so a box that covers no pixel centre leaves the mask empty.
    """
    h, w = size
    mask = np.zeros((1, h, w), dtype=np.uint8)

    def first_pixel_at_or_after(edge: float, limit: int) -> int:
        return min(max(math.ceil(edge - 0.5), 0), limit)

    # Plain floats and math: numpy's per-call cost on scalars was most of an env step's mask.
    for x0, y0, x1, y1 in np.asarray(boxes, dtype=np.float64).reshape(-1, 4).tolist():
        if not all(math.isfinite(v) for v in (x0, y0, x1, y1)):
            continue
        c0, c1 = first_pixel_at_or_after(x0, w), first_pixel_at_or_after(x1, w)
        r0, r1 = first_pixel_at_or_after(y0, h), first_pixel_at_or_after(y1, h)
        if c1 > c0 and r1 > r0:
            mask[0, r0:r1, c0:c1] = 255
    return mask


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    ax0, ay0, ax1, ay1 = (float(v) for v in a)
    bx0, by0, bx1, by1 = (float(v) for v in b)
    iw = max(0.0, min(ax1, bx1) - max(ax0, bx0))
    ih = max(0.0, min(ay1, by1) - max(ay0, by0))
    inter = iw * ih
    union = (ax1 - ax0) * (ay1 - ay0) + (bx1 - bx0) * (by1 - by0) - inter
    return inter / union if union > 0 else 0.0

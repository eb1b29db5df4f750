"""Detector backends: what turns a batch of mask requests into boxes.

A backend is any object with

* ``name: str`` - written into every reply;
* ``detect(batch: list[MaskRequest]) -> list[Detection]`` - one call per batch, one
  :class:`Detection` per request, in order. Boxes are ``[x0, y0, x1, y1]`` in the
  request frame's pixels. Raise to fail the whole batch (each request is then answered
  with ``error_kind='backend'``, or with the kind of a :class:`Refusal` raised); never
  block forever;
* ``close() -> None`` - release models / devices.

Plug in your own detector with one row of the backend table,
``protocol.config.DETECTOR_BACKENDS`` (its name, the settings it reads, what it needs and
its factory: a callable that takes the :class:`protocol.config.DetectorConfig`), or from a
plugin::

    from protocol.config import BackendSpec, declare_backend

    declare_backend(BackendSpec("my_yolo", "my_package.yolo:build_my_yolo", ("model_dir", "box_threshold"),
                                needs_ground_truth=False, needs_frame=True))

    # my_package/yolo.py
    def build_my_yolo(config):
        return MyYolo(config.model_dir)

then start the service with ``--set detector.backend=my_yolo``. The factory's module is
imported only when the backend is chosen.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, cast

import numpy as np

from protocol.config import DETECTOR_BACKENDS, BackendSpec, DetectorConfig
from protocol.config_loading import ConfigError
from protocol.messages import MaskRequest


class Refusal(Exception):
    """Raised by ``detect`` to refuse the whole batch with one of the service's error kinds
    (``protocol.messages.SERVICE_REFUSALS``) instead of 'backend'; e.g. a backend that sees
    it is too slow to answer in time can say 'deadline'."""

    def __init__(self, kind: str, text: str) -> None:
        from protocol.messages import SERVICE_REFUSALS

        if kind not in SERVICE_REFUSALS:
            raise ValueError(f"Refusal kind {kind!r} is not one of {', '.join(SERVICE_REFUSALS)}")
        super().__init__(text)
        self.kind = kind


@dataclass
class Detection:
    """What a backend saw in one frame; ``chosen`` indexes the boxes to draw (may be empty)."""

    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float32))
    scores: np.ndarray = field(default_factory=lambda: np.zeros((0,), np.float32))
    labels: list[str] = field(default_factory=list)
    chosen: list[int] = field(default_factory=list)


class Backend(Protocol):
    name: str

    def detect(self, batch: list[MaskRequest]) -> list[Detection]: ...

    def close(self) -> None: ...


BackendFactory = Callable[[DetectorConfig], Backend]


def backend_factory(spec: BackendSpec) -> BackendFactory:
    """The factory a backend's spec names (``"module:attribute"``), its module imported now.

    An ImportError (a library the backend needs is not installed) passes through, for the
    service to name what to install."""
    module_name, _, attribute = spec.factory.partition(":")
    module = importlib.import_module(module_name)
    factory = getattr(module, attribute, None)
    if not callable(factory):
        raise ConfigError(f"detector.backend = {spec.name!r}: its factory {spec.factory!r} names nothing callable "
                          f"in {module_name}; fix its row in protocol.config.DETECTOR_BACKENDS")
    return cast(BackendFactory, factory)


def build_backend(config: DetectorConfig) -> Backend:
    spec = DETECTOR_BACKENDS.get(config.backend)
    if spec is None:  # a DetectorConfig checks its backend on construction; a plugin may have left the table since
        raise ConfigError(f"detector.backend = {config.backend!r} is not in protocol.config.DETECTOR_BACKENDS; "
                          f"known: {', '.join(DETECTOR_BACKENDS)}")
    return backend_factory(spec)(config)


def select_boxes(
    boxes: np.ndarray, scores: np.ndarray, frame_hw: tuple[int, int], config: DetectorConfig
) -> list[int]:
    """Indices of the boxes to draw: drop empty ones and those covering more than
    ``max_box_area_frac`` of the frame (usually the gripper's own fingers), then keep the
    top-scoring one or all of them (``box_select``)."""
    h, w = frame_hw
    boxes = np.asarray(boxes, np.float32).reshape(-1, 4)
    areas = np.clip(boxes[:, 2] - boxes[:, 0], 0, None) * np.clip(boxes[:, 3] - boxes[:, 1], 0, None)
    # Empty boxes (e.g. predicted off-frame, then clipped) would draw nothing: drop them too.
    keep = [i for i in range(len(boxes)) if 0 < areas[i] <= config.max_box_area_frac * h * w]
    if not keep:
        return []
    if config.box_select == "all":
        return keep
    return [max(keep, key=lambda i: float(scores[i]))]


def goal_box(request: MaskRequest) -> np.ndarray | None:
    """The ground-truth box of the prompted object, or None when it is not visible."""
    for box, label in zip(request.gt_boxes, request.gt_labels):
        if label == request.prompt:
            return np.asarray(box, np.float32)
    return None

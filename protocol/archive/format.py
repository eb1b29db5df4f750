"""What a gcrl rollout archive file holds: topics, schemas, metadata, how steps align, and
the encoders of its Foxglove messages.

One MCAP file holds whole episodes of one actor process (every env it steps). Per env
``e`` of actor ``a`` there are these channels (``{p}`` = ``/actor{a}/env{e}``):

- ``{p}/camera``: foxglove.RawImage (rgb8) or foxglove.CompressedImage (png / jpeg), protobuf;
  one per observation
- ``{p}/goal_mask``: foxglove.RawImage (mono8) or foxglove.CompressedImage (png, never jpeg:
  masks are binary); one per observation
- ``{p}/goal_image``: as camera; one per observation (goal_mode 'image')
- ``{p}/detections``: foxglove.ImageAnnotations (protobuf), boxes in camera pixels; one per step
- ``{p}/step``: gcrl.StepRecord (JSON with a JSON schema); one per step
- ``{p}/episode``: foxglove.Event (protobuf) with the EpisodeSummary as metadata; one per episode
- ``{p}/mask_refusal``: foxglove.Event (protobuf), metadata ``kind`` (one of
  ``protocol.messages.REFUSAL_KINDS``), ``error`` (the text) and ``step``: one per mask
  request that brought no mask, at the step where the actor learnt it; no boxes

Every message of one env step has the same log time, and ``sequence`` = the step number.
Step alignment (Minari style, T+1 observations for T actions) is in ``STEP_ALIGNMENT``.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from google.protobuf.timestamp_pb2 import Timestamp

from protocol.images import encode_image, swap_rgb_bgr
from protocol.messages import EpisodeSummary, StepRecord

FORMAT_VERSION = "1"
METADATA_NAME = "gcrl.archive"
STEP_SCHEMA_NAME = "gcrl.StepRecord"
IMAGE_TOPICS = {"rgb": "camera", "goal_mask": "goal_mask", "goal_image": "goal_image"}
REFUSAL_TOPIC = "mask_refusal"  # per env: one foxglove.Event per mask request that brought no mask
# Archive-only fields of a step message, beside StepRecord's own.
STEP_EXTRA_FIELDS = {"detector_latency_ms": "number"}

_BOX_COLOR = Color(r=1.0, g=0.2, b=0.1, a=1.0)

STEP_ALIGNMENT = (
    "Minari-style: an episode of T steps stores T+1 observations and T actions. The step "
    "message with sequence t (log time L_t) holds action[t] and the reward, terminated and "
    "truncated that followed it; the camera / goal_mask / goal_image messages at the same "
    "log time L_t (sequence t) are observation[t], the one the policy acted on; its "
    "proprioception is the step message's 'proprio'. The final observation (after action "
    "T-1) is stored as image messages with sequence T at a later log time L_T with no step "
    "message; the episode's foxglove.Event has log time L_T and carries the final "
    "proprioception under 'final_proprio'. terminated[T-1] true means a true end (success), "
    "truncated[T-1] true means the step limit; an episode whose event is missing was cut "
    "off by a crash."
)


def env_prefix(actor_id: int, env_id: int) -> str:
    return f"/actor{actor_id}/env{env_id}"


def topic(actor_id: int, env_id: int, name: str) -> str:
    return f"{env_prefix(actor_id, env_id)}/{name}"


def parse_topic(name: str) -> tuple[int, int, str] | None:
    """'/actor3/env1/camera' -> (3, 1, 'camera'); None for a topic not of this layout."""
    parts = name.split("/")
    if len(parts) != 4 or parts[0] or not parts[1].startswith("actor") or not parts[2].startswith("env"):
        return None
    try:
        return int(parts[1][5:]), int(parts[2][3:]), parts[3]
    except ValueError:
        return None


_JSON_TYPES = {int: "integer", float: "number", bool: "boolean", str: "string"}


def _json_type(tp: Any) -> dict[str, Any]:
    if tp in _JSON_TYPES:
        return {"type": _JSON_TYPES[tp]}
    if typing.get_origin(tp) is list:
        (item,) = typing.get_args(tp)
        return {"type": "array", "items": _json_type(item)}
    raise TypeError(f"no JSON schema type for {tp!r}")


def step_json_schema() -> bytes:
    """The JSON schema of a step message: StepRecord's fields plus the archive's extras."""
    hints = typing.get_type_hints(StepRecord)
    properties = {f.name: _json_type(hints[f.name]) for f in dataclasses.fields(StepRecord)}
    properties.update({name: {"type": kind} for name, kind in STEP_EXTRA_FIELDS.items()})
    schema = {
        "title": STEP_SCHEMA_NAME,
        "description": f"protocol.messages.StepRecord version {StepRecord.VERSION}, one env step",
        "type": "object",
        "properties": properties,
        "required": [f.name for f in dataclasses.fields(StepRecord)],
    }
    return json.dumps(schema).encode()


def summary_to_metadata(summary: EpisodeSummary) -> dict[str, str]:
    """An EpisodeSummary as foxglove.Event key-value pairs (strings), readable in Foxglove."""
    pairs = {}
    for f in dataclasses.fields(EpisodeSummary):
        value = getattr(summary, f.name)
        pairs[f.name] = json.dumps(value) if isinstance(value, (list, bool)) else str(value)
    pairs["summary_json"] = json.dumps(dataclasses.asdict(summary))
    return pairs


def summary_from_metadata(pairs: dict[str, str]) -> EpisodeSummary:
    data = json.loads(pairs["summary_json"])
    names = {f.name for f in dataclasses.fields(EpisodeSummary)}
    return EpisodeSummary(**{k: v for k, v in data.items() if k in names})


def stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def to_hwc(image_chw: np.ndarray) -> np.ndarray:
    """(C,H,W) uint8 -> a new contiguous (H,W,C) array. cv2.merge is ~100x faster than a
    numpy transpose copy here, and the copy is what lets the background thread own it."""
    image = np.asarray(image_chw, dtype=np.uint8)
    if image.shape[0] == 3:
        return cv2.merge([image[0], image[1], image[2]])
    return image.transpose(1, 2, 0).copy()  # one channel: already contiguous rows


_RAW_DATA_TAG = bytes([RawImage.DESCRIPTOR.fields_by_name["data"].number << 3 | 2])  # length-delimited


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def image_message(hwc: np.ndarray, encoding: str, ns: int, frame_id: str) -> tuple[str, bytes]:
    """An (H,W,C) uint8 image -> (schema name, protobuf bytes). Masks are never stored lossy."""
    channels = hwc.shape[2]
    if channels == 1 and encoding == "jpeg":
        encoding = "png"
    if encoding == "raw":
        head = RawImage(timestamp=stamp(ns), frame_id=frame_id, width=hwc.shape[1], height=hwc.shape[0],
                        encoding="rgb8" if channels == 3 else "mono8", step=hwc.shape[1] * channels)
        # The pixels are appended as the encoded `data` field (protobuf parses concatenated
        # fields as one message): one copy of the frame instead of tobytes, the message's own
        # and SerializeToString's, a third of the archive's time per step at 224 px.
        pixels = np.ascontiguousarray(hwc).data
        return "foxglove.RawImage", b"".join((head.SerializeToString(), _RAW_DATA_TAG,
                                              _varint(pixels.nbytes), pixels))
    # cv2 writes BGR: flip so that the file holds true RGB for Foxglove.
    data = encode_image(swap_rgb_bgr(hwc) if channels == 3 else hwc[..., 0], encoding)
    msg = CompressedImage(timestamp=stamp(ns), frame_id=frame_id, data=data, format=encoding)
    return "foxglove.CompressedImage", msg.SerializeToString()


def refusal_message(kind: str, error: str, step: int, ns: int) -> bytes:
    """A mask request that brought no mask, as a foxglove.Event (a point in time)."""
    from foxglove_schemas_protobuf.Event_pb2 import Event
    from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair

    pairs = {"kind": kind, "error": error, "step": str(step)}
    return Event(start_time=stamp(ns), end_time=stamp(ns),
                 metadata=[KeyValuePair(key=k, value=v) for k, v in pairs.items()]).SerializeToString()


def box_scale(camera_hw: tuple[int, int] | None, frame_hw: tuple[int, int] | None) -> tuple[float, float]:
    """(x, y) factors from a detector frame's pixels to the camera's. A missing or empty size
    (a refusal's frame is 0 x 0) counts as the camera's own: nothing is ever divided by 0."""
    def usable(hw: tuple[int, int] | None) -> tuple[int, int] | None:
        return (int(hw[0]), int(hw[1])) if hw is not None and len(hw) == 2 and min(hw) > 0 else None

    camera = usable(camera_hw) or usable(frame_hw)
    frame = usable(frame_hw) or camera
    if camera is None or frame is None:
        return 1.0, 1.0
    return camera[1] / frame[1], camera[0] / frame[0]


class BoxAnnotations:
    """A step's boxes as foxglove.ImageAnnotations bytes: a red outline per box, its label above.

    One message per box count and labels is kept and only its coordinates and times are set
    again: building the protobuf objects anew cost three times the serialising, every
    archived step. Not shared between threads (each writer has its own)."""

    def __init__(self) -> None:
        self._messages: dict[tuple[int, tuple[str, ...]], ImageAnnotations] = {}

    def message(self, boxes: np.ndarray, labels: list[str], scale: tuple[float, float], ns: int) -> bytes:
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        key = (len(boxes), tuple(labels[:len(boxes)]))
        if key not in self._messages:
            self._messages[key] = _annotations_like(*key)
        message = self._messages[key]
        seconds, nanos = divmod(ns, 1_000_000_000)
        sx, sy = scale
        for i, (x0, y0, x1, y1) in enumerate((boxes * (sx, sy, sx, sy)).tolist()):
            outline = message.points[i]
            outline.timestamp.seconds, outline.timestamp.nanos = seconds, nanos
            for point, (x, y) in zip(outline.points, ((x0, y0), (x1, y0), (x1, y1), (x0, y1))):
                point.x, point.y = x, y
            if i < len(message.texts):
                text = message.texts[i]
                text.timestamp.seconds, text.timestamp.nanos = seconds, nanos
                text.position.x, text.position.y = x0, max(y0 - 2, 0)
        return message.SerializeToString()


def _annotations_like(n_boxes: int, labels: tuple[str, ...]) -> ImageAnnotations:
    points = [PointsAnnotation(type=PointsAnnotation.LINE_LOOP, thickness=2.0, outline_color=_BOX_COLOR,
                               points=[Point2() for _ in range(4)]) for _ in range(n_boxes)]
    texts = [TextAnnotation(text=label, font_size=12.0, text_color=_BOX_COLOR,
                            background_color=Color(r=0, g=0, b=0, a=0.6)) for label in labels]
    return ImageAnnotations(points=points, texts=texts)

"""H.264 MP4 videos that browsers, TensorBoard users and W&B can play.

OpenCV's headless wheel writes ``mp4v`` (MPEG-4 Part 2), which browsers do not play.
PyAV (``av``) ships an FFmpeg build with libx264 inside its wheel, so no system FFmpeg is
needed. Frames are RGB uint8 (H, W, 3); H.264 in yuv420p wants even sides, so an odd
side is padded by one black row or column.
"""

from __future__ import annotations

from collections.abc import Iterable
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

CODEC = "libx264"


def even(frame: np.ndarray) -> np.ndarray:
    """The frame padded to even height and width (yuv420p halves both for colour)."""
    h, w = frame.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return frame
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)))


def write_mp4(frames: Iterable[np.ndarray], path: str | Path, fps: float, crf: int = 20) -> Path:
    """Encode RGB uint8 frames as an H.264 MP4 at ``path`` -> the path. ``crf``: x264's quality
    (lower is better; 20 keeps thin box outlines and text sharp)."""
    import av

    path = Path(path)
    rate = Fraction(fps).limit_denominator(1000)
    # faststart: the index at the front, so a browser plays it before it has all of it
    with av.open(str(path), mode="w", format="mp4", options={"movflags": "+faststart"}) as container:
        stream: Any = None  # a video stream once the first frame gives the size
        for frame in frames:
            frame = even(np.ascontiguousarray(frame, dtype=np.uint8))
            if stream is None:
                stream = container.add_stream(CODEC, rate=rate)
                stream.height, stream.width = frame.shape[:2]
                stream.pix_fmt = "yuv420p"
                stream.options = {"crf": str(crf), "preset": "veryfast"}
            video_frame = av.VideoFrame.from_ndarray(frame, format="rgb24")
            for packet in stream.encode(video_frame):
                container.mux(packet)
        if stream is None:
            raise ValueError(f"no frames to write to {path}")
        for packet in stream.encode():  # flush the encoder
            container.mux(packet)
    return path


def video_codec(path: str | Path) -> tuple[str, int]:
    """(codec name, frame count) of a file's first video stream, as FFmpeg reads it."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        frames = stream.frames or sum(1 for _ in container.decode(stream))
        return stream.codec_context.name, int(frames)

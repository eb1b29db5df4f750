"""Read a gcrl rollout archive back: episodes as numpy arrays, or just their summaries.

    from protocol.archive import iter_episodes
    for ep in iter_episodes("runs/my-run"):          # a run dir, its rollouts/ dir, or one .mcap
        ep.observations["rgb"]    # (T+1, 3, H, W) uint8: observation[t] came before actions[t]
        ep.actions, ep.rewards    # (T, A) float32, (T,) float32
        ep.terminated, ep.truncated, ep.summary

Files are read as a stream (``mcap.stream_reader.StreamReader``, the reader under mcap's
``NonSeekingReader``), so a file cut off by a crash yields every episode in its complete
chunks. Anything that is not a readable gcrl archive raises :class:`ArchiveError`, whose
text names the file and the problem.
"""

from __future__ import annotations

import json
import struct
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from protocol.archive import format as fmt
from protocol.images import decode_image, swap_rgb_bgr
from protocol.messages import EpisodeSummary


class ArchiveError(Exception):
    """A path is not a readable gcrl rollout archive; the text says which and why."""


@dataclass
class EpisodeInfo:
    """What is known about an episode without decoding its images."""

    path: str
    actor_id: int
    env_id: int
    episode: int
    steps: int
    summary: EpisodeSummary | None  # None: cut off (no episode event: crash or stop mid-episode)
    episode_return: float
    mean_mask_age: float
    mean_detector_latency_ms: float  # -1 when no latency was recorded
    policy_versions: tuple[int, int]  # (first, last) seen in its steps
    mask_refusals: dict[str, int] = field(default_factory=dict)  # mask requests that brought no mask, by kind

    @property
    def complete(self) -> bool:
        return self.summary is not None


@dataclass
class Episode:
    """One episode as arrays (Minari alignment: T+1 observations, T of everything else)."""

    info: EpisodeInfo
    observations: dict[str, np.ndarray]
    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    log_probs: np.ndarray
    values: np.ndarray
    policy_versions: np.ndarray
    mask_age: np.ndarray
    boxes: list[np.ndarray] = field(default_factory=list)  # per step, camera pixels (K, 4)
    box_labels: list[list[str]] = field(default_factory=list)
    # per step, the kinds of the mask refusals the actor learnt of at that step ([]: none)
    mask_refusals: list[list[str]] = field(default_factory=list)

    @property
    def summary(self) -> EpisodeSummary | None:
        return self.info.summary


@dataclass
class FileReport:
    """How reading one file went (``cut_off``: it ended without MCAP's footer)."""

    path: str
    metadata: dict[str, str]
    cut_off: bool = False
    episodes: int = 0


def archive_files(path: str | Path) -> list[Path]:
    """The .mcap files of a run directory, its rollouts/ directory, or one file."""
    p = Path(path)
    if not p.exists():
        raise ArchiveError(f"{p}: no such file or directory")
    if p.is_file():
        return [p]
    for folder in (p / "rollouts", p):
        files = sorted(folder.glob("*.mcap"))
        if files:
            return files
    raise ArchiveError(f"{p}: no .mcap files here or in {p / 'rollouts'}; give a run directory or an .mcap file")


def image_from_message(schema_name: str, data: bytes) -> np.ndarray:
    """A foxglove image message -> (C, H, W) uint8, RGB for 3 channels."""
    import cv2

    if schema_name == "foxglove.RawImage":
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

        raw = RawImage.FromString(data)
        channels = 3 if raw.encoding == "rgb8" else 1
        hwc: np.ndarray = np.frombuffer(raw.data, np.uint8).reshape(raw.height, raw.width, channels)
    else:
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        try:
            img = decode_image(CompressedImage.FromString(data).data)
        except ValueError as exc:
            raise ArchiveError(f"an image message: {exc}") from None
        if img.ndim == 2:
            return img[None]
        hwc = swap_rgb_bgr(img)
    if hwc.shape[2] == 1:
        return hwc.reshape(1, hwc.shape[0], hwc.shape[1]).copy()
    return np.stack(cv2.split(hwc))  # far faster than a numpy transpose copy


def decode_boxes(data: bytes) -> tuple[np.ndarray, list[str]]:
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

    ann = ImageAnnotations.FromString(data)
    boxes = [[min(p.x for p in a.points), min(p.y for p in a.points), max(p.x for p in a.points),
              max(p.y for p in a.points)] for a in ann.points if a.points]
    return np.array(boxes, np.float32).reshape(-1, 4), [t.text for t in ann.texts]


def decode_event(data: bytes) -> dict[str, str]:
    from foxglove_schemas_protobuf.Event_pb2 import Event

    return {kv.key: kv.value for kv in Event.FromString(data).metadata}


class _Builder:
    """Collects one episode's messages as they stream by."""

    def __init__(self, path: str, actor_id: int, env_id: int, episode: int):
        self.key = (path, actor_id, env_id, episode)
        self.steps: list[dict[str, Any]] = []
        self.images: dict[str, list[np.ndarray]] = {}
        self.boxes: dict[int, tuple[np.ndarray, list[str]]] = {}
        self.refusals: dict[int, list[str]] = {}
        self.final_proprio: list[float] = []
        self.summary: EpisodeSummary | None = None
        self.detector_latency = -1.0

    def info(self) -> EpisodeInfo:
        path, actor_id, env_id, episode = self.key
        ages = [s["mask_age"] for s in self.steps]
        versions = [s["policy_version"] for s in self.steps] or [-1]
        latencies = [s.get("detector_latency_ms", -1.0) for s in self.steps]
        latencies = [x for x in latencies if x >= 0]
        latency = self.detector_latency if self.detector_latency >= 0 else (
            float(np.mean(latencies)) if latencies else -1.0)
        return EpisodeInfo(path=path, actor_id=actor_id, env_id=env_id, episode=episode, steps=len(self.steps),
                           summary=self.summary, episode_return=float(sum(s["reward"] for s in self.steps)),
                           mean_mask_age=float(np.mean(ages)) if ages else 0.0,
                           mean_detector_latency_ms=latency, policy_versions=(versions[0], versions[-1]),
                           mask_refusals=dict(Counter(k for kinds in self.refusals.values() for k in kinds)))

    def episode(self) -> Episode:
        s = self.steps
        observations = {key: np.stack(frames) for key, frames in self.images.items() if frames}
        if s:
            proprio = [step["proprio"] for step in s] + ([self.final_proprio] if self.final_proprio else [])
            observations["proprio"] = np.array(proprio, np.float32)
        boxes = [self.boxes.get(t, (np.zeros((0, 4), np.float32), [])) for t in range(len(s))]
        return Episode(
            info=self.info(), observations=observations,
            actions=np.array([x["action"] for x in s], np.float32).reshape(len(s), -1),
            rewards=np.array([x["reward"] for x in s], np.float32),
            terminated=np.array([x["terminated"] for x in s], bool),
            truncated=np.array([x["truncated"] for x in s], bool),
            log_probs=np.array([x["log_prob"] for x in s], np.float32),
            values=np.array([x["value"] for x in s], np.float32),
            policy_versions=np.array([x["policy_version"] for x in s], np.int64),
            mask_age=np.array([x["mask_age"] for x in s], np.int32),
            boxes=[b for b, _ in boxes], box_labels=[labels for _, labels in boxes],
            mask_refusals=[self.refusals.get(t, []) for t in range(len(s))],
        )


def _records(path: Path, report: FileReport) -> Iterator[Any]:
    """The file's records, with foreign, corrupt and cut-off files told apart."""
    size = path.stat().st_size
    try:
        stream = open(path, "rb")
    except OSError as exc:
        raise ArchiveError(f"{path}: cannot open: {exc.strerror}") from None
    with stream:
        reader = StreamReader(stream, validate_crcs=True, record_size_limit=max(size, 1))
        records = reader.records
        seen_gcrl = False
        while True:
            try:
                record = next(records)
            except StopIteration:
                return
            except EndOfFile:
                if not seen_gcrl:
                    raise ArchiveError(f"{path}: not a gcrl rollout archive (ends before any gcrl metadata)") from None
                report.cut_off = True  # a crash: what is in complete chunks has been read
                return
            except (McapError, ValueError, struct.error, RuntimeError, UnicodeDecodeError, MemoryError) as exc:
                what = "not an MCAP file" if "magic" in str(exc) else f"corrupted ({type(exc).__name__}: {exc})"
                raise ArchiveError(f"{path}: {what}; `gcrl recover` can salvage the chunks before the damage"
                                   if seen_gcrl else f"{path}: {what}") from None
            if isinstance(record, Metadata) and record.name == fmt.METADATA_NAME:
                seen_gcrl = True
                report.metadata = dict(record.metadata)
            elif isinstance(record, (Schema, Channel, Message)) and not seen_gcrl:
                raise ArchiveError(
                    f"{path}: an MCAP file, but not a gcrl rollout archive (no '{fmt.METADATA_NAME}' metadata "
                    "before its data; written by another tool?)")
            yield record


def _file_episodes(path: Path, images: bool | tuple[int, int, int], report: FileReport,
                   include_incomplete: bool) -> Iterator[_Builder]:
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[int, int, str, int]] = {}
    open_eps: dict[tuple[int, int], _Builder] = {}
    for record in _records(path, report):
        if isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel):
            parsed = fmt.parse_topic(record.topic)
            if parsed is not None:
                channels[record.id] = (*parsed, record.schema_id)
        elif isinstance(record, Message) and record.channel_id in channels:
            actor_id, env_id, name, schema_id = channels[record.channel_id]
            try:
                closed = _take(open_eps, str(path), actor_id, env_id, name, schemas.get(schema_id, ""), record,
                               images)
            except (ValueError, KeyError, TypeError) as exc:
                raise ArchiveError(f"{path}: a {name} message does not decode: {exc}") from None
            for b in closed:
                if b.summary is not None or include_incomplete:
                    report.episodes += 1
                    yield b
    if include_incomplete:
        yield from (b for b in open_eps.values() if b.steps)


def _take(open_eps: dict, path: str, actor_id: int, env_id: int, name: str, schema: str, msg: Message,
          images: bool | tuple[int, int, int]) -> list[_Builder]:
    """File one message under its episode; return the episodes it closes (finished or abandoned)."""
    b = open_eps.get((actor_id, env_id))
    if name == "step":  # the writer puts a step's step message before its images
        step = json.loads(msg.data)
        closed = []
        if b is None or b.key[3] != step["episode"]:
            if b is not None:
                closed.append(b)  # the env moved on without an event: that one was cut off
            b = open_eps[(actor_id, env_id)] = _Builder(path, actor_id, env_id, step["episode"])
        b.steps.append(step)
        return closed
    if name == "episode":
        pairs = decode_event(msg.data)
        summary = fmt.summary_from_metadata(pairs)
        closed = []
        if b is None or b.key[3] != summary.episode:
            if b is not None:
                closed.append(b)
            b = _Builder(path, actor_id, env_id, summary.episode)
        b.summary = summary
        b.final_proprio = json.loads(pairs.get("final_proprio", "[]"))
        b.detector_latency = float(pairs.get("mean_detector_latency_ms", "-1"))
        open_eps.pop((actor_id, env_id), None)
        return [*closed, b]
    if b is None:
        return []
    if name == "detections":
        b.boxes[msg.sequence] = decode_boxes(msg.data)
    elif name == fmt.REFUSAL_TOPIC:
        b.refusals.setdefault(msg.sequence, []).append(decode_event(msg.data).get("kind", "unknown"))
    elif images is True or images == (actor_id, env_id, b.key[3]):
        key = next((k for k, t in fmt.IMAGE_TOPICS.items() if t == name), None)
        if key is not None:
            b.images.setdefault(key, []).append(image_from_message(schema, msg.data))
    return []


def iter_files(path: str | Path, images: bool | tuple[int, int, int] = True, include_incomplete: bool = False,
               reports: list[FileReport] | None = None) -> Iterator[_Builder]:
    for file in archive_files(path):
        report = FileReport(path=str(file), metadata={})
        if reports is not None:
            reports.append(report)
        yield from _file_episodes(file, images, report, include_incomplete)


def iter_episodes(path: str | Path, images: bool | tuple[int, int, int] = True, include_incomplete: bool = False,
                  reports: list[FileReport] | None = None) -> Iterator[Episode]:
    """Every finished episode under ``path`` as arrays, file by file, in the order written.

    ``images=False`` skips decoding the images (fast; ``observations`` then holds only
    ``proprio``); ``images=(actor, env, episode)`` decodes that episode's only. ``include_incomplete`` also yields episodes cut off by a crash (their
    ``summary`` is None). ``reports``, if given, receives one FileReport per file read.
    """
    for b in iter_files(path, images, include_incomplete, reports):
        yield b.episode()


def load_episode(info: EpisodeInfo, include_incomplete: bool = False) -> Episode | None:
    """The episode ``info`` names, its images decoded (from its file, only that episode's); None if
    the file no longer holds it."""
    key = (info.actor_id, info.env_id, info.episode)
    return next((e for e in iter_episodes(info.path, images=key, include_incomplete=include_incomplete)
                 if (e.info.actor_id, e.info.env_id, e.info.episode) == key), None)


def read_infos(path: str | Path, include_incomplete: bool = False,
               reports: list[FileReport] | None = None) -> list[EpisodeInfo]:
    """Every episode's EpisodeInfo, without decoding images."""
    return [b.info() for b in iter_files(path, False, include_incomplete, reports)]

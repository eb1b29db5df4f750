"""``RolloutWriter``: what an actor process calls to archive its rollouts in MCAP.

Usage, in the actor's loop (one writer per actor process, for all its envs)::

    writer = RolloutWriter(f"{config.run_dir}/rollouts", config.run.id, actor_id,
                           to_dict(config), config.archive, evaluation=False)
    # every env step, after env.step(action) returned (obs_next, reward, term, trunc, info):
    writer.write_step(env_id, episode, step, obs,          # obs: the observation acted on
                      StepRecord(...),                      # action, reward, term/trunc, ...
                      boxes=reply.chosen_boxes(), box_labels=[prompt],
                      frame_size=(800, 800), detector_latency_ms=ms)
    # when the episode ends (terminated or truncated):
    writer.end_episode(summary, final_obs=obs_next)        # summary: EpisodeSummary
    writer.close()                                          # in a finally: finishes every file

- ``obs`` is the env's observation dict: ``rgb`` (3,H,W) uint8, ``goal_mask`` (1,H,W) uint8
  or ``goal_image`` (3,H,W) uint8, ``proprio`` float32 (stored in the step record).
- ``boxes``: the detector's boxes ``[x0, y0, x1, y1]`` in pixels of a ``frame_size``
  (H, W) frame; drawn over the camera image (rescaled) as ``foxglove.ImageAnnotations``.
  A missing or empty (0 x 0) ``frame_size`` means the camera's own pixels.
- ``refusals``: ``(kind, text)`` of each mask request that brought no mask since the last
  step (``protocol.messages.REFUSAL_KINDS``), one ``foxglove.Event`` each on
  ``{p}/mask_refusal``; the step's boxes are still those the policy acts on.
- ``episode`` is the env's own episode counter (0, 1, 2, ...), the same number as the
  summary's ``episode``; ``step`` counts from 0 within it. Sampling with
  ``ArchiveConfig.every_k_episodes = k`` keeps episodes with ``episode % k == 0``;
  ``only_eval`` keeps nothing unless the writer was made with ``evaluation=True``. Calls for
  an episode that is not kept return at once (``writer.keeps(episode)`` tells in advance,
  e.g. to skip rendering boxes for it).
- ``flush()`` waits until everything queued is written; ``steps_written``,
  ``episodes_written`` and ``files_written`` are there for the actor's Stats.
- Files go to ``directory/actor{a}-{train|eval}-{n:04d}.mcap``. A file holds whole episodes:
  once it has ``rotate_episodes`` finished episodes or ``rotate_mib`` MiB, new episodes go
  to the next file and the old one is finished when its last episode ends.
- Writing happens in the caller by default: about 0.5 ms of CPU a step at 224 px, 5.2% of a
  launched actor's step, 4.8% without chunk CRCs (docs/archive.md). ``background=True`` moves the
  encoding to a thread (the call copies the frames and queues them, 64 steps at most: a
  slow disk slows the actor, never drops steps; errors of the thread are raised by the
  next call): worth it where the actor has a free core, a little more CPU in total.
- The stream is flushed to the OS after every step, so a SIGKILL loses only the unfinished
  chunk (and, with the thread, the queued steps); ``gcrl recover`` rebuilds such a file.
  Every episode's end finishes the MCAP chunk in progress (``Writer.flush``), so an episode
  that ended is in finished chunks before the next one's first write: a SIGKILLed actor
  loses at most the episodes it was playing (with the thread: once the queue is written,
  ``flush()``). The cost is one chunk header and index per episode and compression
  restarting per episode (docs/archive.md has the measured overhead).

Layout, schemas and the step alignment convention: ``protocol/archive/format.py`` and
docs/archive.md.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import threading
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.Event_pb2 import Event
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from protocol.archive import format as fmt
from protocol.config import ArchiveConfig
from protocol.messages import EpisodeSummary, StepRecord

_COMPRESSION = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}
_QUEUE_STEPS = 64  # steps a SIGKILL can take beyond the open chunk; the thread keeps it near empty
_STEP_FIELDS = [f.name for f in fields(StepRecord)]


def project_version() -> str:
    try:
        from importlib.metadata import version

        return version("gcrl")
    except Exception:
        return "unknown"


def git_commit() -> str:
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def _plain(value: Any) -> Any:
    """numpy values an actor may leave in a StepRecord -> JSON-able Python values."""
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    raise TypeError(f"a StepRecord field holds a {type(value).__name__}, which JSON cannot store")


@dataclass
class _File:
    """One open MCAP file and the episodes it holds."""

    path: Path
    stream: Any
    mcap: Writer
    schemas: dict[str, int] = field(default_factory=dict)
    channels: dict[str, int] = field(default_factory=dict)
    in_flight: set[tuple[int, int]] = field(default_factory=set)
    episodes_done: int = 0

    def size(self) -> int:
        return self.stream.tell()


@dataclass
class _EnvState:
    episode: int
    file: _File
    first_ns: int
    latency_sum: float = 0.0
    latency_count: int = 0


class RolloutWriter:
    """Archives one actor's episodes to MCAP files; see the module docstring."""

    def __init__(self, directory: str | os.PathLike, run_id: str, actor_id: int, resolved_config: dict,
                 cfg: ArchiveConfig | None = None, *, evaluation: bool = False, background: bool = False):
        self.cfg = cfg or ArchiveConfig()
        self.directory = Path(directory)
        self.run_id, self.actor_id, self.evaluation = run_id, int(actor_id), evaluation
        self.active = self.cfg.enabled and (evaluation or not self.cfg.only_eval)
        self.files_written: list[Path] = []
        self.steps_written = 0
        self.episodes_written = 0
        self._config_json = json.dumps(resolved_config, sort_keys=True, default=str)
        self._version, self._commit = project_version(), git_commit()
        self._current: _File | None = None
        self._open: list[_File] = []
        self._envs: dict[int, _EnvState] = {}
        self._last_ns: dict[int, int] = {}
        self._annotations = fmt.BoxAnnotations()
        self._file_index = 0
        self._closed = False
        self._error: BaseException | None = None
        self._queue: queue.Queue | None = None
        self._thread: threading.Thread | None = None
        if self.active:
            self.directory.mkdir(parents=True, exist_ok=True)
        if self.active and background:
            self._queue = queue.Queue(maxsize=_QUEUE_STEPS)
            self._thread = threading.Thread(target=self._drain, name=f"archive-actor{actor_id}", daemon=True)
            self._thread.start()

    # ---- the API the actor calls -------------------------------------------------------

    def keeps(self, episode: int) -> bool:
        """Whether episodes numbered ``episode`` are archived under the sampling settings."""
        return self.active and episode % max(1, self.cfg.every_k_episodes) == 0

    def write_step(self, env_id: int, episode: int, step: int, obs: dict[str, np.ndarray], record: StepRecord,
                   boxes: np.ndarray | None = None, box_labels: list[str] | tuple = (),
                   frame_size: tuple[int, int] | None = None, detector_latency_ms: float | None = None,
                   refusals: list[tuple[str, str]] | tuple = ()) -> None:
        if not self.keeps(episode):
            return
        self._check_usable()
        ns = self._next_ns(env_id)
        images = {k: fmt.to_hwc(v) for k, v in obs.items() if k in fmt.IMAGE_TOPICS}
        boxes = None if boxes is None else np.array(boxes, dtype=np.float32).reshape(-1, 4)
        self._submit(self._write_step, env_id, episode, step, ns, images, record, boxes, list(box_labels),
                     frame_size, detector_latency_ms, [(str(k), str(t)) for k, t in refusals])

    def end_episode(self, summary: EpisodeSummary, final_obs: dict[str, np.ndarray] | None = None) -> None:
        if not self.keeps(summary.episode):
            return
        self._check_usable()
        final_obs = final_obs or {}
        ns = self._next_ns(summary.env_id)
        images = {k: fmt.to_hwc(v) for k, v in final_obs.items() if k in fmt.IMAGE_TOPICS}
        proprio = np.asarray(final_obs.get("proprio", []), dtype=np.float32).ravel().tolist()
        self._submit(self._end_episode, summary, ns, images, proprio)

    def flush(self) -> None:
        """Wait until every queued step is written and pushed to the OS."""
        if self._queue is not None and not self._closed:
            self._queue.join()
        self._raise_thread_error()

    def close(self) -> None:
        """Write what is queued and finish every file (episodes still running stay without event)."""
        if self._closed:
            return
        if self._queue is not None and self._thread is not None:
            self._queue.put(None)
            self._thread.join()
        self._closed = True
        for f in list(self._open):
            self._finish(f)
        self._raise_thread_error()

    def __enter__(self) -> RolloutWriter:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---- plumbing ----------------------------------------------------------------------

    def _check_usable(self) -> None:
        if self._closed:
            raise RuntimeError("RolloutWriter is closed")
        self._raise_thread_error()

    def _raise_thread_error(self) -> None:
        if self._error is not None:
            error, self._error = self._error, None
            raise RuntimeError(f"the archive writer thread failed: {error}") from error

    def _next_ns(self, env_id: int) -> int:
        # One log time per step, strictly increasing per env even if the clock stalls.
        ns = max(time.time_ns(), self._last_ns.get(env_id, 0) + 1)
        self._last_ns[env_id] = ns
        return ns

    def _submit(self, fn: Any, *args: Any) -> None:
        if self._queue is None:
            fn(*args)
        else:
            self._queue.put((fn, args))

    def _drain(self) -> None:
        assert self._queue is not None
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self._error is None:
                    fn, args = item
                    fn(*args)
            except BaseException as exc:  # reported to the actor by its next call
                self._error = exc
            finally:
                self._queue.task_done()

    def _open_file(self) -> _File:
        tag = "eval" if self.evaluation else "train"
        while True:
            path = self.directory / f"actor{self.actor_id}-{tag}-{self._file_index:04d}.mcap"
            self._file_index += 1
            try:
                stream = open(path, "xb")  # never overwrite a restarted actor's earlier files
                break
            except FileExistsError:
                continue
        writer = Writer(stream, chunk_size=self.cfg.chunk_kib * 1024,
                        compression=_COMPRESSION[self.cfg.compression], enable_crcs=self.cfg.chunk_crc)
        writer.start(profile="", library=f"gcrl {self._version}")
        writer.add_metadata(fmt.METADATA_NAME, {
            "format_version": fmt.FORMAT_VERSION, "run_id": self.run_id, "actor_id": str(self.actor_id),
            "evaluation": json.dumps(self.evaluation), "project_version": self._version,
            "git_commit": self._commit, "image_encoding": self.cfg.image_encoding,
            "step_alignment": fmt.STEP_ALIGNMENT, "resolved_config": self._config_json,
            "created_unix_s": f"{time.time():.3f}",
        })
        stream.flush()
        f = _File(path=path, stream=stream, mcap=writer)
        self._open.append(f)
        self.files_written.append(path)
        return f

    def _finish(self, f: _File) -> None:
        f.mcap.finish()
        f.stream.close()
        self._open.remove(f)
        if self._current is f:
            self._current = None

    def _full(self, f: _File) -> bool:
        return f.episodes_done >= self.cfg.rotate_episodes or f.size() >= self.cfg.rotate_mib * 2**20

    def _channel(self, f: _File, env_id: int, name: str, schema: str) -> int:
        t = fmt.topic(self.actor_id, env_id, name)
        if t not in f.channels:
            if schema not in f.schemas:
                if schema == fmt.STEP_SCHEMA_NAME:
                    f.schemas[schema] = f.mcap.register_schema(schema, "jsonschema", fmt.step_json_schema())
                else:
                    cls = {"foxglove.CompressedImage": CompressedImage, "foxglove.RawImage": RawImage,
                           "foxglove.ImageAnnotations": ImageAnnotations, "foxglove.Event": Event}[schema]
                    data = build_file_descriptor_set(cls).SerializeToString()
                    f.schemas[schema] = f.mcap.register_schema(schema, "protobuf", data)
            encoding = "json" if schema == fmt.STEP_SCHEMA_NAME else "protobuf"
            f.channels[t] = f.mcap.register_channel(t, encoding, f.schemas[schema])
        return f.channels[t]

    def _file_for(self, env_id: int, episode: int, ns: int) -> _EnvState:
        state = self._envs.get(env_id)
        if state is not None and state.episode == episode:
            return state
        if state is not None:  # the env moved on without end_episode: that episode stays cut off
            self._release(state.file, (env_id, state.episode))
        if self._current is not None and self._full(self._current):
            self._retire_current()
        if self._current is None:
            self._current = self._open_file()
        self._current.in_flight.add((env_id, episode))
        state = _EnvState(episode=episode, file=self._current, first_ns=ns)
        self._envs[env_id] = state
        return state

    def _retire_current(self) -> None:
        f, self._current = self._current, None
        if f is not None and not f.in_flight:
            self._finish(f)

    def _release(self, f: _File, key: tuple[int, int]) -> None:
        f.in_flight.discard(key)
        if f is not self._current and not f.in_flight and f in self._open:
            self._finish(f)

    def _write_images(self, f: _File, env_id: int, images: dict[str, np.ndarray], ns: int, seq: int) -> None:
        frame_id = fmt.topic(self.actor_id, env_id, "camera")[1:]
        for key, image in images.items():
            schema, data = fmt.image_message(image, self.cfg.image_encoding, ns, frame_id)
            f.mcap.add_message(self._channel(f, env_id, fmt.IMAGE_TOPICS[key], schema), log_time=ns,
                               data=data, publish_time=ns, sequence=seq)

    def _write_step(self, env_id: int, episode: int, step: int, ns: int, images: dict[str, np.ndarray],
                    record: StepRecord, boxes: np.ndarray | None, labels: list[str],
                    frame_size: tuple[int, int] | None, latency_ms: float | None,
                    refusals: list[tuple[str, str]]) -> None:
        state = self._file_for(env_id, episode, ns)
        f = state.file
        # The step message goes first: a reader streaming the file meets the episode number
        # before the step's images.
        if latency_ms is not None:
            state.latency_sum += float(latency_ms)
            state.latency_count += 1
        payload = {name: getattr(record, name) for name in _STEP_FIELDS}  # flat: no deep copy as asdict
        payload["detector_latency_ms"] = float(latency_ms) if latency_ms is not None else -1.0
        f.mcap.add_message(self._channel(f, env_id, "step", fmt.STEP_SCHEMA_NAME), log_time=ns,
                           data=json.dumps(payload, default=_plain).encode(), publish_time=ns, sequence=step)
        self._write_images(f, env_id, images, ns, step)
        for kind, text in refusals:
            f.mcap.add_message(self._channel(f, env_id, fmt.REFUSAL_TOPIC, "foxglove.Event"), log_time=ns,
                               data=fmt.refusal_message(kind, text, step, ns), publish_time=ns, sequence=step)
        if boxes is not None:
            cam = images.get("rgb")
            scale = fmt.box_scale(cam.shape[:2] if cam is not None else None, frame_size)
            f.mcap.add_message(self._channel(f, env_id, "detections", "foxglove.ImageAnnotations"), log_time=ns,
                               data=self._annotations.message(boxes, labels, scale, ns), publish_time=ns, sequence=step)
        f.stream.flush()  # completed chunks reach the OS now: a SIGKILL cannot take them
        self.steps_written += 1

    def _end_episode(self, summary: EpisodeSummary, ns: int, images: dict[str, np.ndarray],
                     final_proprio: list[float]) -> None:
        state = self._envs.get(summary.env_id)
        if state is None or state.episode != summary.episode:
            state = self._file_for(summary.env_id, summary.episode, ns)  # an episode with no step written
        f = state.file
        self._write_images(f, summary.env_id, images, ns, summary.length)
        pairs = fmt.summary_to_metadata(summary)
        pairs["final_proprio"] = json.dumps(final_proprio)
        mean_latency = state.latency_sum / state.latency_count if state.latency_count else -1.0
        pairs["mean_detector_latency_ms"] = f"{mean_latency:.3f}"
        event = Event(start_time=fmt.stamp(state.first_ns), end_time=fmt.stamp(ns),
                      metadata=[KeyValuePair(key=k, value=v) for k, v in pairs.items()])
        f.mcap.add_message(self._channel(f, summary.env_id, "episode", "foxglove.Event"), log_time=ns,
                           data=event.SerializeToString(), publish_time=ns, sequence=summary.episode)
        # The episode's last messages go into a finished chunk now (and to the OS): a kill
        # from here on cannot take the episode, only what is written after it.
        f.mcap.flush()
        del self._envs[summary.env_id]
        f.episodes_done += 1
        self.episodes_written += 1
        if f is self._current and self._full(f):
            self._current = None
        self._release(f, (summary.env_id, summary.episode))

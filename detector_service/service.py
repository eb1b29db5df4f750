"""``gcrl detector``: the batched detector service.

Three threads, none of which answers inside a Zenoh callback:

* Zenoh's callback only appends each query, with its arrival time, to an inbox;
* the intake thread decodes it, refuses malformed ones ('bad_request') and, when the
  bounded queue is full, refuses it ('overloaded'); the rest go to the :class:`Batcher`;
* the batch worker takes a batch (``max_batch``, or ``max_wait_ms`` after its oldest
  request arrived, or with ``gather`` as soon as every env expected has a request queued:
  ``batcher.py``), refuses requests older than ``deadline_ms`` ('deadline'), runs one
  backend call and answers every query with a :class:`MaskReply`.

A query carries one encoded :class:`MaskRequest`, or several (``protocol.codec.frame_batch``:
an actor's requests for all its envs in one query). A batch gets one reply, a batch of the
:class:`MaskReply` of each of its requests in order, once every one of them is answered or
refused (:class:`QueryAnswer`); a batch that does not decode gets a single refusal.

The main thread is the role harness's loop (``protocol/role.py``): :class:`DetectorRole`
publishes :class:`Stats` every ``detector.stats_interval_s`` (and logs them) until SIGINT /
SIGTERM or a ``Control(command="stop")`` on the run's control key; it withdraws its
liveliness token before it stops serving, so clients turn to another replica at once.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
import typing
from collections import Counter
from typing import Any

import numpy as np

from detector_service.backends import Refusal
from protocol import keys
from protocol.codec import ProtocolError, frame_batch, is_batch, split_batch
from protocol.config import SystemConfig
from protocol.config_loading import ConfigError, add_config_arguments, config_from_args
from protocol.exit_status import EXIT_CONFIG
from protocol.messages import MaskReply, MaskRequest
from protocol.metric_names import Detector as D
from protocol.role import RoleHarness, setup_logging
from protocol.session import declare_queryable
from protocol.stall_watch import StallWatch

log = logging.getLogger("gcrl.detector")
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64)  # histogram bucket b holds sizes in [b, next b)


def add_arguments(parser: Any) -> None:
    add_config_arguments(parser, connect=True)
    parser.add_argument("--name", default="detector", help="service name in stats and liveliness keys")
    parser.add_argument("--check", action="store_true",
                        help="only load the configured backend and say whether it works (exit 0) or exactly "
                             f"which file or package is missing (exit {EXIT_CONFIG}); serves nothing")


def run(args: Any) -> int:
    config = config_from_args(SystemConfig, args)
    if args.check:
        return check(config)
    return main(config, name=args.name)


def load_backend(config: SystemConfig) -> Any:
    """The configured backend, loaded; ConfigError saying what to set or install when it cannot be.

    The one check both the service and ``gcrl detector --check`` make (and so ``gcrl launch``,
    which starts the detector before any actor and stops at once when it cannot load)."""
    from detector_service.backends import build_backend

    try:
        return build_backend(config.detector)
    except ConfigError as exc:
        raise ConfigError(f"cannot start the {config.detector.backend} backend: {exc}") from exc
    except (FileNotFoundError, ImportError, RuntimeError, ValueError) as exc:
        hint = (f" (install it: pip install {exc.name})" if isinstance(exc, ImportError) and exc.name else "")
        raise ConfigError(f"cannot start the {config.detector.backend} backend: {exc}{hint}") from exc


def check(config: SystemConfig) -> int:
    """``gcrl detector --check``: load the backend once, close it, say so."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    started = time.monotonic()
    backend = load_backend(config)
    try:
        name = getattr(backend, "name", config.detector.backend)
    finally:
        backend.close()
    where = f" from {config.detector.model_dir}" if config.detector.model_dir else ""
    print(f"detector backend {name!r} loads{where} ({time.monotonic() - started:.1f} s): ok")
    return 0


class ServiceStats:
    """Counters for one stats interval, plus running totals; safe across threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.totals: Counter[str] = Counter()
        self._reset(time.monotonic())

    def _reset(self, now: float) -> None:
        self.since = now
        self.served = 0
        self.batches: list[int] = []
        self.latencies_ms: list[float] = []
        self.errors: Counter[str] = Counter()

    def batch(self, size: int, latencies_ms: list[float]) -> None:
        with self.lock:
            self.served += size
            self.batches.append(size)
            self.latencies_ms.extend(latencies_ms)
            self.totals[D.SERVED] += size
            self.totals[D.BATCHES] += 1

    def error(self, kind: str) -> None:
        with self.lock:
            self.errors[kind] += 1
            self.totals[D.errors(kind)] += 1

    def snapshot(self, queue_depth: int) -> dict[str, float]:
        """Figures since the last snapshot, then start a new interval."""
        with self.lock:
            now = time.monotonic()
            elapsed = max(now - self.since, 1e-9)
            figures: dict[str, float] = {
                D.REQUESTS_PER_S: self.served / elapsed,
                D.SERVED: float(self.served),
                D.BATCHES: float(len(self.batches)),
                D.BATCH_MEAN: float(np.mean(self.batches)) if self.batches else 0.0,
                D.QUEUE_DEPTH: float(queue_depth),
                D.ERRORS: float(sum(self.errors[kind] for kind in D.ERROR_KINDS)),
            }
            for lo, hi in zip(BATCH_BUCKETS, BATCH_BUCKETS[1:] + (10**9,)):
                label = f"{lo}" if hi == lo + 1 else f"{lo}_{hi - 1}" if hi < 10**9 else f"{lo}_up"
                figures[D.batch_hist(label)] = float(sum(lo <= b < hi for b in self.batches))
            for q in (50, 95, 99):
                value = float(np.percentile(self.latencies_ms, q)) if self.latencies_ms else 0.0
                figures[D.latency(q)] = value
            for kind in D.ERROR_KINDS:
                figures[D.errors(kind)] = float(self.errors[kind])
            for name, value in self.totals.items():
                figures[D.total(name)] = float(value)
            self._reset(now)
            return figures


def describe(figures: dict[str, float]) -> str:
    """The log line of one interval: rate, batch, queue, latency, refusals by kind."""
    errors = {kind: int(figures[D.errors(kind)]) for kind in D.ERROR_KINDS if figures.get(D.errors(kind))}
    return (
        f"{figures[D.REQUESTS_PER_S]:.1f} req/s, mean batch {figures[D.BATCH_MEAN]:.2f}, "
        f"queue {int(figures[D.QUEUE_DEPTH])}, latency p50 {figures[D.LATENCY_P50_MS]:.1f} / "
        f"p95 {figures[D.LATENCY_P95_MS]:.1f} / p99 {figures[D.LATENCY_P99_MS]:.1f} ms"
        + (f", errors {errors}" if errors else "")
    )


class QueryAnswer:
    """The one reply a query gets: the answers to its requests (one, or a batch), sent when the
    last of them is in. Requests of one query may be answered by different threads (a refusal
    at intake, a batch, the shutdown), hence the lock."""

    def __init__(self, query: Any, size: int, batched: bool) -> None:
        self.query, self.batched = query, batched
        self.replies: list[bytes | None] = [None] * size
        self.missing = size
        self._lock = threading.Lock()

    def fill(self, index: int, reply: bytes) -> bytes | None:
        """Record request ``index``'s encoded reply. -> the query's payload once it is complete."""
        with self._lock:
            if self.replies[index] is not None:
                return None  # answered already: the query's one reply is sent once
            self.replies[index] = reply
            self.missing -= 1
            if self.missing:
                return None
        replies = typing.cast(list[bytes], self.replies)
        return frame_batch(replies) if self.batched else replies[0]


class DetectorService:
    """The queryable, the intake thread and the batch worker; ``stop()`` ends all three."""

    def __init__(self, session: Any, config: SystemConfig, backend: Any, name: str = "detector"):
        from detector_service.batcher import Batcher

        det = config.detector
        self.session = session
        self.key = keys.mask_requests(config.run.id, name)  # its own key: clients spread requests over replicas
        self.run_id = config.run.id
        self.backend = backend
        self.stats = ServiceStats()
        self.batcher = Batcher(
            det.max_batch, det.max_wait_ms / 1000.0, det.queue_size, deadline_s=det.deadline_ms / 1000.0,
            gather=det.gather,
        )
        self.inbox: queue.SimpleQueue[tuple[Any, float] | None] = queue.SimpleQueue()
        self.queryable: Any = None
        self.threads = [
            threading.Thread(target=self._intake_loop, name="detector-intake", daemon=True),
            threading.Thread(target=self._batch_loop, name="detector-batches", daemon=True),
        ]
        self.batch_watch: StallWatch | None = None  # the role's, once it has one

    def start(self) -> None:
        for thread in self.threads:
            thread.start()
        # The callback must not call Zenoh: it only hands the query to the intake thread.
        self.queryable = declare_queryable(self.session, self.key, lambda query: self.inbox.put((query, time.monotonic())))

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.queryable is not None:
            self.queryable.undeclare()
            self.queryable = None
        self.inbox.put(None)
        self.threads[0].join(timeout_s)
        for pending in self.batcher.close():
            self._refuse(pending.item[0], pending.item[1], "shutdown", "the detector service is stopping")
        self.threads[1].join(timeout_s)
        while True:  # queries that arrived after the intake thread ended
            try:
                entry = self.inbox.get_nowait()
            except queue.Empty:
                break
            if entry is not None:
                self._refuse_query(entry[0], "shutdown", "the detector service is stopping")

    def _intake_loop(self) -> None:
        while True:
            entry = self.inbox.get()
            if entry is None:
                return
            query, arrived = entry
            try:
                payload = query.payload
                if payload is None:
                    raise ProtocolError("the query carries no payload; send an encoded MaskRequest")
                data = payload.to_bytes()
                batched = is_batch(data)
                requests = [MaskRequest.decode(part) for part in split_batch(data)] if batched else \
                    [MaskRequest.decode(data)]
            except ProtocolError as exc:
                self._refuse_query(query, "bad_request", f"malformed MaskRequest: {exc}")
                continue
            answer = QueryAnswer(query, len(requests), batched)
            for index, request in enumerate(requests):
                slot = (answer, index)
                if not self.batcher.put((slot, request), arrived, source=(request.actor_id, request.env_id)):
                    self._refuse(
                        slot, request, "overloaded",
                        f"the detector queue is full ({self.batcher.capacity} requests); retry later",
                    )

    def _batch_loop(self) -> None:
        while not self.batcher.closed:
            if self.batch_watch is not None:
                self.batch_watch.came_round()
            batch = self.batcher.take(timeout_s=0.25)
            now = time.monotonic()
            for pending in batch.expired:
                slot, request = pending.item
                waited = (now - pending.arrived_s) * 1000
                self._refuse(
                    slot, request, "deadline",
                    f"request waited {waited:.0f} ms in the queue, past detector.deadline_ms",
                )
            if batch.ready:
                self._run_batch(batch.ready)

    def _run_batch(self, ready: list[Any]) -> None:
        requests = [p.item[1] for p in ready]
        started = time.monotonic()
        try:
            detections = self.backend.detect(requests)
            if len(detections) != len(requests):
                raise RuntimeError(f"backend returned {len(detections)} detections for {len(requests)} requests")
        except Refusal as exc:  # the backend chose how to refuse: no traceback, it is no failure
            for pending in ready:
                self._refuse(pending.item[0], pending.item[1], exc.kind, str(exc))
            return
        except Exception as exc:  # a backend failure fails this batch, never the service
            log.exception("backend %s failed on a batch of %d", self.backend.name, len(requests))
            for pending in ready:
                self._refuse(pending.item[0], pending.item[1], "backend", f"{type(exc).__name__}: {exc}")
            return
        inference_ms = (time.monotonic() - started) * 1000
        if self.batch_watch is not None:
            self.batch_watch.expect(inference_ms / 1000)  # slow is not stalled
        # Encode every reply before sending any: the answers then leave together, the
        # clients' next requests arrive close together and fill the next batch.
        replies = []
        for pending, request, det in zip(ready, requests, detections):
            reply = MaskReply(
                request_id=request.request_id, ok=True, env_id=request.env_id, actor_id=request.actor_id,
                frame_size=[int(request.frame.shape[0]), int(request.frame.shape[1])],
                boxes=np.asarray(det.boxes, np.float32).reshape(-1, 4),
                scores=np.asarray(det.scores, np.float32).reshape(-1),
                labels=list(det.labels), chosen=list(det.chosen), backend=self.backend.name,
                queue_ms=(started - pending.arrived_s) * 1000, inference_ms=inference_ms,
                batch_size=len(requests),
            )
            replies.append(reply.encode())
        latencies = []
        for pending, payload in zip(ready, replies):
            self._answer(pending.item[0], payload)
            latencies.append((time.monotonic() - pending.arrived_s) * 1000)
        self.stats.batch(len(requests), latencies)

    def _refuse(self, slot: tuple[QueryAnswer, int], request: MaskRequest, kind: str, text: str) -> None:
        self.stats.error(kind)
        reply = MaskReply(
            request_id=request.request_id, ok=False, env_id=request.env_id, actor_id=request.actor_id,
            error_kind=kind, error=text, backend=self.backend.name,
        )
        self._answer(slot, reply.encode())

    def _refuse_query(self, query: Any, kind: str, text: str) -> None:
        """One refusal for a whole query whose requests could not be read (-1 ids: the client knows its own)."""
        self.stats.error(kind)
        reply = MaskReply(request_id=-1, ok=False, env_id=-1, actor_id=-1, error_kind=kind, error=text,
                          backend=self.backend.name)
        self._send(query, reply.encode())

    def _answer(self, slot: tuple[QueryAnswer, int], reply: bytes) -> None:
        answer, index = slot
        payload = answer.fill(index, reply)
        if payload is not None:
            self._send(answer.query, payload)

    def _send(self, query: Any, payload: bytes) -> None:
        try:
            query.reply(query.key_expr, payload)
        except Exception as exc:  # the querier may have timed out and gone away
            log.debug("could not reply to a query: %s", exc)
        finally:
            query.drop()  # finalise now, so the querier's get() completes at once


class DetectorRole:
    """The service as a role (``protocol.role.Role``): its work runs in the service's threads,
    so a step only waits; each stats interval's figures are counted since the last Stats."""

    role, loop, withdraw_before_close = "detector", "stats loop", True
    STEP_S = 0.25  # how soon the loop sees a stop or its stats time

    def __init__(self, config: SystemConfig, backend: Any, name: str = "detector") -> None:
        self.config, self.backend, self.name = config, backend, name
        self.stats_interval_s = config.detector.stats_interval_s
        self.state = "starting"

    def setup(self, harness: RoleHarness) -> None:
        self.harness = harness
        self.service = DetectorService(harness.session, self.config, self.backend, self.name)
        self.service.batch_watch = harness.watch_loop("batch loop", self.service.threads[1])
        self.service.start()
        harness.declare_alive()
        self.state = "serving"
        log.info("detector %r serving %s with backend %s", self.name, self.service.key, self.backend.name)
        return None

    def step(self) -> None:
        self.harness.stop.wait(self.STEP_S)
        return None

    def status(self) -> str:
        return self.state

    def figures(self) -> dict[str, float]:
        """The interval's figures since the last call (logged too), then a new interval."""
        figures = self.service.stats.snapshot(len(self.service.batcher))
        log.info("%s", describe(figures))
        return figures

    def close(self) -> None:
        log.info("detector %r stopping", self.name)
        self.state = "stopped"
        self.service.stop()


def main(config: SystemConfig, stop_event: threading.Event | None = None, **options: Any) -> int:
    """Serve mask requests until SIGINT / SIGTERM, a stop Control, or ``stop_event``;
    ``options`` are :class:`DetectorRole`'s (``name``).

    ConfigError when the backend cannot load (see :func:`load_backend`): before any session."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    setup_logging(config.run.log_level)
    try:
        backend = load_backend(config)
    except ConfigError as exc:  # the caller (CLI or launcher) prints it and exits EXIT_CONFIG, no retry
        log.error("%s", exc)
        raise
    try:
        work = DetectorRole(config, backend, **options)
        return RoleHarness(config, work.role, work.name, stop_event=stop_event, log=log).run(work)
    finally:
        backend.close()

"""``refusing``: fault injection, to see how a setup lives with a detector that says no.

Each batch is refused with probability ``detector.refuse_prob`` (its own random stream,
seeded by ``detector.seed``); the batches it lets through get the oracle's ground-truth
boxes. ``detector.refuse_kind`` says how a refused batch is answered:

- ``backend``: ``detect`` raises, exactly as a crashing model would (the service logs
  the traceback and answers every request of the batch with 'backend');
- ``bad_request``, ``deadline``, ``overloaded``, ``shutdown``: the service answers each
  request with that kind (a :class:`~detector_service.backends.Refusal`), as it does
  for a malformed request, one queued too long, a full queue, or a service stopping;
- ``never_answer``: the batch is held until the service stops, so the actors' requests
  time out ('timeout'): a hung model. The service's batch worker hangs with it.

Try it on a run: ``gcrl launch deploy/configs/smoke.toml --set detector.backend='refusing'
--set detector.refuse_kind='deadline' --set detector.refuse_prob=0.5``; the actors count
``mask_error/deadline`` (live view: *refused*), archive each refusal and never stop.
"""

from __future__ import annotations

import threading

import numpy as np

from detector_service.backends import Detection, Refusal
from detector_service.backends.oracle import oracle_detection
from protocol.config import DetectorConfig
from protocol.messages import MaskRequest


class RefusingBackend:
    name = "refusing"

    def __init__(self, config: DetectorConfig) -> None:
        self.kind = config.refuse_kind
        self.prob = config.refuse_prob
        self.rng = np.random.default_rng([config.seed, 0x7EF5])
        self.closed = threading.Event()
        self.refused = 0

    def detect(self, batch: list[MaskRequest]) -> list[Detection]:
        if self.rng.random() >= self.prob:
            return [oracle_detection(request) for request in batch]
        self.refused += 1
        if self.kind == "never_answer":
            self.closed.wait()  # until close(): the queries stay unanswered and time out
            raise Refusal("shutdown", "the refusing backend was closed while holding this batch")
        text = f"refusing backend: refused batch {self.refused} of {len(batch)} (detector.refuse_kind = {self.kind!r})"
        if self.kind == "backend":
            raise RuntimeError(text)
        raise Refusal(self.kind, text)

    def close(self) -> None:
        self.closed.set()


def build_refusing(config: DetectorConfig) -> RefusingBackend:
    return RefusingBackend(config)

"""Where an actor's actions come from: its own forward, or the inference service's.

The actor's loop calls ``act(batch, deterministic)`` on one of these and gets ``(actions,
log_probs, values, version)``: ``version`` is the policy version that produced them, which the
actor records on each transition.

- :class:`LocalPolicy` (``actors.inference = "local"``): the actor's policy, whose weights
  its learner link keeps current.
- :class:`InferenceClient` (``"service"``): one :class:`ActRequest` per step for all the
  actor's envs, to one live inference service (by the actor's id among the live ones, so
  the actors spread over replicas), and the step waits for its :class:`ActReply`. No answer
  within ``actors.inference_timeout_s`` (a service gone, hung, or none up) is never a silent
  hang: the actor logs it, its status says ``waiting for the inference service: ...`` while
  it lasts (its stats go on, the loop reads as busy, not stalled), and it asks again, to
  whichever service is alive, until one answers or the actor is stopped.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from protocol import keys
from protocol.codec import ProtocolError
from protocol.messages import ActReply, ActRequest
from protocol.metric_names import Actor as A
from protocol.session import LiveTokens
from protocol.session import get as session_get

log = logging.getLogger("gcrl.actor")
Answer = tuple[np.ndarray, np.ndarray, np.ndarray, int]
NO_SERVICE_RETRY_S = 0.5  # with no service up a get ends at once: ask again this often


def latency_figures(latencies_ms: deque[float]) -> dict[str, float]:
    """Median and p95 of the latest answers' latencies: a step's wait for its actions."""
    latencies = list(latencies_ms)
    return {A.INFERENCE_LATENCY_P50_MS: float(np.percentile(latencies, 50)) if latencies else 0.0,
            A.INFERENCE_LATENCY_P95_MS: float(np.percentile(latencies, 95)) if latencies else 0.0}


class LocalPolicy:
    """The actor's own forward; ``version()`` is its learner link's. Its latency figures are the
    forward's wall time, to set beside a service's round trip."""

    waiting = ""

    def __init__(self, policy: Any, version: Callable[[], int]) -> None:
        self.policy, self.version = policy, version
        self.latencies_ms: deque[float] = deque(maxlen=2000)

    def act(self, batch: dict[str, np.ndarray], deterministic: bool) -> Answer | None:
        started = time.perf_counter()
        actions, log_probs, values = self.policy.act(batch, deterministic=deterministic)
        self.latencies_ms.append((time.perf_counter() - started) * 1000)
        return actions, log_probs, values, self.version()

    def figures(self) -> dict[str, float]:
        return latency_figures(self.latencies_ms)

    def close(self) -> None:
        pass


class InferenceClient:
    def __init__(self, session: Any, run_id: str, actor_id: int, name: str, timeout_s: float,
                 stop: threading.Event, busy: Callable[[], Any]) -> None:
        """``busy()``: a context manager in which the actor's stats go on and its loop reads as
        busy (``RoleHarness.stats_while_busy``), entered while it waits past a timeout."""
        self.session, self.run_id, self.actor_id, self.name = session, run_id, actor_id, name
        self.timeout_s, self.stop, self.busy = timeout_s, stop, busy
        self.services = LiveTokens(session, keys.liveliness(run_id, "inference", "*"))
        self.waiting = ""  # what the actor's status says while no answer comes
        self.answers = self.retries = 0
        self.latencies_ms: deque[float] = deque(maxlen=2000)
        self._request_id = 0

    def replica(self) -> str:
        """The live service this actor asks (spread by actor id), or '*' before any is seen."""
        names = sorted(keys.parse_liveliness(name)[1] for name in list(self.services.names))
        return names[self.actor_id % len(names)] if names else "*"

    def wait_for_service(self, on_wait: Callable[[float], None], timeout_s: float = 600.0) -> bool:
        """Until an inference service's token is seen (it holds weights and serves) or the stop."""
        start = time.monotonic()
        while not self.services and not self.stop.is_set() and time.monotonic() - start < timeout_s:
            on_wait(time.monotonic() - start)
            self.stop.wait(0.5)
        return bool(self.services)

    def act(self, batch: dict[str, np.ndarray], deterministic: bool) -> Answer | None:
        """Actions for ``batch`` from a service; asks again past each timeout; None once stopped."""
        answer, why = self._ask(batch, deterministic)
        if answer is not None:
            return answer
        began = time.monotonic()
        with self.busy():
            while answer is None and not self.stop.is_set():
                self.retries += 1
                self.waiting = (f"waiting for the inference service: {why} "
                                f"({time.monotonic() - began + self.timeout_s:.0f} s, {self.retries} asks)")
                if self.retries <= 10 or self.retries % 100 == 0:
                    log.warning("%s %s; asking again", self.name, self.waiting)
                if why.startswith("no inference service"):
                    self.stop.wait(NO_SERVICE_RETRY_S)
                answer, why = self._ask(batch, deterministic)
        if answer is not None:
            log.info("%s: the inference service (%s) answers again after %.1f s", self.name, self.replica(),
                     time.monotonic() - began + self.timeout_s)
        self.waiting = ""
        return answer

    def _ask(self, batch: dict[str, np.ndarray], deterministic: bool) -> tuple[Answer | None, str]:
        """One request and its wait: (the answer, '') or (None, why none came)."""
        self._request_id += 1
        request = ActRequest(run_id=self.run_id, actor_id=self.actor_id, request_id=self._request_id,
                             deterministic=deterministic, obs=batch)
        replica = self.replica()
        got: list[Any] = []
        done = threading.Event()

        def on_reply(reply: Any) -> None:  # Zenoh's thread: record only
            if reply.ok is not None and not got:
                got.append(reply.ok.payload.to_bytes())

        sent = time.monotonic()
        session_get(self.session, keys.inference_requests(self.run_id, replica), on_reply, done.set,
                    payload=request.encode(), timeout=self.timeout_s)
        if not done.wait(self.timeout_s + 1.0) or not got:
            if not got and done.is_set() and time.monotonic() - sent < self.timeout_s:
                return None, f"no inference service answers on {keys.inference_requests(self.run_id, replica)}"
            return None, f"no answer from {replica} within {self.timeout_s:g} s"
        try:
            reply = ActReply.decode(got[0])
        except ProtocolError as exc:
            return None, f"its answer does not decode: {exc}"
        if not reply.ok:
            return None, f"{replica} refused: {reply.error_kind}: {reply.error}"
        if reply.request_id != request.request_id or len(reply.actions) != len(next(iter(batch.values()))):
            return None, f"{replica} answered another request ({reply.request_id}, {len(reply.actions)} actions)"
        self.answers += 1
        self.latencies_ms.append((time.monotonic() - sent) * 1000)
        return (reply.actions, reply.log_probs, reply.values, reply.policy_version), ""

    def figures(self) -> dict[str, float]:
        return {A.INFERENCE_ANSWERS: float(self.answers), A.INFERENCE_RETRIES: float(self.retries),
                A.INFERENCE_SERVICES_ALIVE: float(len(self.services)), **latency_figures(self.latencies_ms)}

    def close(self) -> None:
        self.services.undeclare()

"""``gcrl inference``: shared policy inference for the actors (``actors.inference = "service"``).

SEED RL's central inference (Espeholt et al., 2020) and Sample Factory's policy workers: the
actors step their envs and send each step's observations here, one :class:`ActRequest` per
actor step (all its envs); this service gathers the requests of every actor into one forward
of the current policy and answers each with an :class:`ActReply` (actions, log-probs, values
and the policy version that ran). On a GPU box the forward runs on the GPU
(``inference.device``), once for every actor, instead of in each actor.

Two threads besides the harness's loop, neither of which answers inside a Zenoh callback:
Zenoh's callback only appends each query, with its arrival time, to an inbox; the batch
worker takes the first request, then more until ``inference.max_batch`` observations are in,
``inference.max_wait_ms`` has passed since the first, or every actor seen in either of the
last two batches has a request in (waiting longer could add nobody); it swaps in newer
weights between batches (it alone touches the policy), runs the forward and answers.

The weights come from the learner as the actors' do (``protocol/weights_follow.py``); the
service declares its liveliness token once it holds the first, so an actor never asks one
that has nothing to act with, and withdraws it before it stops serving.
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol import keys
from protocol.codec import ProtocolError
from protocol.config import SystemConfig
from protocol.config_loading import add_config_arguments, config_from_args
from protocol.messages import ActReply, ActRequest
from protocol.metric_names import Inference as I
from protocol.role import RoleHarness, setup_logging
from protocol.session import declare_queryable

log = logging.getLogger("gcrl.inference")
FORGET_AFTER = 2  # batches in a row an actor may be missing from before the batcher stops waiting for it


@dataclass
class Pending:
    query: Any
    arrived_s: float
    request: ActRequest

    @property
    def observations(self) -> int:
        return len(next(iter(self.request.obs.values())))


class Gatherer:
    """When a batch goes: at ``max_batch`` observations, ``max_wait_s`` after its first request,
    or once every actor expected (seen in either of the last ``FORGET_AFTER`` batches) is in.
    No clock or Zenoh here: the worker asks, so the rule is tested on its own."""

    def __init__(self, max_batch: int, max_wait_s: float) -> None:
        self.max_batch, self.max_wait_s = max_batch, max_wait_s
        self.missed: dict[int, int] = {}  # actor id -> batches in a row released without it

    def full(self, batch: list[Pending]) -> bool:
        observations = sum(p.observations for p in batch)
        present = {p.request.actor_id for p in batch}
        return observations >= self.max_batch or set(self.missed) <= present

    def fits(self, batch: list[Pending], more: Pending) -> bool:
        return not batch or sum(p.observations for p in batch) + more.observations <= self.max_batch

    def released(self, batch: list[Pending]) -> None:
        present = {p.request.actor_id for p in batch}
        for actor in list(self.missed):
            if actor not in present:
                self.missed[actor] += 1
                if self.missed[actor] >= FORGET_AFTER:
                    del self.missed[actor]
        for actor in present:
            self.missed[actor] = 0


class InferenceStats:
    """Counts of one stats interval plus totals; the worker writes, the harness's loop reads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.served_total = 0
        self._reset(time.monotonic())

    def _reset(self, now: float) -> None:
        self.since, self.requests, self.observations = now, 0, 0
        self.batch_requests: list[int] = []
        self.forward_ms: list[float] = []
        self.latencies_ms: list[float] = []
        self.errors: Counter[str] = Counter()

    def forward(self, requests: int, observations: int, forward_ms: float, latencies_ms: list[float]) -> None:
        with self.lock:
            self.requests += requests
            self.observations += observations
            self.served_total += requests
            self.batch_requests.append(requests)
            self.forward_ms.append(forward_ms)
            self.latencies_ms.extend(latencies_ms)

    def error(self, kind: str) -> None:
        with self.lock:
            self.errors[kind] += 1

    def snapshot(self, version: int) -> dict[str, float]:
        with self.lock:
            now = time.monotonic()
            elapsed = max(now - self.since, 1e-9)
            forwards = len(self.batch_requests)
            figures = {
                I.REQUESTS_PER_S: self.requests / elapsed, I.OBSERVATIONS_PER_S: self.observations / elapsed,
                I.FORWARDS: float(forwards),
                I.BATCH_REQUESTS_MEAN: float(np.mean(self.batch_requests)) if forwards else 0.0,
                I.BATCH_OBSERVATIONS_MEAN: self.observations / forwards if forwards else 0.0,
                I.FORWARD_MS_MEAN: float(np.mean(self.forward_ms)) if forwards else 0.0,
                I.LATENCY_P50_MS: float(np.percentile(self.latencies_ms, 50)) if self.latencies_ms else 0.0,
                I.LATENCY_P95_MS: float(np.percentile(self.latencies_ms, 95)) if self.latencies_ms else 0.0,
                I.POLICY_VERSION: float(version), I.ERRORS: float(sum(self.errors.values())),
                I.SERVED_TOTAL: float(self.served_total),
            }
            self._reset(now)
            return figures


class InferenceRole:
    """The service as a role (``protocol.role.Role``): the batch worker does the work, the
    harness's loop only waits and publishes each interval's figures."""

    role, loop, withdraw_before_close = "inference", "stats loop", True
    STEP_S = 0.25

    def __init__(self, config: SystemConfig, name: str = "inference") -> None:
        self.config, self.name = config, name
        self.stats_interval_s = config.inference.stats_interval_s
        self.state = "starting"
        self.stats = InferenceStats()
        self.inbox: queue.SimpleQueue[tuple[Any, float] | None] = queue.SimpleQueue()
        self.gatherer = Gatherer(config.inference.max_batch, config.inference.max_wait_ms / 1000.0)
        self.queryable: Any = None
        self.worker = threading.Thread(target=self._work, name="inference-batches", daemon=True)
        self.weights: Any = None

    def setup(self, harness: RoleHarness) -> int | None:
        """The policy on ``inference.device``, the learner's first weights (3: none came), then serve."""
        import torch

        from protocol.devices import pick_device
        from protocol.policy import build_policy
        from protocol.spaces import action_dim, observation_shapes
        from protocol.weights_follow import WeightsFollower

        self.harness, config = harness, self.config
        self.device = pick_device(config.inference.device, "inference.device")
        if self.device.type == "cpu":
            torch.set_num_threads(config.inference.cpu_threads)
        self.shapes = observation_shapes(config.env)
        self.policy = build_policy(self.shapes, action_dim(config.env), config.learner).to(self.device).eval()
        self.weights = WeightsFollower(harness.session, config.run.id, self.policy, harness.bad_message,
                                       check_every_s=config.inference.weights_check_s, log=log, name=self.name)
        self.state = "waiting for learner"

        said = [-10.0]

        def waiting(seconds: float) -> None:
            if seconds - said[0] >= 10.0:
                said[0] = seconds
                log.info("%s waiting for the learner's weights (%.0f s)", self.name, seconds)

        with harness.stats_while_busy(self.status, self.figures, self.stats_interval_s):
            if not self.weights.fetch_initial(harness.stop, waiting):
                log.error("%s: no weights from the learner; is `gcrl learner` running for run %r?",
                          self.name, config.run.id)
                return 0 if harness.stop.is_set() else 3
        self.worker_watch = harness.watch_loop("batch loop", self.worker)
        self.worker.start()
        key = keys.inference_requests(config.run.id, self.name)
        # The callback must not call Zenoh: it only hands the query to the worker.
        self.queryable = declare_queryable(harness.session, key, lambda q: self.inbox.put((q, time.monotonic())))
        harness.declare_alive()
        self.state = "serving"
        log.info("%s serving %s on %s with policy version %d", self.name, key, self.device, self.weights.version)
        return None

    def step(self) -> None:
        self.harness.stop.wait(self.STEP_S)
        return None

    def status(self) -> str:
        if self.state == "serving":
            return f"serving policy version {self.weights.version} on {self.device.type}"
        return self.state

    def figures(self) -> dict[str, float]:
        return self.stats.snapshot(self.weights.version if self.weights is not None else -1)

    def close(self) -> None:
        self.state = "stopped"
        if self.queryable is not None:
            self.queryable.undeclare()
        self.inbox.put(None)
        if self.worker.is_alive():
            self.worker.join(5.0)
        while True:  # queries that came after the worker ended
            try:
                entry = self.inbox.get_nowait()
            except queue.Empty:
                break
            if entry is not None:
                self._refuse(entry[0], -1, "shutdown", "the inference service is stopping")
        if self.weights is not None:
            self.weights.close()

    # --- the batch worker ---------------------------------------------------------------
    def _work(self) -> None:
        carried: Pending | None = None  # taken from the inbox, did not fit the last batch
        while True:
            self.worker_watch.came_round()
            batch = [carried] if carried is not None else []
            carried = None
            entry = self._next(0.25 if not batch else 0.0)
            if entry is False:
                return
            if isinstance(entry, Pending):
                batch.append(entry)
            if not batch:
                continue
            due = batch[0].arrived_s + self.gatherer.max_wait_s
            while not self.gatherer.full(batch):
                entry = self._next(due - time.monotonic())
                if entry is False:
                    return
                if entry is None:
                    break
                if not self.gatherer.fits(batch, entry):
                    carried = entry
                    break
                batch.append(entry)
            self.gatherer.released(batch)
            self.weights.swap()
            self._answer(batch)

    def _next(self, timeout_s: float) -> Pending | None | bool:
        """The next decodable request (None: none within ``timeout_s``; False: stopping)."""
        give_up = time.monotonic() + max(0.0, timeout_s)
        while True:
            try:
                entry = self.inbox.get(timeout=max(0.0, give_up - time.monotonic())) if timeout_s > 0 else \
                    self.inbox.get_nowait()
            except queue.Empty:
                return None
            if entry is None:
                return False
            pending = self._decode(*entry)
            if pending is not None:
                return pending
            if time.monotonic() >= give_up:
                return None

    def _decode(self, query: Any, arrived_s: float) -> Pending | None:
        try:
            payload = query.payload
            if payload is None:
                raise ProtocolError("the query carries no payload; send an encoded ActRequest")
            request = ActRequest.decode(payload.to_bytes())
            if request.run_id != self.config.run.id:
                raise ProtocolError(f"ActRequest of run {request.run_id!r}, this service serves {self.config.run.id!r}")
            self._check_shapes(request)
        except ProtocolError as exc:
            self.harness.bad_message("act_request", exc)
            self._refuse(query, -1, "bad_request", f"malformed ActRequest: {exc}")
            return None
        return Pending(query, arrived_s, request)

    def _check_shapes(self, request: ActRequest) -> None:
        if set(request.obs) != set(self.shapes):
            raise ProtocolError(f"observation keys {sorted(request.obs)}, the policy takes {sorted(self.shapes)}")
        for key, shape in self.shapes.items():
            if tuple(request.obs[key].shape[1:]) != tuple(shape):
                raise ProtocolError(f"obs/{key} of shape {request.obs[key].shape[1:]}, the policy takes {shape}")

    def _answer(self, batch: list[Pending]) -> None:
        """One forward per determinism asked (training actors sample, evaluation's may not), then every reply."""
        for deterministic in (False, True):
            group = [p for p in batch if p.request.deterministic == deterministic]
            if not group:
                continue
            started = time.monotonic()
            obs = {key: np.concatenate([p.request.obs[key] for p in group]) for key in self.shapes}
            actions, log_probs, values = self.policy.act(obs, deterministic=deterministic)
            forward_ms = (time.monotonic() - started) * 1000
            self.worker_watch.expect(forward_ms / 1000)  # slow is not stalled
            replies, start = [], 0
            for p in group:
                end = start + p.observations
                replies.append(ActReply(
                    request_id=p.request.request_id, ok=True, actor_id=p.request.actor_id,
                    policy_version=self.weights.version, actions=actions[start:end], log_probs=log_probs[start:end],
                    values=values[start:end], queue_ms=(started - p.arrived_s) * 1000, forward_ms=forward_ms,
                    batch_observations=len(actions)).encode())
                start = end
            latencies = []
            for p, payload in zip(group, replies):
                self._send(p.query, payload)
                latencies.append((time.monotonic() - p.arrived_s) * 1000)
            self.stats.forward(len(group), len(actions), forward_ms, latencies)

    def _refuse(self, query: Any, request_id: int, kind: str, text: str) -> None:
        self.stats.error(kind)
        self._send(query, ActReply(request_id=request_id, ok=False, error_kind=kind, error=text).encode())

    @staticmethod
    def _send(query: Any, payload: bytes) -> None:
        try:
            query.reply(query.key_expr, payload)
        except Exception as exc:  # the asker may have timed out and gone
            log.debug("could not reply to a query: %s", exc)
        finally:
            query.drop()  # finalise now, so the asker's get() completes at once


def main(config: SystemConfig, stop_event: threading.Event | None = None, **options: Any) -> int:
    """Serve act requests until SIGINT / SIGTERM, a stop Control or ``stop_event``;
    ``options`` are :class:`InferenceRole`'s (``name``)."""
    work = InferenceRole(config, **options)
    return RoleHarness(config, work.role, work.name, stop_event=stop_event, log=log).run(work)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser, connect=True)
    parser.add_argument("--name", default="inference", help="service name in stats and liveliness keys")


def run(args: argparse.Namespace) -> int:
    config = config_from_args(SystemConfig, args)
    setup_logging(config.run.log_level)
    return main(config, name=args.name)

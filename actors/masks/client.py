"""The actors' side of the detector service: ask for masks without ever blocking.

``request`` encodes the frame and starts a Zenoh ``get`` whose callbacks drop the reply
into a thread-safe inbox (``request_many``: several envs' requests in one ``get``, each
still answered on its own); ``poll`` collects whatever has finished, as
``(env_id, reply)`` pairs; ``wait`` is for the
'block' mask mode and always returns by its timeout. Every request ends in exactly one
:class:`MaskReply`: the service's answer, or one made here when none came
(``error_kind`` 'timeout', 'no_service' when no detector is up, 'bad_reply' when the
answer did not decode or is not a usable answer to it; the kinds are
``protocol.messages.REFUSAL_KINDS``). A refusal never carries boxes, and always carries
its request's ids. Replies arriving after their request was given up are dropped.

Several detector services may serve one run (``detector.replicas``, or services started by
hand, each with its own ``--name``): each answers on its own key, and the client spreads its
requests over the live ones, each to the replica with the fewest of this client's requests
in flight (so a slower replica gets fewer). It learns who is live from their liveliness
tokens: a replica that dies is dropped from the spread as soon as its token goes (within
one ``zenoh.lease_s``), and its requests in flight end as refusals. Until a token is seen,
requests go to any replica.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from protocol import keys
from protocol.codec import ProtocolError, frame_batch, is_batch, split_batch
from protocol.masks import boxes_to_mask, scale_boxes
from protocol.messages import MaskReply, MaskRequest
from protocol.session import get as session_get

# A request with no answer this long after its timeout is expired here, in case Zenoh
# never calls back (it always should: a silent queryable gives a timeout error reply).
_GRACE_S = 1.0


@dataclass
class _InFlight:
    env_id: int
    request_id: int
    actor_id: int
    sent_s: float
    replica: str = ""
    replied: bool = False


class MaskClient:
    def __init__(self, session: Any, run_id: str, timeout_s: float = 2.0, frame_encoding: str = "raw"):
        self.session = session
        self.run_id = run_id
        self.key = keys.mask_requests(run_id)  # any replica: used until a replica's token is seen
        self.timeout_s = timeout_s
        self.frame_encoding = frame_encoding
        self._lock = threading.Lock()
        # One condition per env, all on one lock: a reply wakes only its own env's waiter.
        self._env_cond: dict[int, threading.Condition] = {}
        self._inbox: list[tuple[int, MaskReply]] = []  # (env_id as given to request, reply)
        self._in_flight: dict[int, _InFlight] = {}  # by request_id
        self.counts: Counter[str] = Counter()
        self.latencies_ms: deque[float] = deque(maxlen=10_000)  # the latest replies' latencies
        self._replicas: dict[str, int] = {}  # live replica name -> this client's requests in flight to it
        self._turn = 0  # breaks ties between equally loaded replicas in turn
        self._replica_watch = session.liveliness().declare_subscriber(
            keys.liveliness(run_id, "detector", "*"), self._on_replica, history=True
        )

    def request(self, env_id: int, request: MaskRequest) -> None:
        """Send ``request`` for ``env_id`` and return at once (its reply comes via poll/wait)."""
        self.request_many([(env_id, request)])

    def request_many(self, requests: list[tuple[int, MaskRequest]]) -> None:
        """Send several envs' ``(env_id, request)`` in one query and return at once.

        One Zenoh round trip instead of one per env (``protocol.codec.frame_batch``); every
        request still ends in exactly one reply of its own, via poll/wait.
        """
        if not requests:
            return
        payloads = [request.encode(self.frame_encoding) for _, request in requests]
        now = time.monotonic()
        entries = [_InFlight(env_id, request.request_id, request.actor_id, now) for env_id, request in requests]
        with self._lock:
            ids = [e.request_id for e in entries]
            taken = sorted({i for i in ids if i in self._in_flight or ids.count(i) > 1})
            if taken:
                raise ValueError(f"request_id {taken} is already in flight; use a new id per request")
            replica = self._pick_replica(len(entries))
            for entry in entries:
                entry.replica = replica
                self._in_flight[entry.request_id] = entry
            self.counts["sent"] += len(entries)
        key = keys.mask_requests(self.run_id, replica) if replica else self.key
        payload = payloads[0] if len(payloads) == 1 else frame_batch(payloads)
        session_get(self.session, key, lambda reply: self._on_reply(entries, reply), lambda: self._on_done(entries),
                    payload=payload, timeout=self.timeout_s)

    def _pick_replica(self, requests: int) -> str:
        """With the lock held: the live replica with the fewest of our requests in flight ('' when none is known)."""
        if not self._replicas:
            return ""
        names = sorted(self._replicas)
        self._turn += 1
        name = min(names, key=lambda n: (self._replicas[n], (names.index(n) - self._turn) % len(names)))
        self._replicas[name] += requests
        return name

    @property
    def replicas(self) -> list[str]:
        """The detector replicas this client sees alive now."""
        with self._lock:
            return sorted(self._replicas)

    def in_flight(self, env_id: int) -> bool:
        with self._lock:
            return any(e.env_id == env_id for e in self._in_flight.values())

    def poll(self) -> list[tuple[int, MaskReply]]:
        """``(env_id, reply)`` for every reply that has arrived since the last poll (never waits)."""
        with self._lock:
            self._expire_overdue()
            replies, self._inbox = self._inbox, []
            return replies

    def wait(self, env_id: int, timeout_s: float | None = None) -> MaskReply | None:
        """The next reply for ``env_id``, waiting at most ``timeout_s`` (default: the client's)."""
        give_up = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        with self._lock:
            while True:
                self._expire_overdue()
                for i, (reply_env, _) in enumerate(self._inbox):
                    if reply_env == env_id:
                        return self._inbox.pop(i)[1]
                left = give_up - time.monotonic()
                if left <= 0:
                    return None
                cond = self._env_cond.setdefault(env_id, threading.Condition(self._lock))
                cond.wait(min(left, 0.05))

    def stats(self) -> dict[str, float]:
        """Counters since the start: sent, ok, each error kind, in flight, latency p50/p99."""
        with self._lock:
            figures = {f"mask_{k}": float(v) for k, v in self.counts.items()}
            figures["mask_in_flight"] = float(len(self._in_flight))
            figures["mask_replicas"] = float(len(self._replicas))
            if self.latencies_ms:
                figures["mask_latency_p50_ms"] = float(np.percentile(self.latencies_ms, 50))
                figures["mask_latency_p99_ms"] = float(np.percentile(self.latencies_ms, 99))
            return figures

    @property
    def timeouts(self) -> int:
        return self.counts["timeout"]

    # -- Zenoh callbacks: they only record, under the lock, and never call Zenoh.

    def _on_replica(self, sample: Any) -> None:
        import zenoh

        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._replicas.setdefault(name, 0)
            else:
                self._replicas.pop(name, None)

    def _on_reply(self, entries: list[_InFlight], reply: Any) -> None:
        if reply.ok is not None:
            try:
                messages = _answers_to(entries, reply.ok.payload.to_bytes())
            except ProtocolError as exc:
                messages = [self._made_up(e, "bad_reply", f"the detector's reply does not decode: {exc}")
                            for e in entries]
        else:
            text = _err_text(reply.err)
            kind = "timeout" if "timeout" in text.lower() else "zenoh"
            messages = [self._made_up(e, kind, f"no answer in {self.timeout_s:.2f} s ({text})") for e in entries]
        for entry, message in zip(entries, messages):
            self._deliver(entry, message)

    def _on_done(self, entries: list[_InFlight]) -> None:
        for entry in entries:  # those answered already are passed over
            self._deliver(entry, self._made_up(entry, "no_service", f"no detector answers on {self.key}"))

    def _made_up(self, entry: _InFlight, kind: str, text: str) -> MaskReply:
        return MaskReply(request_id=entry.request_id, ok=False, env_id=entry.env_id,
                         actor_id=entry.actor_id, error_kind=kind, error=text)

    def _deliver(self, entry: _InFlight, message: MaskReply) -> None:
        with self._lock:
            if entry.replied or self._in_flight.get(entry.request_id) is not entry:
                return  # a second reply, or one for a request already given up
            entry.replied = True
            del self._in_flight[entry.request_id]
            self._settled(entry)
            self.counts["ok" if message.ok else message.error_kind] += 1
            if message.ok:
                self.latencies_ms.append((time.monotonic() - entry.sent_s) * 1000)
            self._inbox.append((entry.env_id, message))
            if entry.env_id in self._env_cond:
                self._env_cond[entry.env_id].notify_all()

    def _expire_overdue(self) -> None:
        # Called with the lock held.
        now = time.monotonic()
        for entry in [e for e in self._in_flight.values() if now - e.sent_s > self.timeout_s + _GRACE_S]:
            entry.replied = True
            del self._in_flight[entry.request_id]
            self._settled(entry)
            self.counts["timeout"] += 1
            self._inbox.append((entry.env_id, self._made_up(entry, "timeout", f"no answer in {self.timeout_s:.2f} s")))


    def _settled(self, entry: _InFlight) -> None:
        # Called with the lock held: one request fewer in flight to its replica (if it is still live).
        if entry.replica in self._replicas:
            self._replicas[entry.replica] = max(0, self._replicas[entry.replica] - 1)


def _answers_to(entries: list[_InFlight], payload: bytes) -> list[MaskReply]:
    """The service's reply to a query of ``entries``: a batch of one answer each, in order, or
    one reply (the answer to a lone request, or a refusal of the whole query). ProtocolError
    when it is neither."""
    if is_batch(payload):
        replies = [MaskReply.decode(part) for part in split_batch(payload)]
        if len(replies) != len(entries):
            raise ProtocolError(f"{len(replies)} answers to a query of {len(entries)} requests")
        return [_answer_to(e, r) for e, r in zip(entries, replies)]
    reply = MaskReply.decode(payload)
    if len(entries) == 1:
        return [_answer_to(entries[0], reply)]
    if reply.ok:
        raise ProtocolError(f"one mask for a query of {len(entries)} requests")
    return [_answer_to(e, replace(reply)) for e in entries]  # one refusal for them all


def _answer_to(entry: _InFlight, message: MaskReply) -> MaskReply:
    """The service's reply as the answer to ``entry``'s request, or ProtocolError.

    A Zenoh reply belongs to the one ``get`` it answers, so a refusal carries this request's
    ids even when the service could not read them (it sends -1 for a request that did not
    decode): without them the actor would not know which request was refused. A mask must
    name its request and its frame's size, since boxes are scaled by it.
    """
    if not message.ok:
        message.request_id, message.env_id, message.actor_id = entry.request_id, entry.env_id, entry.actor_id
        message.error_kind = message.error_kind or "backend"
        message.boxes, message.scores = np.zeros((0, 4), np.float32), np.zeros((0,), np.float32)
        message.labels, message.chosen = [], []
        return message
    if message.request_id != entry.request_id:
        raise ProtocolError(f"it answers request {message.request_id}, not {entry.request_id}")
    if min(message.frame_size) <= 0:
        raise ProtocolError(f"a mask for a frame of size {message.frame_size}; the service must send the "
                            "request frame's [height, width]")
    return message


def _err_text(err: Any) -> str:
    try:
        return err.payload.to_string()
    except Exception:
        return str(err)


def reply_to_mask(reply: MaskReply, policy_size: int | tuple[int, int]) -> np.ndarray | None:
    """The 1xHxW uint8 goal mask at the policy's resolution, or None for a refused request.

    The chosen boxes are scaled from the request frame (``reply.frame_size``) to the
    policy image and drawn filled; an answer with no box gives an empty mask.
    """
    if not reply.ok:
        return None
    size = (policy_size, policy_size) if isinstance(policy_size, int) else tuple(policy_size)
    boxes = reply.chosen_boxes()
    if len(boxes) and min(reply.frame_size) > 0:
        boxes = scale_boxes(boxes, (reply.frame_size[0], reply.frame_size[1]), size)
    return boxes_to_mask(boxes, size)


def wait_for_service(session: Any, run_id: str, timeout_s: float = 10.0, name: str = "*") -> bool:
    """True once a detector's liveliness token is seen (checks every 50 ms up to ``timeout_s``)."""
    give_up = time.monotonic() + timeout_s
    key = keys.liveliness(run_id, "detector", name)
    while time.monotonic() < give_up:
        replies = session.liveliness().get(key, timeout=0.5)
        if any(r.ok is not None for r in replies):
            return True
        time.sleep(0.05)
    return False

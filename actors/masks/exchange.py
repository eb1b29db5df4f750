"""How an actor gets goal masks from the detector service without waiting for it.

One :class:`EnvMasks` per env remembers the mask the policy sees now, which frame it
came from (its age in steps), and the one request in flight. ``mask_sync`` decides how
it is used: ``latest`` sends the newest frame whenever nothing is in flight and acts on
the newest mask; ``block`` waits for every frame's mask (the paper's synchronous loop).

A request that brings no mask (a refusal of the service, a timeout, no detector, a reply
that does not decode: ``protocol.messages.REFUSAL_KINDS``) is an outcome like any other:
counted once under its kind, kept for the archive, and the policy acts on the last mask
or an empty one (``actors.on_mask_error``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from actors.rollout import judge_detection, mask_from_reply
from protocol.masks import scale_boxes
from protocol.messages import MaskReply, MaskRequest
from protocol.metric_names import Actor as A


@dataclass
class PendingRequest:
    request_id: int
    episode: int
    step: int
    sent: float
    goal_box: np.ndarray | None
    other_boxes: list[np.ndarray]


@dataclass
class EnvMasks:
    size: int
    mask: np.ndarray = field(init=False)
    mask_step: int = 0
    boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float32))  # chosen, frame pixels
    labels: list[str] = field(default_factory=list)
    frame_size: tuple[int, int] = (0, 0)
    latency_ms: float = 0.0
    pending: PendingRequest | None = None
    timeouts: int = 0  # refusals of kind 'timeout' (every kind: MaskExchange.errors)
    refusals: list[tuple[str, str]] = field(default_factory=list)  # (kind, text) not yet archived
    replies: int = 0
    latency_ms_sum: float = 0.0

    def __post_init__(self) -> None:
        self.mask = np.zeros((1, self.size, self.size), np.uint8)

    def new_episode(self) -> None:
        self.mask = np.zeros_like(self.mask)
        self.mask_step = 0
        self.pending = None
        self.boxes = np.zeros((0, 4), np.float32)
        self.labels = []
        self.refusals = []

    def take_refusals(self) -> list[tuple[str, str]]:
        """The refusals taken in since the last call, oldest first (for the archive)."""
        refusals, self.refusals = self.refusals, []
        return refusals

    def age(self, step: int) -> int:
        return max(0, step - self.mask_step)


class MaskExchange:
    """All of an actor's mask traffic: builds requests, matches replies, counts outcomes."""

    def __init__(self, client: Any, config: Any, actor_id: int, n_envs: int) -> None:
        self.client = client
        self.config = config
        self.actor_id = actor_id
        self.frame_size = config.detector_frame_size
        self.timeout_s = config.actors.mask_timeout_s
        self.on_error = config.actors.on_mask_error
        self.envs = [EnvMasks(config.env.image_size) for _ in range(n_envs)]
        self.next_request_id = actor_id * 1_000_000_000
        self.errors: dict[str, int] = {}

    def _frame(self, env: Any, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.frame_size == self.config.env.image_size:
            return np.ascontiguousarray(obs["rgb"].transpose(1, 2, 0))
        return env.render_detector_frame()

    def send(self, env_id: int, env: Any, obs: dict[str, np.ndarray], info: dict, episode: int, step: int) -> None:
        self.send_many([(env_id, env, obs, info, episode, step)])

    def send_many(self, asks: list[tuple[int, Any, dict[str, np.ndarray], dict, int, int]]) -> None:
        """Send each ``(env_id, env, obs, info, episode, step)``'s frame, all in one query."""
        self.client.request_many([(ask[0], self._request(*ask)) for ask in asks])

    def _request(self, env_id: int, env: Any, obs: dict[str, np.ndarray], info: dict, episode: int,
                 step: int) -> MaskRequest:
        """The request for this env's frame, remembered as its pending one."""
        scale = (self.config.env.detector_size, self.config.env.detector_size)
        target = (self.frame_size, self.frame_size)
        gt_boxes = scale_boxes(np.asarray(info["gt_boxes"], np.float32).reshape(-1, 4), scale, target)
        labels = list(info["gt_labels"])
        goal_box = None
        others = []
        for box, label in zip(gt_boxes, labels):
            if label == info["prompt"] and goal_box is None:
                goal_box = box
            else:
                others.append(box)
        self.next_request_id += 1
        self.envs[env_id].pending = PendingRequest(
            self.next_request_id, episode, step, time.monotonic(), goal_box, others
        )
        return MaskRequest(
            run_id=self.config.run.id, actor_id=self.actor_id, env_id=env_id,
            request_id=self.next_request_id, prompt=info["prompt"], frame=self._frame(env, obs),
            policy_size=self.config.env.image_size, sent_unix_s=time.time(), step=step,
            n_objects=int(info["n_objects"]), gt_boxes=gt_boxes, gt_labels=labels,
        )

    def _accept(self, env_id: int, reply: MaskReply, tracker: Any) -> None:
        state = self.envs[env_id]
        pending = state.pending
        if pending is None or reply.request_id != pending.request_id:
            return  # a late answer to a request we already gave up on
        state.pending = None
        if not reply.ok:
            self._refused(state, pending, reply.error_kind or "backend", reply.error, tracker)
            return
        state.mask = mask_from_reply(reply, state.size)
        state.mask_step = pending.step
        state.boxes = reply.chosen_boxes()
        state.labels = [reply.labels[c] for c in reply.chosen if c >= 0]
        state.frame_size = (int(reply.frame_size[0]), int(reply.frame_size[1]))
        state.latency_ms = reply.queue_ms + reply.inference_ms
        state.replies += 1
        state.latency_ms_sum += state.latency_ms
        if tracker is not None:
            verdict = judge_detection(reply, pending.goal_box, pending.other_boxes)
            if verdict in tracker.detections:
                tracker.detections[verdict] += 1

    def _refused(self, state: EnvMasks, pending: PendingRequest, kind: str, text: str, tracker: Any) -> None:
        """A request that brought no mask: count it once, by kind; act on the last or an empty mask."""
        self.errors[kind] = self.errors.get(kind, 0) + 1
        if kind == "timeout":
            state.timeouts += 1
        state.refusals.append((kind, text))
        del state.refusals[:-16]  # only while archiving is off is nobody taking them
        if tracker is not None:
            tracker.mask_timeouts += 1
        if self.on_error == "empty":
            state.mask = np.zeros_like(state.mask)
            state.mask_step = pending.step
            state.boxes = np.zeros((0, 4), np.float32)
            state.labels = []

    def poll(self, trackers: list[Any]) -> None:
        """Take in every reply that has arrived; give up on requests the client lost track of."""
        for env_id, reply in self.client.poll():
            self._accept(env_id, reply, trackers[env_id])
        # The client answers every request by its timeout; this is only a safety net.
        now = time.monotonic()
        for env_id, state in enumerate(self.envs):
            if state.pending is not None and now - state.pending.sent > 2 * self.timeout_s + 1.0:
                pending, state.pending = state.pending, None
                self._refused(state, pending, "timeout", f"no answer in {now - pending.sent:.1f} s",
                              trackers[env_id])

    def wait(self, env_id: int, tracker: Any) -> None:
        """Block until this env's request is answered or refused (a timeout is a refusal too)."""
        state = self.envs[env_id]
        give_up = time.monotonic() + self.timeout_s + 1.0
        while state.pending is not None:
            left = give_up - time.monotonic()
            reply = self.client.wait(env_id, max(0.0, left)) if left > 0 else None
            if reply is None:
                pending, state.pending = state.pending, None
                self._refused(state, pending, "timeout", f"no answer in {self.timeout_s + 1.0:.1f} s", tracker)
                return
            self._accept(env_id, reply, tracker)

    def figures(self) -> dict[str, float]:
        replies = sum(s.replies for s in self.envs)
        return {
            A.MASK_REPLIES: float(replies),
            # Every request that brought no mask is counted once, under its kind;
            # mask_errors is their sum and mask_timeouts the 'timeout' kind alone.
            A.MASK_TIMEOUTS: float(self.errors.get("timeout", 0)),
            A.MASK_ERRORS: float(sum(self.errors.values())),
            A.DETECTOR_LATENCY_MS: sum(s.latency_ms_sum for s in self.envs) / max(1, replies),
            **{A.mask_error(kind): float(n) for kind, n in self.errors.items()},
        }

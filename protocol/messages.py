"""Every message the processes exchange, and that the rollout archive stores.

Each is a dataclass with a ``KIND`` (unique id on the wire) and a ``VERSION`` (bumped on
any change of its fields). ``msg.encode()`` gives bytes; ``Cls.decode(bytes)`` gives the
message back or raises :class:`protocol.codec.ProtocolError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol.codec import Message, ProtocolError, array_field, arrays_field

MAX_PROMPT_CHARS = 512


def _same_length(where: str, **arrays: np.ndarray) -> int:
    lengths = {name: len(a) for name, a in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ProtocolError(f"{where}: per-step arrays differ in length: {lengths}")
    return next(iter(lengths.values()))


@dataclass
class MaskRequest(Message):
    """An actor asks the detector for the goal's box in one frame.

    ``gt_boxes`` / ``gt_labels`` (the visible objects' true boxes, in frame pixels, and
    their prompts) are filled only for the oracle backends; a real detector ignores them.
    """

    KIND = 1
    VERSION = 1
    run_id: str
    actor_id: int
    env_id: int
    request_id: int
    prompt: str
    frame: np.ndarray = array_field("uint8", (-1, -1, 3))
    policy_size: int = 224
    sent_unix_s: float = 0.0
    step: int = 0
    n_objects: int = 1
    gt_boxes: np.ndarray = array_field("float32", (-1, 4), default=np.zeros((0, 4)))
    gt_labels: list[str] = field(default_factory=list)
    gt_segmentation: np.ndarray = array_field("uint8", (-1, -1), default=np.zeros((0, 0)))

    def validate(self) -> None:
        if not self.prompt.strip():
            raise ProtocolError("MaskRequest.prompt is empty; give the goal object's text prompt")
        if len(self.prompt) > MAX_PROMPT_CHARS:
            raise ProtocolError(f"MaskRequest.prompt is longer than {MAX_PROMPT_CHARS} characters")
        if self.frame.shape[0] == 0 or self.frame.shape[1] == 0:
            raise ProtocolError("MaskRequest.frame is empty")
        if len(self.gt_boxes) != len(self.gt_labels):
            raise ProtocolError(
                f"MaskRequest has {len(self.gt_boxes)} gt_boxes but {len(self.gt_labels)} gt_labels"
            )
        if self.policy_size <= 0:
            raise ProtocolError(f"MaskRequest.policy_size = {self.policy_size} must be positive")
        if not np.all(np.isfinite(self.gt_boxes)):
            raise ProtocolError("MaskRequest.gt_boxes holds NaN or infinite coordinates")


# Why a mask request brought no mask. The service refuses with the first five; the
# actors' mask client makes up a reply of the others when none came or it did not decode
# ('zenoh': any other Zenoh error reply). Actors count every refused request under exactly
# one of these kinds, the archive records it (docs/archive.md), and none of them is ever
# an error of the actor.
SERVICE_REFUSALS = ("bad_request", "deadline", "overloaded", "backend", "shutdown")
CLIENT_REFUSALS = ("timeout", "no_service", "bad_reply", "zenoh")
REFUSAL_KINDS = SERVICE_REFUSALS + CLIENT_REFUSALS


@dataclass
class MaskReply(Message):
    """The detector's answer: every box above threshold, the chosen one, and timings.

    Boxes are ``[x0, y0, x1, y1]`` in the request frame's pixels. ``chosen`` indexes
    ``boxes`` (-1: nothing detected, the mask is empty). ``ok`` false means the request
    was refused (``error_kind`` says why: 'bad_request', 'deadline', 'overloaded',
    'backend', 'shutdown'; the client adds 'timeout', 'no_service', 'bad_reply' for
    replies that never came or did not decode) and carries no boxes. ``env_id`` and
    ``actor_id`` echo the request's (-1 when it could not be decoded).
    """

    KIND = 2
    VERSION = 2  # 2: env_id, actor_id
    request_id: int
    ok: bool
    env_id: int = -1
    actor_id: int = -1
    frame_size: list[int] = field(default_factory=lambda: [0, 0])
    boxes: np.ndarray = array_field("float32", (-1, 4), default=np.zeros((0, 4)))
    scores: np.ndarray = array_field("float32", (-1,), default=np.zeros((0,)))
    labels: list[str] = field(default_factory=list)
    chosen: list[int] = field(default_factory=list)
    error_kind: str = ""
    error: str = ""
    backend: str = ""
    queue_ms: float = 0.0
    inference_ms: float = 0.0
    batch_size: int = 0

    def validate(self) -> None:
        if len(self.boxes) != len(self.scores) or len(self.boxes) != len(self.labels):
            raise ProtocolError(
                f"MaskReply has {len(self.boxes)} boxes, {len(self.scores)} scores, {len(self.labels)} labels"
            )
        if any(not -1 <= c < len(self.boxes) for c in self.chosen):
            raise ProtocolError(f"MaskReply.chosen {self.chosen} indexes past {len(self.boxes)} boxes")
        if len(self.frame_size) != 2:
            raise ProtocolError("MaskReply.frame_size must be [height, width]")

    def chosen_boxes(self) -> np.ndarray:
        idx = [c for c in self.chosen if c >= 0]
        return self.boxes[idx] if idx else np.zeros((0, 4), np.float32)


@dataclass
class EpisodeSummary:
    """One finished episode, as the actor saw it."""

    actor_id: int
    env_id: int
    episode: int
    seed: int
    goal: str
    prompt: str
    objects: list[str]
    n_objects: int
    episode_return: float
    length: int
    success: bool
    touched: bool
    terminated: bool
    policy_version_first: int
    policy_version_last: int
    mean_mask_age: float = 0.0
    mask_timeouts: int = 0  # requests of this episode that brought no mask, whatever the refusal kind
    detector_on_goal: int = 0
    detector_on_distractor: int = 0
    detector_missing: int = 0
    eval: bool = False


@dataclass
class TrajectoryChunk(Message):
    """``T`` consecutive steps of one env, under the policy versions that acted.

    Step ``t`` pairs ``obs[t]`` with ``actions[t]``; ``rewards[t]``, ``terminated[t]``,
    ``truncated[t]`` are what followed it. ``truncation_values[t]`` is the value of the
    final observation of an episode truncated at ``t`` (0 elsewhere), and
    ``next_value`` the value of the observation after step ``T-1``: together they let
    the learner bootstrap correctly across truncations and chunk boundaries.
    """

    KIND = 3
    VERSION = 2
    run_id: str
    actor_id: int
    env_id: int
    chunk_index: int
    actions: np.ndarray = array_field("float32", (-1, -1))
    log_probs: np.ndarray = array_field("float32", (-1,))
    values: np.ndarray = array_field("float32", (-1,))
    rewards: np.ndarray = array_field("float32", (-1,))
    terminated: np.ndarray = array_field("bool", (-1,))
    truncated: np.ndarray = array_field("bool", (-1,))
    policy_versions: np.ndarray = array_field("int64", (-1,))
    mask_age: np.ndarray = array_field("int32", (-1,))
    truncation_values: np.ndarray = array_field("float32", (-1,))
    obs: dict[str, np.ndarray] = arrays_field()
    next_value: float = 0.0
    episodes: list[EpisodeSummary] = field(default_factory=list)
    collect_s: float = 0.0
    # Resend until trained (docs/ARCHITECTURE.md, "Learner"): the actor process's own id and
    # its count of chunks (from 0), by which a learner drops a chunk it already took in;
    # the learner_id it is meant for (a chunk for another is ignored: the actor resends it
    # to the new learner); whether an earlier learner had taken it in.
    sender_id: str = ""
    sequence: int = -1
    to_learner: str = ""
    resent: bool = False

    def validate(self) -> None:
        n = _same_length(
            "TrajectoryChunk", actions=self.actions, log_probs=self.log_probs, values=self.values,
            rewards=self.rewards, terminated=self.terminated, truncated=self.truncated,
            policy_versions=self.policy_versions, mask_age=self.mask_age,
            truncation_values=self.truncation_values,
        )
        for key, arr in self.obs.items():
            if len(arr) != n:
                raise ProtocolError(f"TrajectoryChunk.obs/{key} has {len(arr)} steps, actions have {n}")

    @property
    def steps(self) -> int:
        return len(self.actions)


@dataclass
class PolicyWeights(Message):
    """A policy snapshot (``torch.save`` of a state dict) published after each update."""

    KIND = 4
    VERSION = 2
    run_id: str
    version: int
    state: bytes
    architecture: dict[str, int] = field(default_factory=dict)
    learner_id: str = ""  # new per learner process: a restarted learner's weights replace newer ones


@dataclass
class ChunkAck(Message):
    """The learner tells an actor how many of its chunks it has taken in (flow control) and
    up to which sequence number they are done (trained on, or judged stale or duplicate):
    the actor may forget those; it keeps the others to resend to a restarted learner."""

    KIND = 5
    VERSION = 5  # 4: learner_phase; 5: missing_from
    actor_id: int
    chunks_received: int
    policy_version: int
    learner_id: str = ""  # counts restart from 0 with each learner process
    sender_id: str = ""  # the actor process both counts are about (a restarted one starts from 0; "": none yet)
    trained_through: int = -1
    learner_phase: str = ""  # what the learner is doing: one of metric_names.Learner.PHASES ("": not said)
    missing_from: int = -1  # a gap: this sequence number and the next never came (lost on the way); resend from it


@dataclass
class Stats(Message):
    """A process's periodic health and throughput report (also its heartbeat)."""

    KIND = 6
    VERSION = 1
    role: str
    name: str
    pid: int
    unix_time: float
    status: str
    figures: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


@dataclass
class StepRecord(Message):
    """One env step as archived: what was done, what followed, and under which policy."""

    KIND = 7
    VERSION = 1
    actor_id: int
    env_id: int
    episode: int
    step: int
    action: list[float]
    reward: float
    terminated: bool
    truncated: bool
    proprio: list[float]
    policy_version: int
    log_prob: float
    value: float
    mask_age: int
    success: bool = False
    touched: bool = False
    distance: float = 0.0


@dataclass
class Control(Message):
    """Launcher -> everyone: 'stop' ends the run cleanly."""

    KIND = 8
    VERSION = 1
    command: str
    reason: str = ""


@dataclass
class EpisodeReport(Message):
    """An actor announces each finished episode at once (evaluation and live monitoring)."""

    KIND = 9
    VERSION = 1
    run_id: str
    summary: EpisodeSummary


@dataclass
class ActRequest(Message):
    """An actor asks the inference service to act on one step of its envs (``actors.inference =
    "service"``): ``obs`` holds one observation per env, stacked, as the policy takes them."""

    KIND = 10
    VERSION = 1
    run_id: str
    actor_id: int
    request_id: int
    deterministic: bool = False
    obs: dict[str, np.ndarray] = arrays_field()

    def validate(self) -> None:
        if not self.obs:
            raise ProtocolError("ActRequest.obs is empty; send one observation per env, stacked by key")
        if _same_length("ActRequest.obs", **self.obs) == 0:
            raise ProtocolError("ActRequest.obs holds no observation")


@dataclass
class ActReply(Message):
    """The inference service's answer: an action, its log-probability and the value per
    observation of the request, from the policy of ``policy_version`` (the learner's version it
    ran; the actor records it on each transition). ``ok`` false: refused (``error_kind``
    'bad_request', 'shutdown'; the actor's client adds 'timeout', 'no_service'), no actions."""

    KIND = 11
    VERSION = 1
    request_id: int
    ok: bool
    actor_id: int = -1
    policy_version: int = -1
    actions: np.ndarray = array_field("float32", (-1, -1), default=np.zeros((0, 0)))
    log_probs: np.ndarray = array_field("float32", (-1,), default=np.zeros((0,)))
    values: np.ndarray = array_field("float32", (-1,), default=np.zeros((0,)))
    error_kind: str = ""
    error: str = ""
    queue_ms: float = 0.0  # from its arrival to its forward
    forward_ms: float = 0.0
    batch_observations: int = 0  # observations in the forward that answered it (every actor's)

    def validate(self) -> None:
        _same_length("ActReply", actions=self.actions, log_probs=self.log_probs, values=self.values)

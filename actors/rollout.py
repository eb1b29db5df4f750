"""Per-env bookkeeping of an actor: the current episode, the chunk being filled, masks.

Kept apart from the process loop so the loop reads as "observe, ask, act, step, send".
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol.masks import box_iou, boxes_to_mask, scale_boxes
from protocol.messages import EpisodeSummary, MaskReply, TrajectoryChunk


def mask_from_reply(reply: MaskReply, size: int) -> np.ndarray:
    """The chosen boxes of a detector reply drawn at the policy's resolution."""
    boxes = reply.chosen_boxes()
    height, width = (int(v) for v in reply.frame_size)
    if len(boxes) == 0 or height <= 0 or width <= 0:
        return np.zeros((1, size, size), np.uint8)
    return boxes_to_mask(scale_boxes(boxes, (height, width), (size, size)), (size, size))


def judge_detection(reply: MaskReply, goal_box: np.ndarray | None, other_boxes: list[np.ndarray]) -> str:
    """'goal', 'distractor', 'missing' or 'none' (no goal visible, nothing found).

    Boxes are compared in the reply's frame pixels; IoU 0.5 as in detection benchmarks.
    """
    chosen = reply.chosen_boxes()
    if len(chosen) == 0:
        return "missing" if goal_box is not None else "none"
    box = chosen[0]
    if goal_box is not None and box_iou(box, goal_box) >= 0.5:
        return "goal"
    if any(box_iou(box, other) >= 0.5 for other in other_boxes):
        return "distractor"
    return "missing" if goal_box is not None else "none"


@dataclass
class EpisodeTracker:
    """What an episode accumulates until it ends."""

    seed: int
    goal: str
    prompt: str
    objects: list[str]
    episode_return: float = 0.0
    length: int = 0
    touched: bool = False
    first_version: int = -1
    mask_age_sum: int = 0
    mask_timeouts: int = 0
    detections: dict[str, int] = field(default_factory=lambda: {"goal": 0, "distractor": 0, "missing": 0})

    def summary(self, actor_id: int, env_id: int, episode: int, success: bool, terminated: bool,
                last_version: int, is_eval: bool) -> EpisodeSummary:
        return EpisodeSummary(
            actor_id=actor_id, env_id=env_id, episode=episode, seed=self.seed, goal=self.goal,
            prompt=self.prompt, objects=list(self.objects), n_objects=len(self.objects),
            episode_return=float(self.episode_return), length=self.length, success=bool(success),
            touched=bool(self.touched), terminated=bool(terminated),
            policy_version_first=self.first_version, policy_version_last=last_version,
            mean_mask_age=self.mask_age_sum / max(1, self.length), mask_timeouts=self.mask_timeouts,
            detector_on_goal=self.detections["goal"], detector_on_distractor=self.detections["distractor"],
            detector_missing=self.detections["missing"], eval=is_eval,
        )


class ChunkBuffer:
    """Steps of one env waiting to be sent as a TrajectoryChunk."""

    def __init__(self, run_id: str, actor_id: int, env_id: int) -> None:
        self.run_id, self.actor_id, self.env_id = run_id, actor_id, env_id
        self.chunk_index = 0
        self.clear()

    def clear(self) -> None:
        self.obs: dict[str, list[np.ndarray]] = {}
        self.actions: list[np.ndarray] = []
        self.log_probs: list[float] = []
        self.values: list[float] = []
        self.rewards: list[float] = []
        self.terminated: list[bool] = []
        self.truncated: list[bool] = []
        self.versions: list[int] = []
        self.mask_age: list[int] = []
        self.truncation_values: list[float] = []
        self.episodes: list[EpisodeSummary] = []
        self.collect_s = 0.0

    def __len__(self) -> int:
        return len(self.actions)

    def add(self, obs: dict[str, np.ndarray], action: np.ndarray, log_prob: float, value: float,
            version: int, mask_age: int) -> None:
        for key, value_array in obs.items():
            self.obs.setdefault(key, []).append(value_array)
        self.actions.append(action)
        self.log_probs.append(log_prob)
        self.values.append(value)
        self.versions.append(version)
        self.mask_age.append(mask_age)

    def add_outcome(self, reward: float, terminated: bool, truncated: bool, truncation_value: float) -> None:
        self.rewards.append(reward)
        self.terminated.append(terminated)
        self.truncated.append(truncated)
        self.truncation_values.append(truncation_value)

    def to_chunk(self, next_value: float) -> TrajectoryChunk:
        chunk = TrajectoryChunk(
            run_id=self.run_id, actor_id=self.actor_id, env_id=self.env_id, chunk_index=self.chunk_index,
            actions=np.asarray(self.actions, np.float32), log_probs=np.asarray(self.log_probs, np.float32),
            values=np.asarray(self.values, np.float32), rewards=np.asarray(self.rewards, np.float32),
            terminated=np.asarray(self.terminated, bool), truncated=np.asarray(self.truncated, bool),
            policy_versions=np.asarray(self.versions, np.int64), mask_age=np.asarray(self.mask_age, np.int32),
            truncation_values=np.asarray(self.truncation_values, np.float32),
            obs={k: np.stack(v) for k, v in self.obs.items()}, next_value=float(next_value),
            episodes=list(self.episodes), collect_s=self.collect_s,
        )
        self.chunk_index += 1
        self.clear()
        return chunk

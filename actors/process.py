"""The actor process: step envs with the newest policy, stream chunks, never wait for peers.

Each loop: take in new weights and mask replies (non-blocking), ask the detector for the
newest frame's mask, act on all envs in one batched forward pass, step them, and send
every full chunk to the learner. It pauses only when the learner has not acknowledged
``actors.max_chunks_in_flight`` chunks (bounded memory) and says so in its stats.
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from actors.cpu_breakdown import CpuBreakdown
from actors.learner_link import LearnerLink, held_chunks_bound
from protocol import keys
from protocol.config import SystemConfig
from protocol.config_loading import add_config_arguments, config_from_args
from protocol.messages import EpisodeReport, EpisodeSummary
from protocol.metric_names import Actor as A
from protocol.role import RoleHarness, setup_logging
from protocol.session import LiveTokens

log = logging.getLogger("gcrl.actor")


def pin_to_cpu(actor_id: int) -> None:
    """Pin this thread, and the threads it starts later, to the (actor_id mod n)-th CPU it may use."""
    if not hasattr(os, "sched_setaffinity"):
        log.warning("actors.pin_cpu: this OS cannot pin a process to a CPU; the actor runs unpinned")
        return
    allowed = sorted(os.sched_getaffinity(0))
    cpu = allowed[actor_id % len(allowed)]
    os.sched_setaffinity(0, {cpu})
    log.info("actor%d pinned to CPU %d (of %s)", actor_id, cpu, allowed)


def env_seed(run_seed: int, actor_id: int, env_index: int, purpose: str = "train", incarnation: int = 0) -> int:
    """Distinct, reproducible seeds per (run, actor, env); evaluation draws from another stream.

    ``incarnation`` counts the actor's restarts and the run's resumptions, so a restarted
    actor plays new episodes instead of replaying its first life's.
    """
    stream = 0 if purpose == "train" else 1
    entropy = [run_seed, stream, actor_id, env_index] + ([incarnation] if incarnation else [])
    return int(np.random.SeedSequence(entropy).generate_state(1)[0])


class Actor:
    """One actor as a role (``protocol.role.Role``): the harness turns :meth:`step`, one batched
    step of every env, and publishes :meth:`figures` at ``actors.stats_interval_s``."""

    role, loop, withdraw_before_close = "actor", "collect loop", False

    def __init__(self, config: SystemConfig, actor_id: int = 0, is_eval: bool = False, max_episodes: int = 0,
                 incarnation: int = 0, on_episode: Callable[[EpisodeSummary], None] | None = None) -> None:
        self.config, self.actor_id, self.incarnation = config, actor_id, incarnation
        self.name = f"actor{actor_id}"
        self.stats_interval_s = config.actors.stats_interval_s
        self.is_eval, self.max_episodes, self.on_episode = is_eval, max_episodes, on_episode
        self.n_envs = config.actors.envs_per_actor
        self.steps = 0
        self.episodes_done = 0
        self.paused_s = 0.0
        self.state = "starting"  # what its stats say: collecting, paused: <why>, stopped
        self._paused_since: float | None = None
        self._told_at = 0.0  # when it last said what a pause waits on
        self.recent: list[EpisodeSummary] = []
        self.detectors_alive: Any = ()  # LiveTokens of the detectors, when the run uses the service
        self.masks: Any = None
        self.timing: Any = None
        self.tracking: Any = None
        self.acting: Any = None  # actors.policy_client: the local forward or the inference service
        self.acted_version = -1  # the policy version of the last step's actions

    def setup(self, harness: RoleHarness) -> int | None:
        """Envs, policy, Zenoh wiring, then the learner's first weights (3: none came)."""
        import torch

        from actors.env_factory import make_envs
        from protocol.devices import pick_device
        from protocol.policy import build_policy
        from protocol.spaces import action_dim, observation_shapes

        config, actor_id = self.config, self.actor_id
        torch.set_num_threads(1)  # many actors share the cores; one thread each scales best
        if config.actors.pin_cpu:
            pin_to_cpu(actor_id)
        # Sampled actions are reproducible too: evaluation draws from its own stream.
        purpose = "eval" if self.is_eval else "train"
        torch.manual_seed(env_seed(config.run.seed, actor_id, 0, purpose, self.incarnation) % 2**63)
        self.harness, self.session, self.stop_event = harness, harness.session, harness.stop
        self.envs = make_envs(config, self.n_envs)  # env.id's env, checked against what this run reads
        log.info("%s: %d x env %s", self.name, self.n_envs, config.env.id)
        device = pick_device(config.actors.device, "actors.device")
        self.policy = build_policy(observation_shapes(config.env), action_dim(config.env), config.learner).to(device)
        self.policy.eval()
        self.cpu = CpuBreakdown()
        self._declare(self.session)

        def held_for(actors: int) -> int:
            return held_chunks_bound(config.actors.max_chunks_in_flight, config.learner.steps_per_update,
                                     config.actors.chunk_steps, actors)

        self.learner = LearnerLink(self.session, config.run.id, actor_id, self.name, self.policy, harness.bad_message,
                                   check_every_s=0.0 if self.is_eval else config.actors.weights_check_s,
                                   max_held=held_for(config.actors.count),
                                   held_for=None if self.is_eval else held_for,
                                   ledger_dir=None if self.is_eval else config.run_dir)
        self.acting = self._policy_client()
        self.masks = self._mask_exchange()
        self.tracking, self.timing = self._mask_timing()
        self.writer = self._archive_writer()
        self.state = "waiting for learner"
        if not self.fetch_initial_weights():
            log.error("%s: no weights from the learner; is `gcrl learner` running for run %r?",
                      self.name, config.run.id)
            return 0 if harness.stop.is_set() else 3
        if config.uses_inference_service and not self.wait_for_inference_service():
            log.error("%s: no inference service came up; is `gcrl inference` running for run %r?",
                      self.name, config.run.id)
            return 0 if harness.stop.is_set() else 3
        log.info("%s collecting with policy version %d (incarnation %d)", self.name, self.version, self.incarnation)
        self._start_episodes()
        self.state = "collecting"
        return None

    # --- Zenoh wiring -------------------------------------------------------------------
    def _declare(self, session: Any) -> None:
        import zenoh

        run = self.config.run.id
        self._subs: list[Any] = []  # the control stop is the harness's: it sets self.stop_event
        self.episode_pub = session.declare_publisher(
            keys.episodes(run, self.actor_id), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.harness.declare_alive()
        if self.config.uses_detector_service:
            self.detectors_alive = LiveTokens(session, keys.liveliness(run, "detector", "*"))
            self._subs.append(self.detectors_alive)

    def _policy_client(self) -> Any:
        from actors.policy_client import InferenceClient, LocalPolicy

        if not self.config.uses_inference_service:
            return LocalPolicy(self.policy, lambda: self.learner.version)
        return InferenceClient(self.session, self.config.run.id, self.actor_id, self.name,
                               self.config.actors.inference_timeout_s, self.stop_event,
                               lambda: self.harness.stats_while_busy(self.status, self.figures, self.stats_interval_s))

    def wait_for_inference_service(self, timeout_s: float = 600.0) -> bool:
        said = [-10.0]

        def waiting(seconds: float) -> None:
            if seconds - said[0] >= 10.0:
                said[0] = seconds
                log.info("%s waiting for an inference service (%.0f s)", self.name, seconds)

        self.state = "waiting for the inference service"
        with self.harness.stats_while_busy(self.status, self.figures, self.stats_interval_s):
            return self.acting.wait_for_service(waiting, timeout_s)

    def _mask_exchange(self) -> Any:
        if not self.config.uses_detector_service:
            return None
        from actors.masks.client import MaskClient
        from actors.masks.exchange import MaskExchange

        client = MaskClient(self.session, self.config.run.id, self.config.actors.mask_timeout_s,
                            frame_encoding=self.config.detector.frame_encoding)
        return MaskExchange(client, self.config, self.actor_id, self.n_envs)

    def _mask_timing(self) -> tuple[Any, Any]:
        """-> (the box tracker or None, when each env asks and waits) for detector masks."""
        if self.masks is None:
            return None, None
        from actors.masks.timing import MaskTiming

        tracking: Any = None
        if self.config.actors.mask_tracking == "lk":
            from actors.masks.flow import MaskTracking

            tracking = MaskTracking(self.config.env.image_size, self.n_envs)
        elif self.config.actors.mask_tracking == "pose":
            from actors.masks.pose import MaskReprojection

            tracking = MaskReprojection(self.config.env.image_size, self.n_envs)
        elif self.config.actors.mask_tracking == "fused":
            from actors.masks.fusion import MaskFusion

            tracking = MaskFusion(self.config.env.image_size, self.n_envs)
        cfg = self.config.actors
        return tracking, MaskTiming(self.masks, cfg.mask_sync, cfg.max_mask_age, tracking,
                                    first_frame_wait=cfg.first_frame == "wait")

    def _archive_writer(self) -> Any:
        cfg = self.config.archive
        if not cfg.enabled or (cfg.only_eval and not self.is_eval):
            return None
        from protocol.archive.writer import RolloutWriter
        from protocol.config_loading import to_dict

        directory = os.path.join(self.config.run_dir, "rollouts")
        return RolloutWriter(directory, self.config.run.id, self.actor_id, to_dict(self.config), cfg,
                             evaluation=self.is_eval)

    # --- flow control -----------------------------------------------------------------
    def fetch_initial_weights(self, timeout_s: float = 600.0) -> bool:
        def waiting(seconds: float) -> None:
            log.info("%s waiting for the learner's weights (%.0f s)", self.name, seconds)

        with self.harness.stats_while_busy(self.status, self.figures, self.stats_interval_s):
            return self.learner.fetch_initial_weights(self.stop_event, waiting, timeout_s)

    @property
    def version(self) -> int:
        return self.learner.version

    def _must_pause(self) -> str:
        if not self.is_eval and self.learner.must_pause(self.config.actors.max_chunks_in_flight):
            # Busy in an update (or a checkpoint) says what it waits for; otherwise it is behind.
            phase = self.learner.learner_phase
            return f"paused: learner {phase}" if phase in ("updating", "checkpointing") else "paused: learner behind"
        if (self.config.actors.on_detector_loss == "pause" and self.config.uses_detector_service
                and self.detectors_alive.seen and not self.detectors_alive):
            return "paused: detector gone"
        return ""

    def _hold_still(self, reason: str) -> None:
        """Bounded memory: one turn of a pause (the loop turns it until the reason goes away)."""
        now = time.monotonic()
        if self._paused_since is None:
            self._paused_since = self._told_at = now
            log.info("%s %s (%d chunks unacknowledged)", self.name, reason, self.learner.unacknowledged())
        elif self.config.run.stall_warn_s and now - self._told_at >= self.config.run.stall_warn_s:
            # Meant (a learner's long update holds receipt back), but say what it waits on.
            self._told_at = now
            log.info("%s still %s after %.0f s: %s", self.name, reason, now - self._paused_since,
                     self.learner.describe_flow(self.config.actors.max_chunks_in_flight))
        self.state = reason
        self.stop_event.wait(0.01)
        self.learner.swap_weights()

    def _resume(self) -> None:
        if self._paused_since is None:
            return
        paused_s = time.monotonic() - self._paused_since
        self.paused_s += paused_s
        self._paused_since = None
        self.state = "collecting"
        log.info("%s resumed after %.1f s", self.name, paused_s)

    # --- stats --------------------------------------------------------------------------
    def status(self) -> str:
        return (self.acting.waiting if self.acting is not None else "") or self.state

    def figures(self) -> dict[str, float]:
        recent = self.recent[-50:]
        figures = {
            A.STEPS: float(self.steps), A.EPISODES: float(self.episodes_done),
            **self.learner.figures(), A.PAUSED_S: self.paused_s,
            A.DETECTORS_ALIVE: float(len(self.detectors_alive)),
            A.SUCCESS_RATE: float(np.mean([e.success for e in recent])) if recent else 0.0,
            A.STEPS_PER_S: self._rate(),
            **self.cpu.figures(),
            **(self.acting.figures() if self.acting is not None else {}),
        }
        if self.masks is not None:
            figures.update(self.masks.figures())
            figures.update(self.timing.figures())
        if self.tracking is not None:
            figures.update(self.tracking.figures())
        return figures

    def _rate(self) -> float:
        now = time.monotonic()
        last_t, last_steps = getattr(self, "_rate_mark", (now, self.steps))
        self._rate_mark = (now, self.steps)
        return (self.steps - last_steps) / (now - last_t) if now > last_t else 0.0

    def close(self) -> None:
        self._resume()  # a pause the stop cut short counts in paused_s
        self.state = "stopped"
        if self.writer is not None:
            self.writer.close()
        for env in self.envs:
            env.close()
        self.learner.close()
        if self.acting is not None:
            self.acting.close()
        for sub in self._subs:
            sub.undeclare()

    # --- the loop -----------------------------------------------------------------------
    def _reset(self, i: int) -> tuple[dict, dict]:
        from actors.rollout import EpisodeTracker

        self.episode_index[i] += 1
        purpose = "eval" if self.is_eval else "train"
        seed = env_seed(self.config.run.seed, self.actor_id, i, purpose, self.incarnation) + self.episode_index[i]
        with self.cpu.part("env"):  # as a bare loop counts it: the env's own work
            obs, info = self.envs[i].reset(seed=seed % 2**31)
        self.trackers[i] = EpisodeTracker(seed=seed % 2**31, goal=info["goal"], prompt=info["prompt"],
                                          objects=list(info["objects"]))
        if self.timing is not None:
            self.timing.start_episode(i, self.envs[i], obs, info, self.episode_index[i])
        return obs, info

    def _observe(self, i: int, obs: dict, info: dict) -> tuple[dict, int]:
        """The observation the policy sees, with the newest mask, and that mask's age."""
        if self.masks is None:  # ground truth: its age is the env's (env.gt_mask_delay_steps makes it late)
            return obs, max(0, int(info.get("mask_age", 0)))
        state, step = self.masks.envs[i], self.trackers[i].length
        obs = dict(obs)
        # With tracking the box is carried onto this frame; its age stays the detection's.
        obs["goal_mask"] = state.mask if self.tracking is None else self.tracking.mask(
            i, state, step, obs["rgb"], info.get("camera_pose"))
        return obs, state.age(step)

    def _start_episodes(self) -> None:
        from actors.rollout import ChunkBuffer

        self.episode_index = [-1] * self.n_envs
        self.trackers: list[Any] = [None] * self.n_envs
        self.buffers = [ChunkBuffer(self.config.run.id, self.actor_id, i) for i in range(self.n_envs)]
        self.current = [self._reset(i) for i in range(self.n_envs)]

    def step(self) -> int | None:
        """One batched step of every env that acts (or a turn of a pause); 0 once evaluation
        has its ``max_episodes``."""
        cfg = self.config
        if self.max_episodes and self.episodes_done >= self.max_episodes:
            return 0
        loop_start = time.monotonic()
        if cfg.actors.weights_poll:
            self.learner.swap_weights()
        reason = self._must_pause()
        if reason:
            self._hold_still(reason)
            return None
        self._resume()
        buffers, current = self.buffers, self.current
        with self.cpu.part("masks"):
            acting = list(range(self.n_envs))
            if self.timing is not None:
                self.timing.exchange(self.envs, current, self.episode_index,
                                     [t.length for t in self.trackers], self.trackers)
                acting = self.timing.acting(self.trackers)  # not those awaiting a first mask
            seen = [self._observe(i, *current[i]) for i in acting]
        if self.stop_event.is_set():
            # The stop may have come while we waited for a mask; what ended the wait (the
            # detector's own 'shutdown', say) belongs to no step.
            return None
        with self.cpu.part("policy"):
            batch = {k: np.stack([o[k] for o, _ in seen]) for k in seen[0][0]}
            answer = self.acting.act(batch, deterministic=cfg.actors.deterministic)
        if answer is None:  # stopped while the inference service did not answer
            return None
        actions, log_probs, values, self.acted_version = answer
        for j, i in enumerate(acting):
            if len(buffers[i]) >= cfg.actors.chunk_steps and not self.is_eval:
                with self.cpu.part("send"):
                    self._send(buffers[i], float(values[j]))
            obs_seen, mask_age = seen[j]
            buffers[i].add(obs_seen, actions[j], float(log_probs[j]), float(values[j]), self.acted_version, mask_age)
        # Every env's physics first, then every env's frames: each run keeps its code warm.
        with self.cpu.part("env"):
            clipped = np.clip(actions, -1.0, 1.0)
            stepped = [self.envs[i].step_deferring_frames(clipped[j]) for j, i in enumerate(acting)]
            for i, (next_obs, _, _, _, info) in zip(acting, stepped):
                self.envs[i].render_frames(next_obs, info)
        cut_short: list[tuple[Any, dict]] = []  # (buffer, final observation) of episodes cut at max_steps
        for j, i in enumerate(acting):
            obs_seen, mask_age = seen[j]
            current[i] = self._after_step(i, obs_seen, actions[j], buffers[i], mask_age, float(log_probs[j]),
                                          float(values[j]), stepped[j], cut_short)
        if cut_short:
            self._value_cut_short(cut_short)
        self.steps += len(acting)
        spent = time.monotonic() - loop_start
        for i in acting:
            buffers[i].collect_s += spent / len(acting)
        return None

    def _after_step(self, i: int, obs_seen: dict, action: np.ndarray, buffer: Any, mask_age: int,
                    log_prob: float, value: float, stepped: tuple, cut_short: list) -> tuple[dict, dict]:
        """Book env ``i``'s step (its outcome, the archive, an episode's end); -> what it sees next.

        An episode cut at max_steps goes on ``cut_short`` with its final observation, for
        :meth:`_value_cut_short` to value in one forward with the others of this step."""
        from protocol.messages import StepRecord

        tracker = self.trackers[i]
        next_obs, reward, terminated, truncated, info = stepped
        if tracker.first_version < 0:
            tracker.first_version = self.version
        tracker.episode_return += float(reward)
        tracker.touched = tracker.touched or bool(info["touched"])
        tracker.mask_age_sum += mask_age
        if self.writer is not None:
            record = StepRecord(
                actor_id=self.actor_id, env_id=i, episode=self.episode_index[i], step=tracker.length,
                action=[float(a) for a in action], reward=float(reward), terminated=bool(terminated),
                truncated=bool(truncated), proprio=[float(p) for p in obs_seen["proprio"]],
                policy_version=self.acted_version, log_prob=log_prob, value=value, mask_age=mask_age,
                success=bool(info["success"]), touched=bool(info["touched"]), distance=float(info["distance"]),
            )
            detection: dict[str, Any] = {}
            if self.masks is not None:
                state = self.masks.envs[i]
                # frame_size is (0, 0) until a first mask came: the writer then keeps camera pixels.
                detection = dict(boxes=state.boxes, box_labels=state.labels, frame_size=state.frame_size,
                                 detector_latency_ms=state.latency_ms if state.replies else None,
                                 refusals=state.take_refusals())
            with self.cpu.part("archive"):
                self.writer.write_step(i, self.episode_index[i], tracker.length, obs_seen, record, **detection)
        tracker.length += 1
        final_seen = self._observe(i, next_obs, info)[0] if terminated or truncated else None
        buffer.add_outcome(float(reward), bool(terminated), bool(truncated), 0.0)
        if final_seen is not None and truncated and not terminated:
            cut_short.append((buffer, final_seen))
        if not (terminated or truncated):
            return next_obs, info
        summary = tracker.summary(self.actor_id, i, self.episode_index[i], bool(info["success"]),
                                  bool(terminated), self.version, self.is_eval)
        buffer.episodes.append(summary)
        self.recent.append(summary)
        self.recent = self.recent[-200:]
        self.episodes_done += 1
        if self.writer is not None:
            self.writer.end_episode(summary, final_seen)
        self.episode_pub.put(EpisodeReport(run_id=self.config.run.id, summary=summary).encode())
        if self.on_episode is not None:
            self.on_episode(summary)
        return self._reset(i)

    def _value_cut_short(self, cut_short: list[tuple[Any, dict]]) -> None:
        """Bootstrap each episode cut at max_steps from the value of its final observation: the
        step's last outcome in its buffer. Envs that start together reach max_steps together,
        so this is one batched forward where one each cost the actor ~1% of its CPU."""
        finals = [final for _, final in cut_short]
        values = self.policy.value({k: np.stack([f[k] for f in finals]) for k in finals[0]})
        for (buffer, _), value in zip(cut_short, values):
            buffer.truncation_values[-1] = float(value)

    def _send(self, buffer: Any, next_value: float) -> None:
        self.learner.send(buffer.to_chunk(next_value))


def main(config: SystemConfig, stop_event: threading.Event | None = None, **options: Any) -> int:
    """Entry point the launcher spawns: one actor until a stop command or signal; ``options``
    are :class:`Actor`'s (``actor_id``, ``is_eval``, ``max_episodes``, ``incarnation``).

    With ``is_eval`` it sends no chunks (episodes are reported on ``keys.episodes``), seeds
    its envs from the evaluation stream, and stops after ``max_episodes`` episodes. The
    launcher gives each restart and resumption its own ``incarnation`` (new env seeds).
    """
    actor = Actor(config, **options)
    return RoleHarness(config, actor.role, actor.name, stop_event=stop_event, log=log).run(actor)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser, connect=True)
    parser.add_argument("--id", type=int, default=0, help="actor id (distinct per actor of a run)")
    parser.add_argument("--incarnation", type=int, default=0,
                        help="raise it when restarting an actor by hand, so it plays new episodes (new env seeds)")


def run(args: argparse.Namespace) -> int:
    config = config_from_args(SystemConfig, args)
    setup_logging(config.run.log_level)
    if args.incarnation < 0:
        raise SystemExit(f"--incarnation {args.incarnation} must be 0 or more")
    return main(config, actor_id=args.id, incarnation=args.incarnation)

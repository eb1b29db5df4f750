"""``gcrl learner``: the PPO learner process.

It takes in TrajectoryChunks from every actor over Zenoh, acknowledges each (actors pause
when too far ahead), gathers ``learner.steps_per_update`` steps, drops samples older
than ``max_policy_lag`` versions, runs one PPO update, publishes the new weights with
the next version, acknowledges the chunks it trained on (actors keep the others to
resend to a restarted learner), and logs metrics. It checkpoints at an interval and at exit, and stops
at ``run.total_steps`` trained, at ``run.time_budget_s``, on a Control "stop", on
SIGINT / SIGTERM, or when ``stop_event`` (the launcher's) is set: always cleanly, with a
final checkpoint and plot.

Threads (see ``learner/exchange.py``): a receiver thread decodes chunks and sends acks, so
actors keep going while the main thread is busy in an update; a queryable thread answers
late actors' requests for the newest weights; the main thread trains, publishes weights
and stats.

Parts, in the order of a cycle (the shape of Sample Factory's learner: wiring apart from
learning, one place that decides what a sample is worth):

- :class:`Learner` set-up: the policy, optimizer and progress, resumed from the
  checkpoint (``learner/checkpoint.py``); :meth:`Learner.setup`: the Zenoh wiring;
- intake: :meth:`Learner.take_in` hands what the inbox received to
  ``learner/intake.py``, the only place that drops duplicates and stale samples;
- :meth:`Learner.update`: schedules, batch, ``ppo_update``, the new weights published;
- :meth:`Learner.save`, and the figures (:meth:`Learner.figures`, the metrics row);
- :meth:`Learner.step`: one turn of the loop (budgets, checkpoint timer, intake or update);
- :func:`main`: the learner run by the role harness (``protocol/role.py``: session, stop
  on a Control stop / SIGINT / SIGTERM / ``stop_event``, liveliness, the loop and its
  stats timer, the last stats after :meth:`Learner.close`).
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

from learner.exchange import POLL_S, ChunkInbox, WeightsServer
from learner.intake import ChunkIntake, marks_from_checkpoint, marks_to_checkpoint
from learner.update_progress import UpdateProgress
from protocol import keys
from protocol.config import SystemConfig
from protocol.config_loading import ConfigError, add_config_arguments, config_from_args, to_dict
from protocol.devices import cpu_flags, pick_device, slow_bfloat16
from protocol.metric_names import PPO, Episodes
from protocol.metric_names import Learner as M
from protocol.role import RoleHarness, setup_logging
from protocol.session import LiveTokens

log = logging.getLogger("gcrl.learner")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser, connect=True)
    parser.add_argument("--resume", action="store_true",
                        help="continue from <run dir>/checkpoints/latest.pt (version and step counts go on)")
    parser.add_argument("--fresh", action="store_true",
                        help="start over in a run directory that holds an earlier run's checkpoints or metrics: "
                             "they are moved to <dir>.old-<timestamp> (nothing is deleted)")


def run(args: argparse.Namespace) -> int:
    """By hand, the learner holds its run directory as ``gcrl launch`` does (under a launcher
    the launcher holds it): one learner per directory, and no new run mixed into an old one."""
    from protocol.run_dir import LEARNER_OUTPUT, claim_run_dir

    config = config_from_args(SystemConfig, args)
    lock = claim_run_dir(config.run_dir, "gcrl learner", resume=args.resume, fresh=args.fresh,
                         patterns=LEARNER_OUTPUT)
    try:
        if lock.moved_aside is not None:
            print(f"--fresh: moved the earlier run to {lock.moved_aside}", flush=True)
        return main(config, resume=args.resume, end_run_at_budget=True)
    finally:
        lock.release()


@dataclass
class Progress:
    """What a checkpoint carries on across launches."""

    version: int = 0
    updates: int = 0
    env_steps: int = 0
    seconds_before: float = 0.0  # trained in earlier launches: a resumed run's clock and budget go on


@dataclass
class Cycle:
    """Timing of the gather-then-update cycle (collection runs on during an update)."""

    started: float = field(default_factory=time.monotonic)
    steps_at_start: int = 0


class UpdateStopped(Exception):
    """The run was asked to stop while an update ran: it ends at the next minibatch."""


class Learner:
    """One learner process as a role (``protocol.role.Role``): set up (resumed), wired to
    Zenoh (:meth:`setup`), one turn of intake or update per :meth:`step`, saving, reporting."""

    role, name, loop, withdraw_before_close = "learner", "learner", "training loop", False

    def __init__(self, config: SystemConfig, resume: bool = False, resume_if_present: bool = False,
                 end_run_at_budget: bool = False) -> None:
        import torch

        from learner.memory import keep_freed_memory
        from learner.ppo import make_optimizer
        from protocol.policy import build_policy
        from protocol.spaces import action_dim, observation_shapes

        self.config, self.cfg = config, config.learner
        self.stats_interval_s = self.cfg.stats_interval_s
        self.end_run_at_budget = end_run_at_budget
        self.budget = ""  # the budget that ended the run, once one has
        if config.logging.wandb:
            from learner.tracking import import_wandb

            import_wandb()  # ConfigError (says how to install it) before anything starts
        os.makedirs(config.run_dir, exist_ok=True)
        torch.manual_seed(config.run.seed)
        if self.cfg.torch_threads:
            torch.set_num_threads(self.cfg.torch_threads)
        log.info(keep_freed_memory(self.cfg.malloc_keep_mib))
        self.device = pick_device(self.cfg.device, "learner.device")
        slow = slow_bfloat16(self.device.type, self.cfg.precision, cpu_flags())
        if slow:
            log.warning(slow)
        self.obs_shapes, self.action_dim = observation_shapes(config.env), action_dim(config.env)
        self.policy = build_policy(self.obs_shapes, self.action_dim, self.cfg).to(self.device)
        self.optimizer = make_optimizer(self.policy, self.cfg)
        self.generator = torch.Generator().manual_seed(config.run.seed)
        self.progress = Progress()
        chunks_done = self._restore(resume, resume_if_present)
        self.intake = ChunkIntake(self.cfg.max_policy_lag, self.cfg.steps_per_update, chunks_done)
        self.status_text = "waiting for actors"  # '': what ``doing`` says (collecting, updating, checkpointing)
        self.doing = UpdateProgress()
        self.last_update: dict[str, float] = {}  # of the last update
        self.launched = time.monotonic()
        self.started = self.launched - self.progress.seconds_before

    def _restore(self, resume: bool, resume_if_present: bool) -> dict[int, tuple[str, int]]:
        """Load the run's checkpoint into policy, optimizer and progress -> what it had done."""
        from learner.checkpoint import load_checkpoint

        if not (resume or resume_if_present):
            return {}
        try:
            checkpoint = load_checkpoint(self.config.run_dir)
        except FileNotFoundError as exc:
            if resume:  # a configuration error (no retry), not a crash
                raise ConfigError(f"--resume: {exc}; without --resume the learner starts a new run") from exc
            log.warning("restarted before the run's first checkpoint: training again from version 0")
            return {}
        self.policy.load_state_dict(checkpoint["policy"])
        self.optimizer.load_state_dict(checkpoint["optimizer"])
        saved = checkpoint["progress"]
        self.progress = Progress(version=int(saved["version"]), updates=int(saved["updates"]),
                                 env_steps=int(saved["env_steps"]), seconds_before=float(saved.get("wall_s", 0.0)))
        log.info("resumed from %s/checkpoints at version %d, %d env steps",
                 self.config.run_dir, self.progress.version, self.progress.env_steps)
        return marks_from_checkpoint(checkpoint)

    # --- wiring ---------------------------------------------------------------------------
    def setup(self, harness: RoleHarness) -> None:
        """Declare everything on the harness's session; version ``progress.version`` goes out,
        then the learner is alive (its liveliness token: actors resend to a learner back)."""
        from learner.metrics import MetricsLog, preload_plotting
        from protocol.ledger import LedgerWriter

        run_id, session = self.config.run.id, harness.session
        self.harness = harness
        # Each learner process has its own id: actors that outlive it know a restarted
        # learner's versions and ack counts start afresh (and resend what it lacks).
        learner_id = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.intake.ledger = LedgerWriter.for_learner(self.config.run_dir, learner_id)
        self.intake.ledger.started(self.progress.version)
        self.weights = WeightsServer(session, run_id, learner_id, congestion=self.cfg.weights_congestion)
        self.inbox = ChunkInbox(session, run_id, self.cfg.steps_per_update, self.obs_shapes,
                                self.action_dim, learner_id)
        self.inbox.version = self.progress.version
        self.inbox.settle(self.intake.done)
        # To tell "none running" from "all paused" when waiting for chunks.
        self.actors_alive = LiveTokens(session, keys.liveliness(run_id, "actor", "*"))
        self.metrics = MetricsLog(self.config.run_dir, config=self.config)  # trackers per config.logging
        threading.Thread(target=preload_plotting, name="preload-plotting", daemon=True).start()
        self.weights.publish(self.policy, self.progress.version)
        harness.declare_alive()
        self.steps_at_start = self.inbox.steps_received
        self.cycle = Cycle(steps_at_start=self.inbox.steps_received)
        self.last_checkpoint = self.last_waiting_log = time.monotonic()
        log.info("learner up: run %s, device %s, version %d published", run_id, self.device, self.progress.version)
        if self.device.type == "cpu":
            self.warn_if_slow()
        return None

    def warn_if_slow(self) -> None:
        """On a CPU, time a few gradient steps; when one update would take over a minute, say
        so once: in the log, and in the stats' notes (the launcher prints them)."""
        from learner.speed_check import could_be_slow, estimate_update_s, slow_update_warning

        if not could_be_slow(self.cfg, self.config.env.image_size):
            return
        with self.harness.stats_while_busy(lambda: "timing a few gradient steps (how long will an update take?)",
                                        self.figures, self.cfg.stats_interval_s):
            estimate = estimate_update_s(self.policy, self.cfg, self.obs_shapes, self.action_dim, self.device)
        log.info("one update estimated at %.1f s here (a few gradient steps timed at start)", estimate)
        warning = slow_update_warning(estimate, self.cfg, self.config.env.image_size, str(self.device))
        if warning:
            log.warning(warning)
            self.harness.notes.append(warning)

    # --- intake ---------------------------------------------------------------------------
    def take_in(self) -> bool:
        """What the inbox received goes to the intake (which judges it) -> whether there was any."""
        chunks = self.inbox.take()
        if chunks:
            self.intake.take_in(chunks, self.progress.version)
            self.inbox.settle(self.intake.done)
            self.status_text = ""
            self.doing.collecting(self.intake.fresh_steps, self.cfg.steps_per_update)
        return bool(chunks)

    # --- the update -----------------------------------------------------------------------
    def update(self) -> None:
        """One PPO update on the gathered batch; the next version goes out; its chunks are done."""
        from learner.ppo import assemble_batch, ppo_update, scheduled

        # Collection runs on while we update, so its rate is what arrived per second over
        # the whole cycle since the last update, not over the gathering alone.
        cycle_s = time.monotonic() - self.cycle.started
        arrived = self.inbox.steps_received - self.cycle.steps_at_start
        self.cycle = Cycle(steps_at_start=self.inbox.steps_received)
        cfg, progress, total_steps = self.cfg, self.progress, self.config.run.total_steps
        batch = assemble_batch(self.intake.chunks, self.intake.keep, progress.version, cfg.gamma,
                               cfg.gae_lambda, self.device, reward_scale=cfg.reward_scale)
        episodes = self.intake.episodes()
        self.metrics.add_episodes(episodes)

        self.status_text = ""
        update_started = time.monotonic()
        lr = scheduled(cfg.learning_rate, cfg.lr_schedule, progress.env_steps, total_steps)
        clip = scheduled(cfg.clip_range, cfg.clip_schedule, progress.env_steps, total_steps)
        self.doing.start_update(progress.version, cfg.epochs, len(batch) // min(cfg.minibatch_size, len(batch)))
        self.inbox.phase = self.doing.phase  # the acks tell paused actors
        # Stats go out from a side thread at their interval however long the update is.
        def minibatch_done(epoch: int, epochs: int, minibatch: int, minibatches: int) -> None:
            self.doing.minibatch_done(epoch, epochs, minibatch, minibatches)
            if self.harness.stop.is_set():  # an update of minutes (224 px on a CPU) must not hold a stop
                raise UpdateStopped(f"epoch {epoch}/{epochs}, minibatch {minibatch}/{minibatches}")

        try:
            with self.harness.stats_while_busy(self.doing.status, self.figures, cfg.stats_interval_s):
                losses = ppo_update(self.policy, self.optimizer, batch, cfg, lr, max(clip, 1e-3), self.generator,
                                    on_minibatch=minibatch_done)
        except UpdateStopped as where:
            log.info("stopping during update v%d -> v%d, at %s: it is left unfinished (the final checkpoint keeps "
                     "the weights as they are, as version %d); its chunks stay unacknowledged, so the actors "
                     "resend them to the next learner", progress.version, progress.version + 1, where,
                     progress.version)
            self.doing.collecting(self.intake.fresh_steps, cfg.steps_per_update)
            return
        update_s = time.monotonic() - update_started
        estimates = self.doing.end_update()

        progress.version += 1
        progress.updates += 1
        progress.env_steps += len(batch)
        self.inbox.version = progress.version
        self.weights.publish(self.policy, progress.version)
        self.last_update = self._update_figures(batch, losses, episodes, arrived / max(cycle_s, 1e-9), update_s)
        self.intake.trained(progress.version)
        # Acknowledged as done only now, after the update that used them.
        self.inbox.settle(self.intake.done)
        self.metrics.log(self.last_update)
        self._log_update()
        if update_s >= 10.0 and estimates:  # how good the time left it said was
            log.info("update %d %s", progress.updates, estimates)
        self.doing.collecting(self.intake.fresh_steps, cfg.steps_per_update)
        self.inbox.phase = self.doing.phase

    def _update_figures(self, batch: Any, losses: dict[str, float], episodes: list[Any],
                        collect_steps_per_s: float, update_s: float) -> dict[str, float]:
        """The metrics.csv row of an update (also the latest update's figures in Stats)."""
        import numpy as np

        from learner.metrics import chunk_figures, episode_figures

        return {
            M.UPDATE: float(self.progress.updates), M.VERSION: float(self.progress.version),
            M.ENV_STEPS: float(self.progress.env_steps), M.WALL_S: time.monotonic() - self.started,
            **losses,
            M.COLLECT_STEPS_PER_S: collect_steps_per_s,
            M.LEARN_STEPS_PER_S: len(batch) / max(update_s, 1e-9),
            M.UPDATE_S: update_s,
            M.LAG_MIN: float(np.min(batch.lags)), M.LAG_MEAN: float(np.mean(batch.lags)),
            M.LAG_MAX: float(np.max(batch.lags)),
            M.SAMPLES_DROPPED_STALE: float(self.intake.samples_dropped),
            M.CHUNKS_IN_BATCH: float(len(self.intake.chunks)),
            **chunk_figures(self.intake.chunks), **episode_figures(episodes), **self.metrics.recent(),
        }

    def _log_update(self) -> None:
        f, progress = self.last_update, self.progress
        success = f.get(Episodes.RECENT_SUCCESS_RATE)
        log.info(
            "update %d (v%d): %d steps trained, lag %.1f (max %d), %d stale samples dropped so far, "
            "%.0f steps/s learning, policy %.4f value %.4f kl %.4f, success %s",
            progress.updates, progress.version, progress.env_steps, f[M.LAG_MEAN], f[M.LAG_MAX],
            self.intake.samples_dropped, f[M.LEARN_STEPS_PER_S], f[PPO.POLICY_LOSS], f[PPO.VALUE_LOSS],
            f[PPO.APPROX_KL], "n/a (no episode ended yet)" if success is None else f"{success:.2f}",
        )

    # --- saving and figures ---------------------------------------------------------------
    def save(self) -> None:
        from learner.checkpoint import save_checkpoint

        progress = {"version": self.progress.version, "updates": self.progress.updates,
                    "env_steps": self.progress.env_steps, "wall_s": time.monotonic() - self.started}
        before = self.doing.checkpointing()
        self.inbox.phase = self.doing.phase
        try:
            with self.harness.stats_while_busy(self.status, self.figures,
                                            self.cfg.stats_interval_s):
                save_checkpoint(self.config.run_dir, self.policy, self.optimizer, progress, to_dict(self.config),
                                chunks_done=marks_to_checkpoint(self.intake.done))
        finally:
            self.doing.resume(before)
            self.inbox.phase = before

    def status(self) -> str:
        return self.status_text or self.doing.status()

    def figures(self) -> dict[str, float]:
        intake, inbox = self.intake, self.inbox
        with inbox.lock:
            rejected = dict(inbox.rejected)
            steps_received, for_another = inbox.steps_received, inbox.for_another_learner
            past_a_gap = inbox.out_of_order
            shared_ids = inbox.shared_ids
        counters = {M.CHUNKS_RECEIVED: intake.received, M.CHUNKS_USED: intake.used,
                    M.CHUNKS_DROPPED: intake.dropped, M.CHUNKS_RESENT: intake.resent,
                    M.CHUNKS_DUPLICATE: intake.duplicates}
        elapsed = max(time.monotonic() - self.launched, 1e-9)
        return {
            **self.last_update, **self.metrics.recent(),
            M.UPDATE: float(self.progress.updates), M.VERSION: float(self.progress.version),
            M.ENV_STEPS: float(self.progress.env_steps),
            M.COLLECT_STEPS_PER_S_OVERALL: (steps_received - self.steps_at_start) / elapsed,
            M.STEPS_RECEIVED: float(steps_received),
            **{name: float(sum(counts.values())) for name, counts in counters.items()},
            **{M.per_actor(name, a): float(n) for name, counts in counters.items() for a, n in counts.items()},
            M.CHUNKS_WAITING: float(intake.waiting()),
            M.CHUNKS_FOR_ANOTHER_LEARNER: float(for_another),
            M.CHUNKS_PAST_A_GAP: float(past_a_gap),
            M.ACTOR_IDS_SHARED: float(shared_ids),
            M.CHUNKS_REJECTED: float(sum(rejected.values())),
            **{M.rejected(reason): float(n) for reason, n in rejected.items()},
            M.SAMPLES_DROPPED_STALE: float(intake.samples_dropped),
            **self.doing.figures(),
        }

    def wait_for_actors(self, now: float, last_log: float) -> float:
        """Say so when no chunk came for ``waiting_log_s`` -> when it last said so."""
        silent_s = now - self.inbox.last_arrival
        if silent_s >= self.cfg.waiting_log_s and now - last_log >= self.cfg.waiting_log_s:
            alive = len(self.actors_alive)
            log.info("waiting for actors: none seen for %.0f s (%d alive%s)", silent_s, alive,
                     ": their stats say why they send nothing" if alive else "")
            # Actors alive and between chunks (a CPU's 224 px chunk takes a while): still collecting.
            self.status_text = "" if alive else f"waiting for actors ({silent_s:.0f} s)"
            last_log = now
        self.harness.stop.wait(POLL_S)
        return last_log

    def step(self) -> None:
        """One turn: the budgets, a checkpoint when due, then what came in, or the update a full
        batch is ready for, or a short wait for actors."""
        run, cfg = self.config.run, self.cfg
        budgets = []
        if self.progress.env_steps >= run.total_steps:
            budgets.append(f"total_steps {run.total_steps} trained")
        if run.time_budget_s and time.monotonic() - self.started >= run.time_budget_s:
            budgets.append(f"time budget {run.time_budget_s:.0f} s spent")
        for budget in budgets:
            self.harness.request_stop(budget)
        if self.harness.stop.is_set():
            self.budget = self.harness.stop_reason if self.harness.stop_reason in budgets else ""
            return None
        now = time.monotonic()
        if now - self.last_checkpoint >= cfg.checkpoint_interval_s:
            self.save()
            self.last_checkpoint = now
        if not self.take_in():
            self.last_waiting_log = self.wait_for_actors(now, self.last_waiting_log)
        elif self.intake.batch_full:
            self.update()  # comes round to the loop's stall watch through stats_while_busy
        return None

    def close(self) -> None:
        """Final checkpoint and plot (the harness then publishes the last stats); at a budget
        with ``end_run_at_budget``, the stop for every role of the run."""
        reason = self.harness.stop_reason or "?"  # none: an exception, logged by whoever catches it
        log.info("stopping (%s): final checkpoint at version %d", reason, self.progress.version)
        self.status_text = f"stopped: {reason}"
        self.save()
        log.info("learning curves: %s", self.metrics.close())
        self.actors_alive.undeclare()
        self.inbox.close()
        self.weights.close()
        if self.budget and self.end_run_at_budget:
            _end_run(self.harness, self.budget)


def main(config: SystemConfig, stop_event: threading.Event | None = None, **options: Any) -> int:
    """The learner until its budget, a stop or a signal; ``options`` are :class:`Learner`'s.
    ``resume``: continue from the run's checkpoint (an error without one);
    ``resume_if_present``: the same when there is one (a restart by the launcher, which may
    come before the first checkpoint). ``end_run_at_budget`` (``gcrl learner`` by hand,
    several hosts): at its budget, tell every role of the run to stop, as ``gcrl launch``
    does on one host."""
    setup_logging(config.run.log_level)
    learner = Learner(config, **options)  # ConfigError: EXIT_CONFIG, before any session
    return RoleHarness(config, learner.role, learner.name, stop_event=stop_event, log=log).run(learner)


def _end_run(role: RoleHarness, budget: str) -> None:
    """The run is over: a stop on its control key for actors and detectors on every host.
    Said three times (it is idempotent): one lost would leave the actors waiting for a
    learner that will not come back."""
    import zenoh

    from protocol.messages import Control

    stop = Control(command="stop", reason=f"the learner's budget is reached: {budget}").encode()
    publisher = role.session.declare_publisher(keys.control(role.run_id),
                                               congestion_control=zenoh.CongestionControl.BLOCK)
    try:
        for _ in range(3):
            publisher.put(stop)
            time.sleep(0.2)
    finally:
        publisher.undeclare()
    log.info("told every role of run %r to stop (%s)", role.run_id, budget)

"""What the learner is doing, said in its stats whatever an update's length.

The learner is always in one phase: ``collecting`` (samples in hand / needed for the next
update), ``updating`` (epoch k of K, minibatch m of M, and the time left at the pace of the
minibatches done so far) or ``checkpointing``. The training thread moves it along
(:meth:`UpdateProgress.minibatch_done` is ``ppo_update``'s ``on_minibatch``); the stats
thread reads it (:meth:`status`, :meth:`figures`), which is why it takes a lock. The
clock is injected, so its estimates are tested without waiting.

At the end of an update, :meth:`end_update` says how good the estimates were: the update's
total length as estimated at 10% and at 50% of its minibatches, against its real length.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from protocol.metric_names import Learner as M
from protocol.progress import about_left

COLLECTING, UPDATING, CHECKPOINTING = M.PHASES
CHECKED_AT = (0.1, 0.5)  # fractions of an update at which its estimate is kept for the end's report


class UpdateProgress:
    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self.lock = threading.Lock()
        self.phase = COLLECTING
        self.samples, self.needed = 0, 0
        self.from_version = 0
        self.epochs = self.minibatches = 0
        self.epoch = self.minibatch = self.done = 0
        self.started = self.first_done_at = self.last_done_at = 0.0
        self.estimates: dict[float, float] = {}  # fraction -> estimated total seconds

    # --- the training thread ----------------------------------------------------------
    def collecting(self, samples: int, needed: int) -> None:
        with self.lock:
            self.phase, self.samples, self.needed = COLLECTING, samples, needed

    def start_update(self, from_version: int, epochs: int, minibatches: int) -> None:
        with self.lock:
            self.phase, self.from_version = UPDATING, from_version
            self.epochs, self.minibatches = epochs, minibatches
            self.epoch = self.minibatch = self.done = 0
            self.started = self.last_done_at = self.clock()
            self.first_done_at = 0.0
            self.estimates = {}

    def minibatch_done(self, epoch: int, epochs: int, minibatch: int, minibatches: int) -> None:
        """``ppo_update``'s ``on_minibatch``: one more gradient step done."""
        now = self.clock()
        with self.lock:
            self.epoch, self.epochs, self.minibatch, self.minibatches = epoch, epochs, minibatch, minibatches
            self.done += 1
            self.first_done_at = self.first_done_at or now
            self.last_done_at = now
            fraction = self.done / max(self.total, 1)
            for mark in CHECKED_AT:
                if fraction >= mark and mark not in self.estimates:
                    left = self._left_at(now)
                    self.estimates[mark] = now - self.started + (left or 0.0)

    def end_update(self) -> str:
        """The update is over -> how its estimates compared with its real length ('' if none were made)."""
        with self.lock:
            real = self.clock() - self.started
            estimates = dict(self.estimates)
        said = [f"{est:.0f} s at {mark:.0%} ({(est - real) / max(real, 1e-9):+.0%})"
                for mark, est in sorted(estimates.items())]
        return f"took {real:.0f} s; estimated {', '.join(said)}" if said else ""

    def checkpointing(self) -> str:
        """-> the phase it interrupted, to go back to with :meth:`resume`."""
        with self.lock:
            before, self.phase = self.phase, CHECKPOINTING
        return before

    def resume(self, phase: str) -> None:
        with self.lock:
            self.phase = phase

    # --- what it says (any thread) ----------------------------------------------------
    @property
    def total(self) -> int:
        return self.epochs * self.minibatches

    def _left_at(self, now: float) -> float | None:
        """Seconds left: the minibatches to go at the pace after the first (which carries the
        update's set-up and the first pass's warm-up), less the time into the current one."""
        if not self.done:
            return None
        if self.done >= 2:
            per = (self.last_done_at - self.first_done_at) / (self.done - 1)
        else:
            per = self.last_done_at - self.started
        return max(per * (self.total - self.done) - (now - self.last_done_at), 0.0)

    def left_s(self) -> float | None:
        with self.lock:
            return self._left_at(self.clock()) if self.phase == UPDATING else None

    def status(self) -> str:
        """'updating v0 -> v1: epoch 3/10, minibatch 5/128, 41%, about 4 min left', 'collecting 2048/8192 samples'."""
        with self.lock:
            phase = self.phase
            if phase == COLLECTING:
                return f"collecting {self.samples}/{self.needed} samples"
            if phase == CHECKPOINTING:
                return "checkpointing"
            fraction = self.done / max(self.total, 1)
            left = self._left_at(self.clock())
            return (f"updating v{self.from_version} -> v{self.from_version + 1}: epoch {max(self.epoch, 1)}/"
                    f"{self.epochs}, minibatch {self.minibatch}/{self.minibatches}, {fraction:.0%}, {about_left(left)}")

    def figures(self) -> dict[str, float]:
        """The phase and its counts, for the learner's Stats (names in ``Learner``)."""
        with self.lock:
            now = self.clock()
            figures = {M.PHASE: float(M.PHASES.index(self.phase)),
                       M.SAMPLES_IN_HAND: float(self.samples), M.SAMPLES_NEEDED: float(self.needed)}
            if self.phase == UPDATING:
                left = self._left_at(now)
                figures.update({
                    M.UPDATE_EPOCH: float(self.epoch), M.UPDATE_EPOCHS: float(self.epochs),
                    M.UPDATE_MINIBATCH: float(self.minibatch), M.UPDATE_MINIBATCHES: float(self.minibatches),
                    M.UPDATE_FRACTION: self.done / max(self.total, 1),
                    M.UPDATE_ELAPSED_S: now - self.started,
                    M.UPDATE_LEFT_S: -1.0 if left is None else left,
                })
            return figures

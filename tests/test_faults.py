"""Faults on real processes: each role dies or hangs; the run goes on and says what it kept."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from actors.learner_link import held_chunks_bound
from deploy.ledger import describe, reconcile
from testkit.launching import Run
from testkit.poll import eventually, wait_until

FAST_FAULTS = ["zenoh.lease_s=3.0", "run.total_steps=1000000", "run.time_budget_s=240",
               "learner.checkpoint_interval_s=2", "actors.mask_timeout_s=0.5"]


def test_detector_death_actors_continue_then_use_it_again(tmp_path: Path) -> None:
    run = Run(tmp_path, "detdeath", FAST_FAULTS + ["actors.count=1"])
    try:
        wait_until(lambda: run.monitor.figure("actor", "actor0", "mask_replies") > 20, 120, "masks to flow")
        os.kill(run.pid("detector"), signal.SIGKILL)
        steps_at_kill = run.monitor.figure("actor", "actor0", "steps")
        # Timeouts or no_service, as Zenoh learns of the death: mask_errors counts every kind.
        wait_until(lambda: run.monitor.figure("actor", "actor0", "mask_errors") > 0, 30,
                 "the actor to count masks it did not get")
        wait_until(lambda: run.restarts("detector") == 1, 30, "the detector restart")
        replies_after_restart = run.monitor.figure("actor", "actor0", "mask_replies")
        wait_until(lambda: run.monitor.figure("actor", "actor0", "mask_replies") > replies_after_restart + 20, 90,
                 "masks from the restarted detector")
        assert run.monitor.figure("actor", "actor0", "steps") > steps_at_kill, "the actor stopped stepping"
    finally:
        out = run.stop()
    assert "restarting (1/3) detector exited with code -9" in out


def test_detector_death_pauses_actors_when_asked(tmp_path: Path) -> None:
    run = Run(tmp_path, "detpause", FAST_FAULTS + ["actors.count=1", "actors.on_detector_loss='pause'"])
    try:
        wait_until(lambda: run.monitor.figure("actor", "actor0", "mask_replies") > 20, 120, "masks to flow")
        os.kill(run.pid("detector"), signal.SIGKILL)
        wait_until(lambda: "paused: detector gone" in run.log("actor0"), 30, "the actor to pause")
        wait_until(lambda: "resumed after" in run.log("actor0").split("paused: detector gone")[-1], 90,
                 "the actor to resume once the detector is back")
    finally:
        run.stop()


def test_learner_death_pauses_actors_and_restart_resumes(tmp_path: Path) -> None:
    run = Run(tmp_path, "learnerdeath", FAST_FAULTS + ["actors.count=2", "actors.max_chunks_in_flight=2"])
    try:
        wait_until(lambda: run.monitor.figure("learner", "learner", "version") >= 3, 150, "a few updates")
        # latest.pt appears by rename once whole; "*" would also match the .tmp being written,
        # and a kill then leaves no checkpoint to resume from.
        wait_until(lambda: (run.run_dir / "checkpoints" / "latest.pt").is_file(), 30, "a finished checkpoint")
        os.kill(run.pid("learner"), signal.SIGKILL)
        def actor0_stats():
            with run.monitor.lock:
                return run.monitor.stats.get(("actor", "actor0"))

        # Stats come every 2 s. The first paused report may predate the kill, and acks the old
        # learner sent just before it died may still free room. So judge what a user relies on,
        # bounded memory: until the new learner's weights are taken, no report shows more chunks
        # unacknowledged than flow control allows, or more held than the actor's bound.
        wait_until(lambda: actor0_stats().status == "paused: learner behind", 60, "actor0 to pause (bounded buffer)")
        max_held = held_chunks_bound(2, steps_per_update=128, chunk_steps=32, actors=2)  # testkit.launching.TINY's
        for _ in range(3):
            time.sleep(2.5)
            later = actor0_stats()
            if later.figures["learner_restarts"] == 1:
                break  # it went on because the restarted learner's weights came
            assert later.figures["chunks_unacknowledged"] <= 2 + 1, later
            assert later.figures["chunks_held"] <= max_held, later
        assert later.figures["chunks_written_off"] == 0, later
        wait_until(lambda: run.restarts("learner") == 1, 30, "the learner restart")
        wait_until(lambda: "resumed from" in run.log("learner"), 90, "the learner to resume from its checkpoint")
        for actor in ("actor0", "actor1"):
            wait_until(lambda a=actor: "learner restarted" in run.log(a), 90, f"{actor} to take the new learner's weights")
        version_after = run.monitor.figure("learner", "learner", "version")
        wait_until(lambda: run.monitor.figure("learner", "learner", "version") >= version_after + 2, 150,
                 "training to continue after the restart")
    finally:
        out = run.stop()
    assert "restarting (1/3) learner exited with code -9" in out
    # Every chunk accounted for by identity, the killed learner's batch included (resent to
    # its successor): no chunk trained on twice, none taken in and lost.
    ledger = reconcile(run.run_dir)
    assert ledger["processes"]["learner"] == 2, describe(ledger)
    assert ledger["total"]["used"] > 0 and ledger["holds"], describe(ledger)


def test_hung_actor_is_noticed_by_name_and_replaced(tmp_path: Path) -> None:
    run = Run(tmp_path, "hang", FAST_FAULTS + ["actors.count=1"])
    try:
        wait_until(lambda: "collecting with policy version" in run.log("actor0"), 120, "actor0 to collect")
        victim = run.pid("actor0")
        stopped_at = time.monotonic()
        os.kill(victim, signal.SIGSTOP)
        wait_until(lambda: run.restarts("actor0") == 1, 40, "the hung actor to be noticed")
        noticed_after = time.monotonic() - stopped_at
        assert noticed_after < 3.0 + 3.0 + 15.0, noticed_after  # lease to notice + lease grace + polling
        wait_until(lambda: run.log("actor0").count("collecting with policy version") >= 2, 90,
                 "the replacement actor to collect")
        assert "(incarnation 1)" in run.log("actor0"), "the replacement must play new episodes (new env seeds)"
    finally:
        out = run.stop()
    assert "actor0 (pid" in out and "hung or stopped" in out, out[-3000:]


def test_an_actor_blocked_in_its_mask_wait_is_named_with_the_call_and_restarted(tmp_path: Path) -> None:
    # A detector that holds every batch (a hung model) and an actor that waits for each mask
    # for ten minutes: alive, its token present, and going nowhere. The detector's own batch
    # loop is held too, and is named and restarted the same way.
    run = Run(tmp_path, "blocked", FAST_FAULTS + [
        "actors.count=1", "detector.backend='refusing'", "detector.refuse_kind='never_answer'",
        "detector.refuse_prob=1.0", "actors.mask_sync='block'", "actors.mask_timeout_s=600",
        "run.stall_warn_s=3", "run.restart_stalled_after_s=12"])
    try:
        wait_until(lambda: run.restarts("actor0") >= 1, 180, "the blocked actor to be restarted")
        # The old process is stuck in a wait that SIGTERM does not end, so the restart goes
        # through the stop's grace and SIGKILL before the new one spawns; beside another test
        # worker that took over 60 s once (alone: 18 s).
        assert "(incarnation 1)" in run.log("actor0") or eventually(
            lambda: "(incarnation 1)" in run.log("actor0"), 180), "the replacement actor did not start"
    finally:
        out = run.stop()
    named = [line for line in out.splitlines() if line.startswith("actor0 (pid") and "blocked in" in line]
    assert named, out[-3000:]
    assert "in wait" in named[0] and "restarted if still held after 12 s" in named[0], named[0]
    kills = [line for line in out.splitlines() if "killing it to restart" in line]
    assert any(line.startswith("actor0") for line in kills), out[-3000:]
    print("\n".join(named + kills))  # what the user reads (pytest -rP shows it)

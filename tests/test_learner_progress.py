"""The learner says what it is doing inside a long update (issue 35).

A real learner (in a thread, on loopback Zenoh) is fed one batch by the test playing two
actors; its update is held at chosen minibatches by a gate on its progress report (the
injected delay). While it is held, stats must keep coming, carry the progress fields, and
the live view and the launcher's line must show the epoch and the time left; the acks must
tell paused actors the learner is updating. No assertion waits on a clock: each waits for
messages to arrive, with generous deadlines for a loaded machine.
"""

from __future__ import annotations

import io
import threading
import uuid
from types import SimpleNamespace

import pytest
from rich.console import Console
from test_learner_process import FakeActors, wait_until

from deploy.live_view import RunMonitor, learner_doing, new_notes, render_table
from learner.speed_check import (
    SLOW_UPDATE_S,
    estimate_update_s,
    gradient_steps,
    slow_update_warning,
)
from learner.update_progress import UpdateProgress
from protocol.config import SystemConfig
from protocol.config_loading import load_config
from protocol.metric_names import Learner as M
from protocol.progress import about_left, duration, time_left
from protocol.session import free_port

pytestmark = pytest.mark.timeout(300)


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


# --- the estimate, with an injected clock ---------------------------------------------------
def test_time_left_is_said_as_an_estimate():
    assert time_left(30.0, 3, 10) == pytest.approx(70.0) and time_left(5.0, 0, 10) is None
    assert duration(4.2) == "4 s" and duration(42) == "40 s" and duration(250) == "4 min"
    assert duration(3900) == "65 min" and duration(6000) == "1 h 40 min"
    assert about_left(250) == "about 4 min left" and about_left(None) == "time left not known yet"


def test_update_progress_estimates_the_time_left_from_the_minibatches_done():
    clock = Clock()
    progress = UpdateProgress(clock)
    progress.collecting(2048, 8192)
    assert progress.status() == "collecting 2048/8192 samples"
    assert progress.figures()[M.PHASE] == M.PHASES.index("collecting")
    progress.start_update(0, epochs=10, minibatches=4)
    clock.now += 20.0  # the first minibatch carries the set-up: left out of the pace
    progress.minibatch_done(1, 10, 1, 4)
    for minibatch in (2, 3, 4):
        clock.now += 5.0
        progress.minibatch_done(1, 10, minibatch, 4)
    clock.now += 5.0
    progress.minibatch_done(2, 10, 1, 4)  # 5 of 40 done, 5 s each
    clock.now += 2.0  # into the next one
    assert progress.left_s() == pytest.approx(35 * 5.0 - 2.0)
    assert progress.status() == "updating v0 -> v1: epoch 2/10, minibatch 1/4, 12%, about 3 min left"
    figures = progress.figures()
    assert figures[M.UPDATE_EPOCH] == 2 and figures[M.UPDATE_EPOCHS] == 10
    assert figures[M.UPDATE_MINIBATCH] == 1 and figures[M.UPDATE_MINIBATCHES] == 4
    assert figures[M.UPDATE_FRACTION] == pytest.approx(5 / 40) and figures[M.UPDATE_ELAPSED_S] == pytest.approx(42.0)
    for _ in range(35):
        clock.now += 5.0
        progress.minibatch_done(10, 10, 4, 4)
    before = progress.checkpointing()
    assert progress.status() == "checkpointing" and progress.figures()[M.PHASE] == 2
    progress.resume(before)
    report = progress.end_update()
    # real: 20 + 39 x 5 + the 2 s pause = 217 s; at 10% (4 done, at 35 s) it said 35 + 36 x 5 = 215;
    # at 50% (20 done, at 117 s, the pause in the pace: 97 s / 19) 117 + 20 x 5.1 = 219
    assert report == "took 217 s; estimated 215 s at 10% (-1%), 219 s at 50% (+1%)", report


# --- the start-up warning -------------------------------------------------------------------
def test_the_speed_check_times_real_gradient_steps_and_warns_with_the_settings():
    from protocol.policy import build_policy
    from protocol.spaces import action_dim, observation_shapes

    config = load_config(SystemConfig, overrides=["env.image_size=36", "learner.hidden=16",
                                                  "learner.steps_per_update=8192", "learner.minibatch_size=64",
                                                  "learner.epochs=10"])
    shapes, actions = observation_shapes(config.env), action_dim(config.env)
    policy = build_policy(shapes, actions, config.learner)
    before = [p.detach().clone() for p in policy.parameters()]
    ticks = iter(range(1000))  # an injected clock: every read one second later
    estimate = estimate_update_s(policy, config.learner, shapes, actions, "cpu", clock=lambda: float(next(ticks)))
    assert gradient_steps(config.learner) == 1280 and estimate == pytest.approx(1280.0)
    assert all((p == b).all() for p, b in zip(policy.parameters(), before)), "the check trained the real policy"
    warning = slow_update_warning(estimate, config.learner, 224, "cpu")
    for said in ("about 21 min", "224 px", "8192 samples", "10 epochs", "minibatches of 64",
                 "deploy/setup.sh gpu", "deploy/configs/cpu_learn.toml"):
        assert said in warning, (said, warning)
    assert slow_update_warning(SLOW_UPDATE_S - 1, config.learner, 224, "cpu") == ""


# --- the actor's side -----------------------------------------------------------------------
def test_an_actor_paused_behind_an_updating_learner_says_so():
    from test_learner_link import RUN, sample, started_link

    from actors.process import Actor
    from protocol import keys
    from protocol.messages import ChunkAck

    session, link = started_link()
    ack = ChunkAck(actor_id=0, chunks_received=2, policy_version=0, learner_id="L1", learner_phase="updating")
    session.callbacks[keys.chunk_acks(RUN, 0)](sample(ack.encode()))
    assert link.learner_phase == "updating"
    actor = SimpleNamespace(is_eval=False, config=load_config(SystemConfig),
                            learner=SimpleNamespace(must_pause=lambda _: True, learner_phase=link.learner_phase))
    assert Actor._must_pause(actor) == "paused: learner updating"
    session.token(False)  # the learner is gone: whatever it said last, it is not updating now
    actor.learner.learner_phase = link.learner_phase
    assert Actor._must_pause(actor) == "paused: learner behind"


# --- a learner held inside its update -------------------------------------------------------
class Gate:
    """Holds the learner's update after the minibatches named (its progress report is the hook)."""

    def __init__(self, hold_after: set[int]) -> None:
        self.hold_after, self.done = hold_after, 0
        self.held = threading.Event()
        self.go = threading.Event()

    def install(self, monkeypatch: pytest.MonkeyPatch) -> None:
        real = UpdateProgress.minibatch_done
        gate = self

        def minibatch_done(progress: UpdateProgress, *args: int) -> None:
            real(progress, *args)
            gate.done += 1
            if gate.done in gate.hold_after:
                gate.go.clear()
                gate.held.set()
                assert gate.go.wait(120), "the test never let the update go on"

        monkeypatch.setattr(UpdateProgress, "minibatch_done", minibatch_done)

    def release(self) -> None:
        self.held.clear()
        self.go.set()


def test_stats_keep_coming_during_a_long_update_with_its_progress(tmp_path, monkeypatch):
    port = free_port()
    run_id = f"progress-{uuid.uuid4().hex[:8]}"
    config = load_config(SystemConfig, overrides=[
        f"run.id='{run_id}'", f"run.dir='{tmp_path / 'run'}'", "run.total_steps=100000", "run.log_level='WARNING'",
        "env.image_size=36", "env.control='ee_delta'",
        "learner.steps_per_update=64", "learner.minibatch_size=16", "learner.epochs=3",  # 3 x 4 minibatches
        "learner.hidden=16", "learner.stats_interval_s=0.2", "learner.torch_threads=1",
        f"zenoh.connect=['tcp/127.0.0.1:{port}']", "zenoh.gossip_scouting=false",
    ])
    gate = Gate(hold_after={1, 6})
    gate.install(monkeypatch)
    actors = FakeActors(config, port)
    monitor = RunMonitor(actors.session, run_id)  # what the launcher's live view reads
    stop = threading.Event()
    from learner.process import main as learner_main

    learner = threading.Thread(target=learner_main, args=(config,), kwargs={"stop_event": stop}, daemon=True)
    learner.start()
    try:
        wait_until(lambda: actors.latest_version() == 0, 60, "version 0")
        actors.send_chunk(0, 0)
        wait_until(lambda: actors.last_status().startswith("collecting 32/64 samples"), 30,
                   "'collecting 32/64 samples' after one chunk")
        assert actors.last_figures()[M.SAMPLES_IN_HAND] == 32 and actors.last_figures()[M.SAMPLES_NEEDED] == 64
        actors.send_chunk(1, 0)

        # Held after minibatch 1 of 12: the update goes nowhere, yet stats keep coming.
        assert gate.held.wait(60), "the update never started"
        with actors.lock:
            seen = len(actors.stats)
        wait_until(lambda: len(actors.stats) >= seen + 3, 30, "three more stats while the update is held")
        status, figures = actors.last_status(), actors.last_figures()
        assert status.startswith("updating v0 -> v1: epoch 1/3, minibatch 1/4, 8%, about "), status
        assert status.endswith(" left"), status
        assert figures[M.PHASE] == M.PHASES.index("updating") and figures[M.UPDATE_EPOCHS] == 3
        assert figures[M.UPDATE_MINIBATCH] == 1 and figures[M.UPDATE_MINIBATCHES] == 4
        assert figures[M.UPDATE_FRACTION] == pytest.approx(1 / 12) and figures[M.UPDATE_LEFT_S] >= 0
        # Acks tell paused actors why: the learner is updating.
        with actors.lock:
            acks_before = len(actors.acks[0])
        wait_until(lambda: len(actors.acks[0]) > acks_before, 30, "an ack during the update")
        with actors.lock:
            assert actors.acks[0][-1].learner_phase == "updating"
        # The live view's learner row and the launcher's line show it.
        wait_until(lambda: learner_doing(monitor).startswith("learner updating v0 -> v1: epoch 1/3"), 30,
                   "the live view's monitor to hear the learner updating")
        console = Console(file=io.StringIO(), width=400, record=True)
        process = SimpleNamespace(role="learner", name="learner", process=None, alive=True, gave_up=False,
                                  exitcode=None, restarts=0)
        console.print(render_table(monitor, [process], 12.0, 100000))
        row = console.export_text()
        assert "updating v0 -> v1: epoch 1/3, minibatch 1/4, 8%, about" in row and " left" in row, row

        # On to minibatch 6: epoch 2's second; the stats follow.
        gate.release()
        wait_until(lambda: gate.held.is_set(), 60, "the update to reach minibatch 6")
        wait_until(lambda: "epoch 2/3, minibatch 2/4, 50%" in actors.last_status(), 30, "stats of minibatch 6")
        wait_until(lambda: "epoch 2/3, minibatch 2/4, 50%" in learner_doing(monitor), 30, "the monitor at epoch 2")

        gate.release()
        wait_until(lambda: actors.newest_version() == 1, 60, "version 1 after the update")
        wait_until(lambda: actors.last_status() == "collecting 0/64 samples", 30, "back to collecting")
        assert M.UPDATE_EPOCH not in actors.last_figures()
        assert new_notes(monitor, set()) == [], "a tiny update here is not slow: no warning"
    finally:
        gate.release()
        stop.set()
        learner.join(60)
        monitor.close()
        actors.close()
    assert not learner.is_alive()


def test_only_an_update_that_could_take_a_minute_is_timed_at_start() -> None:
    from learner.speed_check import could_be_slow
    from protocol.config import SystemConfig
    from protocol.config_loading import load_config

    paper = load_config(SystemConfig, "deploy/configs/paper.toml", [])
    cpu = load_config(SystemConfig, "deploy/configs/cpu_learn.toml", [])
    smoke = load_config(SystemConfig, "deploy/configs/smoke.toml", [])
    assert could_be_slow(paper.learner, paper.env.image_size)
    assert not could_be_slow(cpu.learner, cpu.env.image_size)
    assert not could_be_slow(smoke.learner, smoke.env.image_size)

"""The role harness (protocol/role.py) over a real Zenoh session on loopback."""

from __future__ import annotations

import logging
import os
import signal
import threading
import time

import pytest

from protocol import keys
from protocol.config_loading import with_settings
from protocol.messages import Control, Stats
from protocol.role import RoleHarness, interrupt_on_signals, should_log
from testkit.poll import eventually


def test_a_control_stop_stops_it_and_malformed_ones_are_counted_not_obeyed(loopback_config, peer_session, caplog):
    seen: list[str] = []
    with RoleHarness(loopback_config, "actor", "actor0", on_bad_message=seen.append) as role:
        peer = peer_session(loopback_config)
        control = keys.control(loopback_config.run.id)
        # Zenoh gives no signal that the link carries our subscription yet: resend until heard.
        with caplog.at_level(logging.WARNING, logger="gcrl.actor"):
            assert eventually(lambda: peer.put(control, b"not a message") or bool(role.bad_messages["control"]))
        assert not role.stop.is_set()
        assert seen and set(seen) == {"control"} and len(seen) == role.bad_messages["control"]
        assert "malformed control message" in caplog.text
        peer.put(control, Control(command="stop", reason="test").encode())
        assert role.stop.wait(10.0)
        assert role.stop_reason == "control stop"
    assert role.session is None, "the session it opened is closed on the way out"


def test_liveliness_is_held_from_declare_alive_until_exit_and_stats_carry_role_and_name(loopback_config, peer_session):
    peer = peer_session(loopback_config)
    run = loopback_config.run.id
    received: list[Stats] = []
    sub = peer.declare_subscriber(keys.stats(run, "detector", "*"),
                                  lambda s: received.append(Stats.decode(s.payload.to_bytes())))

    def alive() -> list[str]:
        return [str(r.ok.key_expr) for r in peer.liveliness().get(keys.liveliness(run, "*", "*"), timeout=2.0)
                if r.ok is not None]

    with RoleHarness(loopback_config, "detector", "det0") as role:
        assert alive() == []
        role.declare_alive()
        assert eventually(lambda: alive() == [keys.liveliness(run, "detector", "det0")])
        assert eventually(lambda: role.publish_stats("serving", {"x": 1.0}) or bool(received))
        assert (received[0].role, received[0].name, received[0].status) == ("detector", "det0", "serving")
        assert received[0].figures == {"x": 1.0} and received[0].pid == os.getpid()
    assert eventually(lambda: alive() == [])
    sub.undeclare()


def test_sigterm_and_sigint_become_the_stop_event_and_the_old_handlers_come_back(loopback_config):
    def mine(*_):
        raise AssertionError("the harness's handler should be the one installed")

    before = signal.signal(signal.SIGTERM, mine)
    # Whatever SIGINT did before (SIG_IGN in a background job, default_int_handler in a terminal).
    sigint_before = signal.getsignal(signal.SIGINT)
    try:
        for sig, name in ((signal.SIGTERM, "SIGTERM"), (signal.SIGINT, "SIGINT")):
            stop = threading.Event()
            with RoleHarness(loopback_config, "learner", "learner", stop_event=stop) as role:
                os.kill(os.getpid(), sig)
                assert stop.wait(10.0), f"{name} did not set the stop event"
                assert role.stop_reason == name
            assert signal.getsignal(signal.SIGTERM) is mine
            assert signal.getsignal(signal.SIGINT) is sigint_before
    finally:
        signal.signal(signal.SIGTERM, before)


def test_the_callers_stop_event_is_the_stop_and_a_thread_leaves_signals_alone(loopback_config):
    stop = threading.Event()
    result: dict[str, object] = {}

    def in_a_thread() -> None:
        with RoleHarness(loopback_config, "actor", "actor1", stop_event=stop) as role:
            result["handler"] = signal.getsignal(signal.SIGTERM)
            result["stopped"] = role.stop.wait(10.0)
            result["reason"] = role.stop_reason

    before = signal.getsignal(signal.SIGTERM)
    thread = threading.Thread(target=in_a_thread)
    thread.start()
    stop.set()
    thread.join(20.0)
    assert result == {"handler": before, "stopped": True, "reason": "stop_event"}


def test_supervisors_get_sigterm_as_keyboard_interrupt_and_their_handlers_back():
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt), interrupt_on_signals():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(10.0)
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before


def test_bad_messages_are_logged_at_a_bounded_rate():
    logged = [n for n in range(1, 5001) if should_log(n)]
    assert logged == list(range(1, 11)) + [1000, 2000, 3000, 4000, 5000]


def test_stats_keep_coming_while_the_role_is_busy_in_one_long_call(loopback_config, peer_session):
    peer = peer_session(loopback_config)
    received: list[Stats] = []
    sub = peer.declare_subscriber(keys.stats(loopback_config.run.id, "learner", "learner"),
                                  lambda s: received.append(Stats.decode(s.payload.to_bytes())))
    calls = iter(range(1_000_000))
    with RoleHarness(loopback_config, "learner", "learner") as role:
        with role.stats_while_busy(lambda: f"updating ({next(calls)})", lambda: {"version": 3.0}, 0.01):
            # The "long call": this thread does nothing until several stats have gone out.
            assert eventually(lambda: len({s.status for s in received}) >= 3)
        assert not [t for t in threading.enumerate() if t.name == "learner-stats-while-busy"], \
            "the side thread ends with the block"
    sub.undeclare()
    busy = [s for s in received if s.status.startswith("updating")]
    assert len(busy) >= 3 and all(s.figures == {"version": 3.0} for s in busy)


def test_freed_heap_pages_go_back_to_the_os():
    # What a burst of messages does to a role: many mid-sized buffers, then freed. Without
    # malloc_trim glibc keeps most of those pages; the harness releases them on its stats timer.
    from protocol.role import release_freed_memory

    def rss_mb() -> float:
        line = next(x for x in open("/proc/self/status") if x.startswith("VmRSS:"))
        return int(line.split()[1]) / 1024

    keep = [bytes(1000 + i % 7) for i in range(150_000)]  # about 150 MB in malloc'd blocks
    pins = keep[::5000]  # a few survivors scattered through the heap, as live objects would be
    del keep
    before = rss_mb()
    assert release_freed_memory()
    assert rss_mb() < before - 50, "malloc_trim gave back less than a third of the freed 150 MB"
    assert pins


# --- stalls: a loop that stops coming round is reported, with the line it waits on ----------

class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _a_backend_that_never_answers(release: threading.Event) -> None:
    release.wait()


def _blocked_thread() -> tuple[threading.Thread, threading.Event]:
    release = threading.Event()
    thread = threading.Thread(target=_a_backend_that_never_answers, args=(release,), daemon=True)
    thread.start()
    return thread, release


def test_a_loop_quiet_past_the_limit_is_warned_of_with_its_stack_then_again_then_back(caplog):
    from protocol.stall_watch import StallWatch

    clock = FakeClock()
    thread, release = _blocked_thread()
    try:
        watch = StallWatch("actor0's collect loop", 10.0, thread, clock=clock, log=logging.getLogger("gcrl.t"))
        clock.now = 9.9
        assert watch.check() is None
        with caplog.at_level(logging.INFO, logger="gcrl.t"):
            clock.now = 10.5
            stall = watch.check()
            assert stall is not None and stall.quiet_s == 10.5
            assert "_a_backend_that_never_answers" in stall.stack and "in wait" in stall.where
            clock.now = 15.0
            assert watch.check() is not None  # the same stall: no second warning yet
            clock.now = 21.0
            assert watch.check() is not None  # ten seconds on: warned again
            warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
            assert len(warnings) == 2 and all("_a_backend_that_never_answers" in w for w in warnings)
            assert warnings[0].startswith("actor0's collect loop has not come round for 10 s")
            clock.now = 22.0
            watch.came_round()
            clock.now = 23.0
            assert watch.check() is None
            assert "actor0's collect loop moves again, after 22 s" in caplog.text
        assert watch.stalls == 1
    finally:
        release.set()


def test_a_loop_that_came_round_between_two_checks_is_a_new_stall_and_zero_never_warns():
    from protocol.stall_watch import StallWatch

    clock = FakeClock()
    watch = StallWatch("loop", 5.0, clock=clock)
    clock.now = 6.0
    assert watch.check() is not None
    clock.now = 7.0
    watch.came_round()  # it moved once, then went quiet again before the next check
    clock.now = 13.0
    assert watch.check() is not None and watch.stalls == 2
    never = StallWatch("loop", 0.0, clock=clock)
    clock.now = 1e6
    assert never.check() is None and never.stalls == 0


def test_a_slow_turn_raises_the_limit_to_three_times_it_and_zero_stays_off():
    from protocol.stall_watch import StallWatch

    clock = FakeClock()
    watch = StallWatch("det0's batch loop", 30.0, clock=clock)
    watch.expect(5.0)  # a batch of 5 s: within the limit, which stays
    assert watch.after_s == 30.0
    watch.expect(40.0)  # G.DINO on a CPU: 40 s a batch is slow, not stalled
    clock.now = 100.0
    assert watch.after_s == 120.0 and watch.check() is None
    clock.now = 121.0
    assert watch.check() is not None, "a backend that never returns is still told"
    off = StallWatch("loop", 0.0, clock=clock)
    off.expect(40.0)
    assert off.after_s == 0.0


def test_a_stalled_loop_is_published_as_stalled_with_where_it_waits(loopback_config, peer_session):
    loopback_config = with_settings(loopback_config, {"run.stall_warn_s": 0.2})
    peer = peer_session(loopback_config)
    received: list[Stats] = []
    sub = peer.declare_subscriber(keys.stats(loopback_config.run.id, "detector", "det0"),
                                  lambda s: received.append(Stats.decode(s.payload.to_bytes())))
    thread, release = _blocked_thread()
    try:
        with RoleHarness(loopback_config, "detector", "det0") as role:
            watch = role.watch_loop("batch loop", thread)
            # The thread never comes round until released: the stall only grows, whatever the load.
            assert eventually(lambda: any(s.status.startswith("stalled") for s in received), 30.0), received
            stalled = next(s for s in received if s.status.startswith("stalled"))
            assert "det0's batch loop: threading.py" in stalled.status and "in wait" in stalled.status
            assert stalled.figures["loop_stalls"] == 1.0
            release.set()
            watch.came_round()
            role.publish_stats("serving", {"x": 1.0})
            assert eventually(lambda: received[-1].status == "serving")
            assert received[-1].figures == {"x": 1.0, "loop_stalls": 1.0}
        assert not [t for t in threading.enumerate() if t.name == "detector-stall-watch"]
    finally:
        release.set()
        sub.undeclare()


def test_sigusr1_writes_every_threads_stack_to_the_roles_log(loopback_config, tmp_path):
    import subprocess
    import sys

    script = f"""
import sys, threading
from protocol.config import SystemConfig, RunConfig, ZenohConfig
from protocol.role import RoleHarness
config = SystemConfig(run=RunConfig(id="usr1"), zenoh=ZenohConfig(listen={loopback_config.zenoh.listen!r},
                                                                   gossip_scouting=False))
def waiting_in_the_main_loop():
    print("ready", flush=True)
    threading.Event().wait()
with RoleHarness(config, "actor", "actor0"):
    waiting_in_the_main_loop()
"""
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, cwd=os.path.dirname(os.path.dirname(__file__)))
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.send_signal(signal.SIGUSR1)
        lines = []
        for line in proc.stderr:  # faulthandler writes the dump at once; read until our frame
            lines.append(line)
            if "waiting_in_the_main_loop" in line:
                break
        # The kernel hands a process's signal to any thread that does not block it: the dump starts
        # with whichever thread took it ("Current thread"), the others as "Thread".
        assert lines[0].startswith(("Current thread", "Thread ")) and "waiting_in_the_main_loop" in lines[-1], lines
        assert proc.poll() is None, "the dump does not stop the role"
    finally:
        proc.kill()
        proc.wait()


def test_the_launchers_status_line_names_a_stalled_role():
    from types import SimpleNamespace

    from deploy.launch import Launcher

    processes = [SimpleNamespace(role="actor", name="actor0"), SimpleNamespace(role="learner", name="learner")]
    stats = {("actor", "actor0"): SimpleNamespace(status="stalled 31 s in actor0's collect loop: x.py:3 in put"),
             ("learner", "learner"): SimpleNamespace(status="gathering")}
    monitor = SimpleNamespace(lock=threading.Lock(), stats=stats)
    line = Launcher._stalled(SimpleNamespace(processes=processes), monitor)
    assert line == "  STALLED actor0 (stalled 31 s in actor0's collect loop: x.py:3 in put)"
    stats[("actor", "actor0")].status = "collecting"
    assert Launcher._stalled(SimpleNamespace(processes=processes), monitor) == ""

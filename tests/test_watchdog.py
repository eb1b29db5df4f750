"""The launcher's watch on live processes that make no progress (deploy/watchdog.py).

A real child process stands in for a role: it registers the stack dump on SIGUSR1 the way
every role does and then blocks in a function of its own. The watchdog's clock is
injected, so nothing here waits for a stall limit to pass.
"""

from __future__ import annotations

import faulthandler
import multiprocessing
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from deploy.watchdog import StallWatchdog, blocked_call
from protocol.messages import Stats
from protocol.stall_watch import stalled_where


def _block_forever_in_a_wait(log_path: str, ready: Any) -> None:
    log = open(log_path, "a", buffering=1)
    os.dup2(log.fileno(), 2)
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    main = threading.main_thread().ident

    def say_ready_once_held() -> None:  # ready only once the main thread is inside the wait
        while sys._current_frames()[main].f_code.co_name != "wait":
            time.sleep(0.01)
        ready.set()

    threading.Thread(target=say_ready_once_held, daemon=True).start()
    threading.Event().wait()  # held here, as a role held in a call that never returns


def _block_in_a_zenoh_put(log_path: str, endpoint: str, puts: Any) -> None:
    """Publishes 1 MB samples with BLOCK to a subscriber that never returns: Zenoh's queue to
    it fills and a put blocks (for good: ``wait_before_close`` 10 minutes, not Zenoh's 5 s)."""
    import json

    import zenoh

    log = open(log_path, "a", buffering=1)
    os.dup2(log.fileno(), 2)
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    conf = zenoh.Config()
    for key, value in (("mode", "peer"), ("connect/endpoints", [endpoint]), ("listen/endpoints", []),
                       ("scouting/multicast/enabled", False),
                       ("transport/link/tx/queue/congestion_control/block/wait_before_close", 600_000_000)):
        conf.insert_json5(key, json.dumps(value))
    session = zenoh.open(conf)  # kept: a session no name holds is closed
    publisher = session.declare_publisher("watchdog/put", congestion_control=zenoh.CongestionControl.BLOCK)
    payload = b"x" * 1_000_000
    while True:
        publisher.put(payload)  # PUT_LINE: where it blocks
        puts.value += 1


@dataclass
class Proc:
    name: str
    process: Any
    log_path: str
    role: str = "actor"
    started: float = 0.0

    @property
    def alive(self) -> bool:
        return self.process.is_alive()


@dataclass
class Monitor:
    lock: Any = field(default_factory=threading.Lock)
    stats: dict = field(default_factory=dict)
    received_at: dict = field(default_factory=dict)
    alive: dict = field(default_factory=dict)


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def stats(status: str) -> Stats:
    return Stats(role="actor", name="actor0", pid=1, unix_time=0.0, status=status, figures={})


def start_child(tmp_path: Path) -> Proc:
    context = multiprocessing.get_context("spawn")
    ready = context.Event()
    log_path = str(tmp_path / "actor0.log")
    process = context.Process(target=_block_forever_in_a_wait, args=(log_path, ready), daemon=True)
    process.start()
    assert ready.wait(120), "the child did not start"
    return Proc("actor0", process, log_path)


def test_a_silent_process_is_named_with_its_blocked_call_then_restarted(tmp_path: Path) -> None:
    proc, monitor, clock, said = start_child(tmp_path), Monitor(), Clock(), []
    try:
        key = ("actor", "actor0")
        monitor.stats[key], monitor.received_at[key], monitor.alive[key] = stats("collecting"), clock.now, True
        dog = StallWatchdog(restart_after_s=60, silent_after_s=10, say=said.append, clock=clock)
        dog.check([proc], monitor)
        assert not dog.held and not said  # heard from just now
        clock.now += 11  # silent past its limit: the watchdog asks for the stacks
        dog.check([proc], monitor)
        deadline = time.monotonic() + 60  # the dump is the child's to write: wait for it, not a guess
        while not said and time.monotonic() < deadline:
            time.sleep(0.1)
            dog.check([proc], monitor)
        assert said and "actor0" in said[0] and "published nothing for 11 s" in said[0], said
        assert "in wait" in said[0], said  # threading.Event().wait: the call it is held in
        assert dog.describe().startswith("  SILENT actor0 (")
        clock.now += 60
        dog.check([proc], monitor)
        proc.process.join(30)
        assert not proc.process.is_alive() and proc.process.exitcode == -signal.SIGKILL
        assert "killing it to restart" in said[-1]
    finally:
        if proc.process.is_alive():
            proc.process.kill()


def test_a_role_that_reports_its_own_stall_is_named_and_left_when_restarts_are_off(tmp_path: Path) -> None:
    proc, monitor, clock, said = start_child(tmp_path), Monitor(), Clock(), []
    try:
        key = ("actor", "actor0")
        monitor.stats[key] = stats("stalled 31 s in actor0's collect loop: exchange.py:180 in wait")
        monitor.received_at[key], monitor.alive[key] = clock.now, True
        dog = StallWatchdog(restart_after_s=0, silent_after_s=10, say=said.append, clock=clock)
        dog.check([proc], monitor)
        assert len(said) == 1 and "blocked in exchange.py:180 in wait" in said[0] and "left running" in said[0]
        clock.now += 3600
        monitor.received_at[key] = clock.now
        dog.check([proc], monitor)
        assert proc.process.is_alive() and len(said) == 1  # said once, never killed
        monitor.stats[key] = stats("collecting")
        dog.check([proc], monitor)
        assert said[-1] == "actor0 moves again" and not dog.held
    finally:
        proc.process.kill()


def test_a_process_not_yet_heard_from_or_whose_token_went_is_not_this_watch(tmp_path: Path) -> None:
    proc, monitor, clock, said = start_child(tmp_path), Monitor(), Clock(), []
    try:
        dog = StallWatchdog(restart_after_s=1, silent_after_s=1, say=said.append, clock=clock)
        clock.now += 100
        dog.check([proc], monitor)  # no stats yet: still starting
        monitor.received_at[("actor", "actor0")], monitor.alive[("actor", "actor0")] = 0.0, False
        dog.check([proc], monitor)  # its token went: the launcher's hung-process check takes it
        assert not said and proc.process.is_alive()
    finally:
        proc.process.kill()


def test_reading_the_blocked_call() -> None:
    assert stalled_where("stalled 31 s in actor0's collect loop: exchange.py:180 in wait") == "exchange.py:180 in wait"
    assert stalled_where("collecting") == ""
    dump = ('Thread 0x00007f1 (most recent call first):\n  File "/x/threading.py", line 331 in wait\n\n'
            'Current thread 0x00007f2 (most recent call first):\n  File "/r/actors/process.py", line 12 in step\n'
            '  File "/r/protocol/role.py", line 40 in run\n')
    assert blocked_call(dump) == "process.py:12 in step"  # its own frame: nothing inside it
    assert blocked_call("no dump here") == ""


def test_a_process_blocked_inside_a_zenoh_put_is_named_with_that_call_and_restarted(tmp_path: Path) -> None:
    import inspect

    import zenoh

    from protocol.session import free_port
    from testkit.poll import wait_until

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    session, hold = zenoh.open(conf), threading.Event()
    sub = session.declare_subscriber("watchdog/put", zenoh.handlers.Callback(lambda _: hold.wait(), indirect=False))
    context = multiprocessing.get_context("spawn")
    puts = context.Value("i", 0)
    log_path = str(tmp_path / "actor0.log")
    process = context.Process(target=_block_in_a_zenoh_put, args=(log_path, endpoint, puts), daemon=True)
    process.start()
    proc, monitor, clock, said = Proc("actor0", process, log_path), Monitor(), Clock(), []
    try:
        history: list[int] = []
        # Held once its count of puts stops: the same for three looks a second apart.
        wait_until(lambda: history.append(puts.value) or history[-3:] == [history[-1]] * 3 and history[-1] > 0,
                   120, "the child's puts to block", interval_s=1.0)
        key = ("actor", "actor0")
        monitor.stats[key], monitor.received_at[key], monitor.alive[key] = stats("collecting"), clock.now, True
        dog = StallWatchdog(restart_after_s=60, silent_after_s=10, say=said.append, clock=clock)
        clock.now += 11
        dog.check([proc], monitor)
        deadline = time.monotonic() + 60  # the dump is the child's to write: wait for it
        while not said and time.monotonic() < deadline:
            time.sleep(0.1)
            dog.check([proc], monitor)
        source = inspect.getsource(_block_in_a_zenoh_put).splitlines()
        put_line = inspect.getsourcelines(_block_in_a_zenoh_put)[1] + next(
            i for i, line in enumerate(source) if "PUT_LINE" in line)
        assert said and f"test_watchdog.py:{put_line} in _block_in_a_zenoh_put" in said[0], said
        assert puts.value == history[-1], "it was held in that put, not passing through it"
        clock.now += 60
        dog.check([proc], monitor)
        process.join(30)
        assert not process.is_alive() and process.exitcode == -signal.SIGKILL
        assert "killing it to restart" in said[-1]
    finally:
        if process.is_alive():
            process.kill()
            process.join(10)
        hold.set()
        sub.undeclare()
        session.close()

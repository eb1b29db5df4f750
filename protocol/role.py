"""The life cycle every role shares: one harness, and one shape of a role.

A role (learner, actor, detector, router) is an object of the shape :class:`Role`: it
supplies ``setup`` (wire itself to the session, say it is alive), ``step`` (one turn of its
work), ``status`` and ``figures`` (what its Stats say), and ``close``. The harness does the
rest, the same way for every role (:meth:`RoleHarness.run`):

* opens the Zenoh session (or takes one it is given, and then leaves it open);
* turns every way a role is asked to stop into one :class:`threading.Event`,
  ``role.stop``: a ``Control(command="stop")`` on the run's control key, SIGINT, SIGTERM
  (the launcher's ``PR_SET_PDEATHSIG`` sends SIGTERM, see ``deploy/processes.py``), or
  the caller's own ``stop_event``; ``role.stop_reason`` says which came first;
* turns the role's loop: ``step`` until the stop, with :class:`Stats` on
  ``keys.stats(run, role, name)`` every ``stats_interval_s`` (:meth:`publish_stats`), and
  once more after ``close`` with the role's last counts;
* declares the liveliness token ``keys.liveliness(run, role, name)`` when the role says
  it is ready (:meth:`RoleHarness.declare_alive`), so nobody counts on a half-built role,
  and gives it up before ``close`` for a role that asks (``withdraw_before_close``);
* watches the loop, and any other the role names (:meth:`watch_loop`): one that stops
  coming round for ``run.stall_warn_s`` is logged with its stack and published as
  ``stalled`` (``protocol/stall_watch.py``); ``SIGUSR1`` dumps every thread's stack to the log;
* counts malformed messages by kind, logs them at a bounded rate (:meth:`bad_message`)
  so that a flood cannot fill the disk, and puts the counts in every Stats
  (``metric_names.Role.bad_messages(kind)``);
* restores the signal handlers it replaced, undeclares what it declared and closes the
  session on the way out, whatever the way out.

Signal handlers are installed only from the main thread (Python allows no other); a
role started in a thread (the tests, ``deploy``'s in-process runs) stops through its
``stop_event``. Configuration errors are not caught here: they propagate, and the CLI or
the launcher turns them into ``EXIT_CONFIG``.

Every role module's entry point is ``main(config, stop_event=None, **options) -> int``
(the options are the keyword arguments of its role class), which the CLI and the launcher
(``deploy/processes.py``) call alike.

:func:`setup_logging` is the one log format, and :func:`interrupt_on_signals` is the
supervisors' (launcher, evaluation, experiment grid) way to get SIGTERM and SIGINT as a
``KeyboardInterrupt`` in their main loop.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import faulthandler
import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any, Protocol

from protocol import keys
from protocol.codec import ProtocolError
from protocol.metric_names import Role as M
from protocol.session import RouterWatch, connect_endpoints
from protocol.stall_watch import StallWatch

EXIT_NO_SESSION = 2  # Zenoh could not open a session: a crash, which the launcher restarts
LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def setup_logging(level: str, *, prefix: str = "", stream: Any = None, force: bool = False) -> None:
    """The one log format of every gcrl process (``prefix``: the role, in a shared log)."""
    fmt = LOG_FORMAT.replace("%(name)s", f"{prefix} %(name)s") if prefix else LOG_FORMAT
    logging.basicConfig(level=level.upper(), format=fmt, stream=stream, force=force)


def should_log(count: int) -> bool:
    """Rate limit for repeated warnings: the first ten, then every thousandth."""
    return count <= 10 or count % 1000 == 0


@contextlib.contextmanager
def handle_signals(handler: Callable[[int, Any], Any], signals: tuple[int, ...] = STOP_SIGNALS) -> Iterator[None]:
    """Install ``handler`` for ``signals`` (main thread only) and restore the previous ones after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.getsignal(sig) for sig in signals}
    for sig in signals:
        signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


@contextlib.contextmanager
def _stack_dumps_on_sigusr1() -> Iterator[None]:
    """``kill -USR1 <pid>`` writes every thread's Python stack to stderr (the role's log)."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "SIGUSR1"):
        yield
        return
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    try:
        yield
    finally:
        faulthandler.unregister(signal.SIGUSR1)


def interrupt_on_signals() -> contextlib.AbstractContextManager[None]:
    """SIGTERM and SIGINT raise ``KeyboardInterrupt`` in the main thread while inside.

    SIGINT is set again too: a shell starts background jobs with SIGINT ignored, and
    ``kill -INT`` must still stop a supervisor."""
    return handle_signals(signal.default_int_handler)


TRIM_EVERY_S = 30.0
_LIBC: Any = None  # glibc, loaded at the first trim; False where there is none


def release_freed_memory() -> bool:
    """Hand the C heap's free pages back to the OS (glibc's ``malloc_trim``): True when some
    went back, False when none did or there is no glibc. A burst of messages (Zenoh's
    buffers, the payloads decoded from them) lifts a process's heap, and glibc keeps the freed
    part until it is trimmed: the harness trims at most every ``TRIM_EVERY_S``, when it
    publishes stats. (Memory fragmented across malloc arenas is not free, and no trim returns
    it: ``protocol.session.subscribe`` keeps a flood from queueing up in the first place.)"""
    global _LIBC
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL("libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    return bool(_LIBC) and bool(_LIBC.malloc_trim(0))


class Role(Protocol):
    """What a role supplies to :meth:`RoleHarness.run`; the harness does everything else.

    ``setup`` wires the role to ``harness.session`` and calls ``harness.declare_alive()``
    when peers may count on it; it returns None to go on, or an exit status to end at once
    (``close`` still runs). ``step`` is one turn of the loop, short enough for the loop's
    stall watch (a longer call wraps itself in :meth:`RoleHarness.stats_while_busy`); None
    goes on, an exit status ends the loop. ``status`` and ``figures`` are read for each Stats,
    ``figures`` only then (a role may count its figures by interval). ``close`` winds the
    role down; what it leaves is what the last Stats say."""

    role: str  # "actor", "learner", "detector", "router": the Stats' and liveliness keys' role
    name: str  # distinct among the run's processes of that role
    loop: str  # what the stall watch calls the loop: "collect loop"
    stats_interval_s: float
    withdraw_before_close: bool  # peers must stop sending before it winds down (the detector)

    def setup(self, harness: RoleHarness) -> int | None: ...
    def step(self) -> int | None: ...
    def status(self) -> str: ...
    def figures(self) -> dict[str, float]: ...
    def close(self) -> None: ...


class RoleHarness:
    """Session, stop event, loop, liveliness, stats and bad-message counting for one role process."""

    def __init__(self, config: Any, role: str, name: str, *, stop_event: threading.Event | None = None,
                 session: Any = None, on_bad_message: Callable[[str], None] | None = None,
                 log: logging.Logger | None = None, control: bool = True,
                 clock: Callable[[], float] = time.monotonic, **session_kwargs: Any) -> None:
        self.config, self.role, self.name = config, role, name
        self.run_id = config.run.id
        self.stop = stop_event if stop_event is not None else threading.Event()
        self.session = session
        self._owns_session = session is None
        self._router_watch: RouterWatch | None = None
        self._session_kwargs = session_kwargs
        self.on_bad_message = on_bad_message  # told of every bad message the harness counts
        self.clock = clock  # the loop's stats timer
        self._control = control  # the router serves every run: no run's stop is its stop
        self._opened = False
        self.log = log or logging.getLogger(f"gcrl.{role}")
        self.bad_messages: collections.Counter[str] = collections.Counter()
        self._reason = ""
        self._exit_code: int | None = None  # set when the harness itself ends the role (no router)
        self._token: Any = None
        self._declared: list[Any] = []
        self._stats_pub: Any = None
        self._stats_lock = threading.Lock()  # the loop and the stall watcher both publish
        self._last_figures: dict[str, float] = {}
        self.notes: list[str] = []  # said once by the role (a warning at start): in every Stats after
        self._watches: list[StallWatch] = []
        self._stalled_status = ""  # while a watched loop is held: what every Stats says
        self._watcher: threading.Thread | None = None
        self._closing = threading.Event()
        self._trimmed_at = time.monotonic()
        self._exits = contextlib.ExitStack()

    # --- life cycle -------------------------------------------------------------------
    def open(self) -> RoleHarness:
        """Open the session (RuntimeError when Zenoh cannot), take over the signals, hear control."""
        from protocol.session import open_session, subscribe

        if self._opened:
            return self
        if self.session is None:
            self.session = open_session(self.config.zenoh, **self._session_kwargs)
        if self.config.zenoh.mode == "client":
            endpoints = connect_endpoints(self.config.zenoh, self._session_kwargs.get("connect"))
            self._router_watch = RouterWatch(self.session, endpoints, self.clock,
                                             give_up_s=self.config.zenoh.exit_without_router_s)
        self._opened = True
        self._closing.clear()
        try:
            self._exits.enter_context(handle_signals(self._on_signal))
            self._exits.enter_context(_stack_dumps_on_sigusr1())
            if self._control:
                self._declared.append(subscribe(self.session, keys.control(self.run_id), self._on_control))
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __enter__(self) -> RoleHarness:
        return self.open()

    def __exit__(self, *exc_info: Any) -> None:
        self._closing.set()
        if self._watcher is not None:
            self._watcher.join()
            self._watcher = None
        try:
            for entity in reversed([self._token, self._stats_pub, *self._declared]):
                if entity is not None:
                    with contextlib.suppress(Exception):  # the session may be going down already
                        entity.undeclare()
            self._token = self._stats_pub = None
            self._declared.clear()
        finally:
            self._exits.close()
            if self._owns_session and self.session is not None:
                self.session.close()  # an unclosed session can hang the interpreter at exit
                self.session = None
            self._opened = False

    def declare_alive(self) -> None:
        """Hold the liveliness token: from now on the launcher and peers see this role alive."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(keys.liveliness(self.run_id, self.role, self.name))

    def withdraw(self) -> None:
        """Give the token up before the role winds down (peers stop sending to it at once)."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def run(self, work: Role) -> int:
        """The one life of every role: open, ``setup``, ``step`` until stopped (stats on their
        timer), withdraw if the role asks, ``close``, the last Stats; -> the exit status.

        A session Zenoh cannot open is logged and exits ``EXIT_NO_SESSION``; exceptions from
        the role propagate (``close`` runs if ``setup`` returned), the session closed behind them."""
        try:
            self.open()
        except RuntimeError as exc:
            self.log.error("%s", exc)
            return EXIT_NO_SESSION
        with self:
            code = work.setup(self)
            try:
                if code is None:
                    code = self._loop(work)
            finally:
                if work.withdraw_before_close:
                    self.withdraw()
                work.close()
            try:
                self.publish_stats(work.status(), work.figures())
            except Exception as exc:  # the session may be going down with the network
                self.log.warning("could not publish the final stats: %s", exc)
        return int(self._exit_code or code or 0)

    def _loop(self, work: Role) -> int | None:
        watch = self.watch_loop(work.loop)
        published_at: float | None = None
        while not self.stop.is_set():
            watch.came_round()
            now = self.clock()
            if published_at is None or now - published_at >= work.stats_interval_s:
                self.publish_stats(work.status(), work.figures())
                published_at = now
            code = work.step()
            if code is not None:
                return code
        return None

    # --- stopping ---------------------------------------------------------------------
    def request_stop(self, reason: str) -> None:
        if not self.stop.is_set():
            self._reason = reason
            self.stop.set()

    @property
    def stop_reason(self) -> str:
        """What stopped the role: 'control stop', 'SIGTERM', ..., 'stop_event' (the caller's)."""
        if self._reason:
            return self._reason
        return "stop_event" if self.stop.is_set() else ""

    def _on_signal(self, signum: int, _frame: Any) -> None:
        self.request_stop(signal.Signals(signum).name)

    def _on_control(self, sample: Any) -> None:
        from protocol.messages import Control

        try:
            if Control.decode(sample.payload.to_bytes()).command == "stop":
                self.request_stop("control stop")
        except ProtocolError as exc:
            self.bad_message("control", exc)

    # --- reporting --------------------------------------------------------------------
    def bad_message(self, kind: str, error: Any = None) -> None:
        """Count one malformed ``kind`` message (and tell ``on_bad_message``); log at a bounded rate."""
        self.bad_messages[kind] += 1
        if self.on_bad_message is not None:
            self.on_bad_message(kind)
        count = self.bad_messages[kind]
        if should_log(count):
            self.log.warning("ignoring a malformed %s message (%d so far)%s", kind, count,
                             f": {error}" if error is not None else "")

    def publish_stats(self, status: str, figures: dict[str, float]) -> None:
        from protocol.messages import Stats

        if time.monotonic() - self._trimmed_at >= TRIM_EVERY_S:
            self._trimmed_at = time.monotonic()
            release_freed_memory()

        if self._watches:
            figures = {**figures, M.LOOP_STALLS: float(sum(w.stalls for w in self._watches))}
        if self._router_watch is not None:
            with self._stats_lock:
                routers, line = self._router_watch.check()
            figures = {**figures, M.ZENOH_ROUTERS: float(routers)}
            if line:
                self.log.warning(line)
            if self._router_watch.should_exit and self._exit_code is None:
                self._exit_code = EXIT_NO_SESSION
                self.request_stop("no router (zenoh.exit_without_router_s)")
        bad = dict(self.bad_messages)  # a copy: Zenoh's threads count on while we read
        if bad:
            figures = {**figures, M.BAD_MESSAGES: float(sum(bad.values())),
                       **{M.bad_messages(kind): float(n) for kind, n in bad.items()}}
        # While a loop is held, the role's other threads (a detector's request side) still
        # publish: their stats say the stall too, or a reader would see it come and go.
        if self._stalled_status and any(w.held for w in self._watches):
            status = self._stalled_status
        stats = Stats(role=self.role, name=self.name, pid=os.getpid(), unix_time=time.time(),
                      status=status, figures=figures, notes=list(self.notes))
        with self._stats_lock:
            self._last_figures = figures
            if self._stats_pub is None:
                self._stats_pub = self.session.declare_publisher(keys.stats(self.run_id, self.role, self.name))
            publisher = self._stats_pub
        publisher.put(stats.encode())

    # --- stalls -----------------------------------------------------------------------
    def watch_loop(self, loop: str, thread: threading.Thread | None = None) -> StallWatch:
        """Watch a loop (on ``thread``, the caller's by default), which must then call
        ``came_round()`` every turn: quiet for ``run.stall_warn_s``, it is reported."""
        watch = StallWatch(f"{self.name}'s {loop}", self.config.run.stall_warn_s, thread, log=self.log)
        self._watches.append(watch)
        if self._watcher is None and watch.after_s:
            self._watcher = threading.Thread(target=self._watch_stalls, name=f"{self.role}-stall-watch", daemon=True)
            self._watcher.start()
        return watch

    def _watch_stalls(self) -> None:
        period = min(1.0, self.config.run.stall_warn_s / 4)
        while not self._closing.wait(period):
            stalled = ""
            for watch in list(self._watches):
                if self.stop.is_set():  # winding down: the launcher's stop timeouts watch that
                    break
                stall = watch.check()
                if stall is None:
                    continue
                stalled = stall.status(watch.loop)
                self._stalled_status = stalled
                try:
                    self.publish_stats(stalled, self._last_figures)
                except Exception as exc:  # a closing session: the loop's own path reports it
                    self.log.debug("stall not published: %s", exc)
            self._stalled_status = stalled

    @contextlib.contextmanager
    def stats_while_busy(self, status: Callable[[], str], figures: Callable[[], dict[str, float]],
                         interval_s: float) -> Iterator[None]:
        """Publish stats every ``interval_s`` from a side thread while the caller is inside one
        long call (a learner's update takes minutes on a CPU at 224 px): the role then reads
        as busy with what it says, never as silent."""
        done = threading.Event()
        caller = threading.current_thread()

        def beat() -> None:
            while not done.wait(interval_s):
                for watch in self._watches:
                    if watch.thread is caller:  # busy as it says, not stalled
                        watch.came_round()
                try:
                    self.publish_stats(status(), figures())
                except Exception as exc:  # a closing session: the caller's own path reports it
                    self.log.debug("stats while busy not published: %s", exc)
                    return

        thread = threading.Thread(target=beat, name=f"{self.role}-stats-while-busy", daemon=True)
        thread.start()
        try:
            yield
        finally:
            done.set()
            thread.join()

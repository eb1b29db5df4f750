"""``gcrl launch CONFIG``: start the detector, the learner, N actors (and inference services); stop cleanly.

The launcher holds the run's loopback hub (a Zenoh peer the others connect to), gives
every process its own log file in the run directory, restarts crashed processes (up to
``actors.restart_limit`` times each, saying why they died), and ends the run when the
learner has trained ``run.total_steps`` steps, ``run.time_budget_s`` has passed, or on
Ctrl-C - always by publishing a stop command, then waiting, then terminating.

It holds its run directory (``protocol.run_dir``: a second launch on it refuses, naming
who holds it; a directory holding an earlier run needs ``--resume`` or ``--fresh``). It
starts the detector first and the actors only once the detector serves, so a backend
that cannot load (a missing model, a missing package) stops the launch within seconds.
A process that exits with ``EXIT_CONFIG`` is never restarted: the run stops and the
process's own message is the launcher's last line. The processes it starts die with it
(``deploy.processes``), however it goes.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import time
from typing import Any

from protocol import keys
from protocol.config import SystemConfig
from protocol.config_loading import add_config_arguments, config_from_args, to_dict, with_settings
from protocol.exit_status import EXIT_CONFIG
from protocol.messages import Control
from protocol.role import handle_signals, interrupt_on_signals
from protocol.session import free_port

log = logging.getLogger("gcrl.launch")


def write_resolved_config(config: SystemConfig, run_dir: str) -> str:
    import tomli_w

    path = os.path.join(run_dir, "config.toml")
    with open(path, "wb") as f:
        tomli_w.dump(to_dict(config), f)
    return path


ACTOR_RESTARTS_PER_LAUNCH = 1000  # incarnation = launch number x this + restarts: never reused


def previous_launch_number(run_dir: str) -> int:
    """The launch number the run's last processes.json recorded (-1 when there is none)."""
    import json

    try:
        with open(os.path.join(run_dir, "processes.json")) as f:
            return int(json.load(f).get("launch", 0))
    except (OSError, ValueError, AttributeError):
        return -1


def previous_training_seconds(run_dir: str) -> float:
    """Seconds the run has trained in earlier launches: the learner's last ``wall_s`` in metrics.csv."""
    from protocol.metric_names import Learner
    from protocol.metrics_csv import CSV_NAME, read_metrics

    try:
        rows = read_metrics(os.path.join(run_dir, CSV_NAME))
    except (OSError, ValueError):
        return 0.0
    wall_s = rows[-1].get(Learner.WALL_S, math.nan) if rows else 0.0
    return wall_s if math.isfinite(wall_s) else 0.0


class Launcher:
    def __init__(self, config: SystemConfig, resume: bool = False, live: bool | None = None) -> None:
        from deploy.processes import ManagedProcess

        self.config = config
        self.run_dir = config.run_dir
        os.makedirs(os.path.join(self.run_dir, "logs"), exist_ok=True)
        if not config.zenoh.connect:
            port = config.zenoh.hub_port or free_port()
            self.hub_endpoint = f"tcp/127.0.0.1:{port}"
            self.config = config = with_settings(config, {"zenoh.connect": [self.hub_endpoint]})
        else:
            self.hub_endpoint = ""
        self.config_path = write_resolved_config(config, self.run_dir)
        logs = os.path.join(self.run_dir, "logs")
        # Each launch of a run gets a number, so a resumed run's actors play new episodes.
        self.launch_number = max(1, previous_launch_number(self.run_dir) + 1) if resume else 0
        self.seconds_before = previous_training_seconds(self.run_dir) if resume else 0.0
        self.processes: list[ManagedProcess] = []
        if config.uses_detector_service:
            replicas = config.detector.replicas
            names = ["detector"] if replicas == 1 else [f"detector{k}" for k in range(replicas)]
            for name in names:
                self.processes.append(ManagedProcess("detector", name, {"name": name}, os.path.join(logs, f"{name}.log")))
        # --resume continues from the checkpoint when there is one; a run stopped before its
        # first checkpoint trains again from version 0 (what a restarted learner does too).
        self.processes.append(ManagedProcess("learner", "learner", {"resume_if_present": resume},
                                             os.path.join(logs, "learner.log")))
        if config.uses_inference_service:  # they start beside the learner; actors wait for a token
            replicas = config.inference.replicas
            names = ["inference"] if replicas == 1 else [f"inference{k}" for k in range(replicas)]
            for name in names:
                self.processes.append(ManagedProcess("inference", name, {"name": name},
                                                     os.path.join(logs, f"{name}.log")))
        for i in range(config.actors.count):
            self.processes.append(ManagedProcess("actor", f"actor{i}", {"actor_id": i, "incarnation": self._incarnation(0)},
                                                 os.path.join(logs, f"actor{i}.log")))
        self.live = sys.stdout.isatty() if live is None else live
        self.stopping = False
        self.hurry = False  # a second stop signal came while stopping
        self.stop_reason = ""
        self.config_error = ""  # a process's own message when it could not start (printed last)
        self.events: list[str] = []
        self.notes_said: set[tuple[str, str, str]] = set()  # the roles' notes, printed once each
        from deploy.watchdog import StallWatchdog

        # Silent for longer than a role's own stall report takes and than Zenoh's lease: a role
        # that froze whole (its token then lasts) rather than one that went (_kill_hung's case).
        self.watchdog = StallWatchdog(config.run.restart_stalled_after_s,
                                      max(config.run.stall_warn_s or 30.0, 2 * config.zenoh.lease_s, 15.0),
                                      say=self._event)

    def _incarnation(self, restarts: int) -> int:
        return self.launch_number * ACTOR_RESTARTS_PER_LAUNCH + restarts

    def _event(self, text: str) -> None:
        self.events.append(text)
        print(text, flush=True)

    def _write_process_table(self) -> None:
        """runs/<id>/processes.json: who runs under which pid (for users and for tests)."""
        import json

        table = [{"role": p.role, "name": p.name, "pid": p.process.pid if p.process else None,
                  "restarts": p.restarts, "exit_codes": p.exit_codes} for p in self.processes]
        path = os.path.join(self.run_dir, "processes.json")
        with open(path + ".tmp", "w") as f:
            json.dump({"launcher_pid": os.getpid(), "launch": self.launch_number, "processes": table}, f, indent=1)
        os.replace(path + ".tmp", path)

    def _open_hub(self) -> Any:
        from protocol.session import open_session

        listen = [self.hub_endpoint] if self.hub_endpoint else list(self.config.zenoh.listen)
        return open_session(self.config.zenoh, listen=listen, connect=[] if self.hub_endpoint else None)

    def run(self) -> int:
        from deploy.live_view import RunMonitor

        session = self._open_hub()
        monitor = RunMonitor(session, self.config.run.id)
        control = session.declare_publisher(keys.control(self.config.run.id))
        signals = interrupt_on_signals()  # SIGTERM, and SIGINT even when a shell ignored it
        signals.__enter__()
        start = time.monotonic()
        code = 0
        try:
            detectors = [p for p in self.processes if p.role == "detector"]
            for detector in detectors:  # before any actor: a backend that cannot load ends it here
                detector.start(self.config)
            self._write_process_table()
            for detector in detectors:
                if not self.config_error:
                    self._wait_for_detector(monitor, detector)
            if not self.config_error:
                for proc in self.processes:
                    if proc.role != "detector":
                        proc.start(self.config)
                self._write_process_table()
                self._event(f"launched {len(self.processes)} processes; run dir {self.run_dir}; "
                            f"logs in {os.path.join(self.run_dir, 'logs')}")
                code = self._watch(monitor, start)
            else:
                code = EXIT_CONFIG
        except KeyboardInterrupt:
            self.stop_reason = "interrupted"
            code = 130
        finally:
            self._stop_all(control)
            self._write_process_table()
            signals.__exit__(None, None, None)
            monitor.close()
            session.close()
        if self.config_error:
            self._event(f"run stopped ({self.stop_reason}); logs in {os.path.join(self.run_dir, 'logs')}")
        else:
            self._event(f"run ended ({self.stop_reason}); metrics: {os.path.join(self.run_dir, 'metrics.csv')}; "
                        f"curves: {os.path.join(self.run_dir, 'learning_curves.png')}")
        if monitor.bad_messages:
            self._event(f"the launcher ignored {monitor.bad_messages} malformed stats messages")
        if self.config_error:
            self._event(self.config_error)  # the last line: what to set or install
            return EXIT_CONFIG
        return code

    def _wait_for_detector(self, monitor: Any, detector: Any) -> None:
        """Until the detector's liveliness token appears (it has loaded its backend) or it exits."""
        waited_from = last_said = time.monotonic()
        while True:
            with monitor.lock:
                if monitor.alive.get((detector.role, detector.name)):
                    return
            if not detector.alive:
                if detector.exitcode == EXIT_CONFIG:
                    detector.exit_codes.append(EXIT_CONFIG)
                    detector.gave_up = True
                    self.stop_reason = f"{detector.name} cannot start"
                    self.config_error = f"{detector.name} cannot start: {detector.config_error()}"
                return  # another exit is a crash: the watch loop restarts it as any other
            if time.monotonic() - last_said > 15.0:
                last_said = time.monotonic()
                self._event(f"waiting for the detector to load its {self.config.detector.backend} backend "
                            f"({last_said - waited_from:.0f} s; log {detector.log_path})")
            time.sleep(0.1)

    def _watch(self, monitor: Any, start: float) -> int:
        from contextlib import nullcontext

        from deploy.live_view import new_notes, render_table

        live_ctx: Any = nullcontext()
        if self.live:
            from rich.live import Live

            live_ctx = Live(render_table(monitor, self.processes, 0.0, self.config.run.total_steps),
                            refresh_per_second=2, transient=False)
        last_print = 0.0
        with live_ctx as live:
            while True:
                elapsed = time.monotonic() - start
                learner = next(p for p in self.processes if p.role == "learner")
                if learner.exitcode == 0:
                    self.stop_reason = "learner reached its step budget"
                    return 0
                if self.config.run.time_budget_s and elapsed + self.seconds_before > self.config.run.time_budget_s:
                    self.stop_reason = f"time budget of {self.config.run.time_budget_s:.0f} s"
                    return 0
                self._kill_hung(monitor)
                self.watchdog.check(self.processes, monitor)
                for note in new_notes(monitor, self.notes_said):
                    self._event(note)
                failure = self._restart_crashed(monitor)
                if failure:
                    self.stop_reason = failure
                    return 1
                if live is not None:
                    live.update(render_table(monitor, self.processes, elapsed, self.config.run.total_steps))
                elif elapsed - last_print > 5.0:
                    last_print = elapsed
                    self._print_status(monitor, elapsed)
                time.sleep(0.25)

    def _print_status(self, monitor: Any, elapsed: float) -> None:
        from deploy.live_view import latest_figures
        from deploy.status_line import all_mask_refusals, run_status

        latest = latest_figures(monitor)
        refusals = all_mask_refusals(latest)
        print(run_status(latest, elapsed, self.config.run.total_steps, sum(p.alive for p in self.processes),
                         len(self.processes))
              + (f"  {refusals}" if refusals else "") + self._stalled(monitor) + self.watchdog.describe()
              + self._learner_doing(monitor),
              flush=True)

    @staticmethod
    def _learner_doing(monitor: Any) -> str:
        """'  learner updating v0 -> v1: epoch 3/10, ..., about 4 min left' (its stats' status), or ''."""
        from deploy.live_view import learner_doing

        doing = learner_doing(monitor)
        return f"  {doing}" if doing else ""

    def _stalled(self, monitor: Any) -> str:
        """'  STALLED actor0 (stalled 31 s in actor0's collect loop: ...)' for each role whose
        last stats say its loop is held (protocol/stall_watch.py), or ''."""
        from protocol.stall_watch import stalled_where

        with monitor.lock:
            held = [(p.name, stats.status) for p in self.processes
                    if (stats := monitor.stats.get((p.role, p.name))) and stalled_where(stats.status)]
        return "".join(f"  STALLED {name} ({status})" for name, status in held)

    def _kill_hung(self, monitor: Any) -> None:
        """A process whose liveliness token dropped while its pid lives is hung (or stopped):
        Zenoh notices within ``zenoh.lease_s``. Say so by name, then kill it so it restarts."""
        for proc in self.processes:
            key = (proc.role, proc.name)
            with monitor.lock:
                alive = monitor.alive.get(key)
                changed = monitor.alive_changed.get(key, 0.0)
            # A drop within 2 s of this start is the previous incarnation's token ending; a
            # process that dropped its token to exit gets another lease period to do so.
            overdue = time.monotonic() - changed > self.config.zenoh.lease_s
            if proc.alive and alive is False and changed - proc.started > 2.0 and overdue:
                self._event(f"{proc.name} (pid {proc.process.pid}) stopped answering: its liveliness token "
                            f"went {time.monotonic() - changed:.0f} s ago (lease {self.config.zenoh.lease_s:.0f} s) "
                            "and the process neither recovered nor exited - hung or stopped; killing it to restart")
                with monitor.lock:
                    monitor.alive[key] = None
                proc.process.kill()
                proc.process.join(5.0)

    def _restart_crashed(self, monitor: Any) -> str:
        for proc in self.processes:
            if proc.alive or proc.gave_up or proc.exitcode is None:
                continue
            proc.exit_codes.append(proc.exitcode)
            if proc.exitcode == EXIT_CONFIG:  # it would fail the same way again: stop the run
                proc.gave_up = True
                self.config_error = f"{proc.name} cannot start: {proc.config_error()}"
                return f"{proc.name} cannot start (exit {EXIT_CONFIG}, a configuration error)"
            reason = f"{proc.name} exited with code {proc.exitcode}; last log lines:\n{proc.log_tail()}"
            if proc.restarts >= self.config.actors.restart_limit:
                proc.gave_up = True
                self._event(f"giving up on {reason}")
                if proc.role != "actor" or all(p.gave_up for p in self.processes if p.role == "actor"):
                    return f"{proc.name} kept crashing"
                continue
            proc.restarts += 1
            if proc.role == "learner":
                proc.kwargs["resume_if_present"] = True
            if proc.role == "actor":
                proc.kwargs["incarnation"] = self._incarnation(proc.restarts)
            self._event(f"restarting ({proc.restarts}/{self.config.actors.restart_limit}) {reason}")
            with monitor.lock:
                monitor.alive[(proc.role, proc.name)] = None  # the old token's end is not the new one's
            proc.start(self.config)
            self._write_process_table()
        return ""

    def _stop_all(self, control: Any) -> None:
        self.stopping = True
        try:
            control.put(Control(command="stop", reason=self.stop_reason).encode())
        except Exception as exc:  # the hub may already be closing; processes still get SIGTERM below
            log.warning("could not publish stop: %s", exc)
        # Actors first so no chunk is sent to a learner that has gone (and no actor waits on an
        # inference service that has); the learner writes its final checkpoint; the detector
        # last, since actors may still be waiting on it.
        # Asked again meanwhile (a second Ctrl-C; `timeout` passing on a SIGTERM the shell sent
        # too): stop sooner, but never leave the sequence and a process behind.
        with handle_signals(self._hurry):
            for role in ("actor", "inference", "learner", "detector"):
                for proc in self.processes:
                    if proc.role == role:
                        proc.stop(timeout_s=20.0 if role == "learner" else 10.0, hurry=lambda: self.hurry)

    def _hurry(self, signum: int, _frame: Any) -> None:
        if not self.hurry:
            self.hurry = True
            self._event(f"{signal.Signals(signum).name} again while stopping: not waiting for clean exits any more "
                        "(SIGTERM now, SIGKILL 5 s later)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser, default_config=None, connect=True)
    parser.add_argument("--resume", action="store_true", help="continue from the run's last checkpoint")
    parser.add_argument("--fresh", action="store_true",
                        help="start over in a run directory that holds an earlier run: the old run is moved "
                             "to <dir>.old-<timestamp> (nothing is deleted)")
    parser.add_argument("--no-live", action="store_true", help="plain status lines instead of the live table")


def wait_for_earlier_processes(run_dir: str, lease_s: float) -> None:
    """After taking over a dead launcher's lock: its processes get SIGTERM when it dies and
    finish within a lease (the learner's final checkpoint); wait, so two learners never write."""
    import json

    try:
        with open(os.path.join(run_dir, "processes.json")) as f:
            pids = [p["pid"] for p in json.load(f).get("processes", []) if p.get("pid")]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return
    from protocol.run_dir import pid_running

    deadline = time.monotonic() + 2 * lease_s + 10.0
    alive = [pid for pid in pids if pid_running(pid)]
    if alive:
        print(f"waiting for the earlier launch's processes {alive} to finish", flush=True)
    while alive and time.monotonic() < deadline:
        time.sleep(0.2)
        alive = [pid for pid in alive if pid_running(pid)]
    if alive:
        from protocol.run_dir import RunDirInUse

        raise RunDirInUse(f"processes {alive} of an earlier launch of {run_dir!r} are still running; "
                          f"stop them (kill -INT {' '.join(map(str, alive))}) and launch again")


def run(args: argparse.Namespace) -> int:
    from protocol.run_dir import claim_run_dir

    config = config_from_args(SystemConfig, args)
    logging.basicConfig(level=config.run.log_level, format="%(asctime)s %(name)s %(message)s")
    lock = claim_run_dir(config.run_dir, "gcrl launch", resume=args.resume, fresh=args.fresh)
    try:
        if lock.took_over is not None:
            print(f"took over the lock of {lock.path} from a launch that is gone "
                  f"({lock.took_over['stale_because']})", flush=True)
            wait_for_earlier_processes(config.run_dir, config.zenoh.lease_s)
        if lock.moved_aside is not None:
            print(f"--fresh: moved the earlier run to {lock.moved_aside}", flush=True)
        launcher = Launcher(config, resume=args.resume, live=False if args.no_live else None)
        code = launcher.run()
    finally:
        lock.release()
    if code == 0 and config.run.finish_eval_episodes > 0 and "budget" in launcher.stop_reason:
        from deploy.finish import finish

        finish(config, lambda text: print(text, flush=True))
    return code

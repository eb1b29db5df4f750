"""Spawning role processes: each gets the resolved config and its own log file.

A spawned role dies with its launcher: it asks Linux for SIGTERM when its parent goes
(``PR_SET_PDEATHSIG``), however the parent went (SIGKILL and the OOM killer included), and
its own SIGTERM handling then stops it cleanly (the learner's final checkpoint, the
actors' archive files). A role that cannot start because of its configuration exits with
``EXIT_CONFIG`` and leaves its message as the last line of its log, after
``CONFIG_ERROR_MARK``, for the launcher to print.
"""

from __future__ import annotations

import importlib
import logging
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from protocol.config import SystemConfig
from protocol.config_loading import ConfigError, from_dict, to_dict
from protocol.exit_status import EXIT_CONFIG
from protocol.role import setup_logging

CONFIG_ERROR_MARK = "configuration error: "
PR_SET_PDEATHSIG = 1  # linux/prctl.h

ROLE_ENTRY = {
    "detector": "detector_service.service",
    "learner": "learner.process",
    "actor": "actors.process",
    "inference": "inference_service.service",
}


def die_with_parent(parent_pid: int) -> None:
    """SIGTERM this process when its parent exits (Linux; elsewhere the launcher's stop must do).

    The signal fires when the parent *thread* that started us ends, so the launcher starts
    roles from the thread that lives as long as they do (its main thread)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
        logging.getLogger("gcrl.processes").warning("prctl(PR_SET_PDEATHSIG) failed (errno %d): this process "
                                                    "may outlive its launcher", ctypes.get_errno())
    if os.getppid() != parent_pid:  # the launcher died before we asked: nobody would signal us
        os.kill(os.getpid(), signal.SIGTERM)


def role_entry(role: str, config_data: dict, log_path: str, kwargs: dict, parent_pid: int = 0) -> None:
    """Runs in the child: log to its file, rebuild the config, call the role's ``main``."""
    if parent_pid:
        die_with_parent(parent_pid)
    log_file = open(log_path, "a", buffering=1)
    os.dup2(log_file.fileno(), 1)
    os.dup2(log_file.fileno(), 2)
    sys.stdout = sys.stderr = log_file
    config = from_dict(SystemConfig, config_data)
    setup_logging(config.run.log_level, prefix=role, stream=log_file, force=True)
    main = importlib.import_module(ROLE_ENTRY[role]).main
    try:
        code = main(config, **kwargs)
    except ConfigError as exc:  # restarting would fail the same way: say why, once, last
        logging.getLogger(f"gcrl.{role}").debug("configuration error", exc_info=True)
        print(CONFIG_ERROR_MARK + " ".join(str(exc).split()), file=log_file, flush=True)
        code = EXIT_CONFIG
    logging.shutdown()
    log_file.flush()
    # The role has closed its session and written its files. Leave without the interpreter's
    # finalisation: objects a library left alive (a Zenoh handle dropped during it) can hang it
    # for good, and a launcher waiting for the exit would read a hung role.
    os._exit(int(code or 0))


@dataclass
class ManagedProcess:
    """A role process the launcher watches, restarts and stops."""

    role: str
    name: str
    kwargs: dict
    log_path: str
    process: Any = None
    restarts: int = 0
    started: float = 0.0
    exit_codes: list[int] = field(default_factory=list)
    gave_up: bool = False

    def start(self, config: SystemConfig) -> None:
        ctx = mp.get_context("spawn")  # a forked Zenoh session hangs: always spawn
        self.process = ctx.Process(
            target=role_entry, args=(self.role, to_dict(config), self.log_path, self.kwargs, os.getpid()),
            name=self.name, daemon=False,
        )
        self.process.start()
        self.started = time.monotonic()

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.is_alive()

    @property
    def exitcode(self) -> int | None:
        return None if self.process is None else self.process.exitcode

    def config_error(self) -> str:
        """The role's own message when it exited with EXIT_CONFIG (its log's last such line)."""
        try:
            with open(self.log_path, errors="replace") as f:
                lines = [line.strip() for line in f if line.strip()]
        except OSError:
            return "(no log)"
        marked = [line[len(CONFIG_ERROR_MARK):] for line in lines if line.startswith(CONFIG_ERROR_MARK)]
        return marked[-1] if marked else (lines[-1] if lines else "(empty log)")

    def log_tail(self, lines: int = 8) -> str:
        try:
            with open(self.log_path, errors="replace") as f:
                return "".join(f.readlines()[-lines:]).rstrip()
        except OSError:
            return "(no log)"

    def stop(self, timeout_s: float, hurry: Callable[[], bool] = lambda: False) -> None:
        """Wait up to ``timeout_s`` for a clean exit (less once ``hurry()`` says so), then
        SIGTERM, then SIGKILL 5 s later: nothing is left behind."""
        if self.process is None:
            return
        waited_until = time.monotonic() + timeout_s
        while self.process.is_alive() and not hurry() and time.monotonic() < waited_until:
            self.process.join(min(0.2, max(0.0, waited_until - time.monotonic())))
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(5.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(5.0)

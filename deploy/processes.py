"""Spawning role processes: each gets the resolved config and its own log file."""

from __future__ import annotations

import importlib
import logging
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any

from protocol.config import SystemConfig
from protocol.configuration import from_dict, to_dict

ROLE_ENTRY = {
    "detector": "detector_service.service",
    "learner": "learner.process",
    "actor": "actors.process",
}


def role_entry(role: str, config_data: dict, log_path: str, kwargs: dict) -> None:
    """Runs in the child: log to its file, rebuild the config, call the role's ``main``."""
    log_file = open(log_path, "a", buffering=1)
    os.dup2(log_file.fileno(), 1)
    os.dup2(log_file.fileno(), 2)
    sys.stdout = sys.stderr = log_file
    config = from_dict(SystemConfig, config_data)
    logging.basicConfig(level=config.run.log_level, stream=log_file,
                        format=f"%(asctime)s {role} %(name)s %(levelname)s %(message)s", force=True)
    main = importlib.import_module(ROLE_ENTRY[role]).main
    code = main(config, **kwargs)
    log_file.flush()
    sys.exit(int(code or 0))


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
            target=role_entry, args=(self.role, to_dict(config), self.log_path, self.kwargs),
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

    def log_tail(self, lines: int = 8) -> str:
        try:
            with open(self.log_path, errors="replace") as f:
                return "".join(f.readlines()[-lines:]).rstrip()
        except OSError:
            return "(no log)"

    def stop(self, timeout_s: float) -> None:
        """Wait for a clean exit, then SIGTERM, then SIGKILL: nothing is left behind."""
        if self.process is None:
            return
        self.process.join(timeout_s)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(5.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(5.0)

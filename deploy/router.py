"""``gcrl router``: a Zenoh router for runs that span several hosts.

No ``zenohd`` binary is installable from PyPI, but a Python session opened in mode
"router" routes between clients and peers just as well. Start it on a host every other
host can reach, then point each process at it with ``--connect tcp/ROUTER:7447`` (every
role command takes it: actor, learner, detector, router, launch) or ``--set
zenoh.connect=[...]``. It prints who is connected every few seconds
and exits cleanly on Ctrl-C / SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import threading
from typing import Any

from protocol.config import SystemConfig
from protocol.config_loading import add_config_arguments, config_from_args, with_settings
from protocol.metric_names import Router as R
from protocol.role import RoleHarness, setup_logging

log = logging.getLogger("gcrl.router")


class Router:
    """The router as a role (``protocol.role.Role``): it routes inside Zenoh, so a step only
    waits; every ``report_every_s`` it says (and publishes) who is connected."""

    role, name, loop, withdraw_before_close = "router", "router", "routing loop", False
    STEP_S = 0.5

    def __init__(self, listen: list[str], report_every_s: float = 10.0) -> None:
        self.listen, self.stats_interval_s = listen, report_every_s

    def setup(self, harness: RoleHarness) -> None:
        self.harness, self.session = harness, harness.session
        log.info("router %s listening on %s", self.session.info.zid(), ", ".join(self.listen))
        print(f"gcrl router listening on {', '.join(self.listen)} (Ctrl-C to stop)", flush=True)
        return None

    def step(self) -> None:
        self.harness.stop.wait(self.STEP_S)
        return None

    def status(self) -> str:
        return "stopped" if self.harness.stop.is_set() else "routing"

    def figures(self) -> dict[str, float]:
        connected = len(list(self.session.info.transports()))
        routers = len(list(self.session.info.routers_zid()))
        if not self.harness.stop.is_set():
            print(f"[router] {connected} sessions connected ({routers} other routers)", flush=True)
        return {R.SESSIONS: float(connected), R.ROUTERS: float(routers)}

    def close(self) -> None:
        pass


def main(config: SystemConfig, stop_event: threading.Event | None = None, **options: Any) -> int:
    """Route until SIGINT / SIGTERM or ``stop_event``; ``options`` are :class:`Router`'s
    (``listen``, ``report_every_s``). A router serves every run on its network, so no run's
    control stop stops it, and it holds no run's liveliness token."""
    router = Router(**options)
    config = with_settings(config, {"zenoh.mode": "router"})
    harness = RoleHarness(config, router.role, router.name, stop_event=stop_event, log=log, control=False,
                          listen=router.listen, connect=list(config.zenoh.connect))
    return harness.run(router)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser, connect=True)
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to listen on (repeatable); default tcp/0.0.0.0:7447")


def run(args: argparse.Namespace) -> int:
    config = config_from_args(SystemConfig, args)
    setup_logging(config.run.log_level)
    return main(config, listen=args.listen or ["tcp/0.0.0.0:7447"])

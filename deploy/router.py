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
import time

from protocol.config import SystemConfig
from protocol.config_loading import add_config_arguments, config_from_args, with_settings
from protocol.role import RoleHarness, setup_logging

log = logging.getLogger("gcrl.router")


def main(config: SystemConfig, listen: list[str], stop_event: threading.Event | None = None,
         report_every_s: float = 10.0) -> int:
    """Route until SIGINT / SIGTERM or ``stop_event``. A router serves every run on its network,
    so no run's control stop stops it, and it holds no run's liveliness token."""
    config = with_settings(config, {"zenoh.mode": "router"})
    role = RoleHarness(config, "router", "router", stop_event=stop_event, log=log, control=False,
                       listen=listen, connect=list(config.zenoh.connect))
    with role:
        session = role.session
        log.info("router %s listening on %s", session.info.zid(), ", ".join(listen))
        print(f"gcrl router listening on {', '.join(listen)} (Ctrl-C to stop)", flush=True)
        last = 0.0
        while not role.stop.is_set():
            if time.monotonic() - last > report_every_s:
                last = time.monotonic()
                connected = len(list(session.info.transports()))
                routers = len(list(session.info.routers_zid()))
                print(f"[router] {connected} sessions connected ({routers} other routers)", flush=True)
            role.stop.wait(0.5)
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser, connect=True)
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to listen on (repeatable); default tcp/0.0.0.0:7447")


def run(args: argparse.Namespace) -> int:
    config = config_from_args(SystemConfig, args)
    setup_logging(config.run.log_level)
    return main(config, args.listen or ["tcp/0.0.0.0:7447"])

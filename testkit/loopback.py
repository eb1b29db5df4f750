"""A test's private Zenoh network on loopback, and the detector service running on it in a thread."""

from __future__ import annotations

import dataclasses
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from protocol.config import RunConfig, SystemConfig, ZenohConfig
from protocol.session import free_port


def private_zenoh() -> ZenohConfig:
    """Listening on a free loopback port, no gossip: no other test's or run's traffic reaches it."""
    return ZenohConfig(listen=[f"tcp/127.0.0.1:{free_port()}"], gossip_scouting=False)


def private_config(**sections: Any) -> SystemConfig:
    """A config of its own run id on :func:`private_zenoh`; ``sections``: other sections
    (``detector=DetectorConfig(...)``)."""
    return SystemConfig(run=RunConfig(id=f"t{uuid.uuid4().hex[:10]}", log_level="WARNING"), zenoh=private_zenoh(),
                        **sections)


def peer_of(config: SystemConfig) -> ZenohConfig:
    """A session config that connects to ``config``'s listeners only (no listener, no gossip)."""
    return ZenohConfig(connect=list(config.zenoh.listen), listen=[], gossip_scouting=False)


@contextmanager
def threaded_detector(config: SystemConfig, name: str | None = None, own_port: bool = False) -> Iterator[tuple[SystemConfig, threading.Event]]:
    """``detector_service.service.main`` in a daemon thread, stopped and joined on the way out.
    ``own_port``: on a listener of its own (a second replica of the run). Yields the config it
    runs and its stop event (set it to stop the service early)."""
    from detector_service import service

    if own_port:
        config = dataclasses.replace(config, zenoh=private_zenoh())
    stop = threading.Event()
    options = {} if name is None else {"name": name}
    thread = threading.Thread(target=service.main, args=(config, stop), kwargs=options, daemon=True)
    thread.start()
    try:
        yield config, stop
    finally:
        stop.set()
        thread.join(10)

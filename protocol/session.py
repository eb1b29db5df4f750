"""Opening Zenoh sessions from :class:`protocol.config.ZenohConfig`.

The embedded default is peer mode on loopback: multicast scouting off, each process
listening on a free loopback port and connecting to the launcher's hub, gossip telling
peers about each other over those links only. Nothing leaves the machine.
"""

from __future__ import annotations

import json
import os
from typing import Any

from protocol.config import ZenohConfig

HUB_ENV = "GCRL_ZENOH_CONNECT"


def zenoh_config(cfg: ZenohConfig, *, listen: list[str] | None = None, connect: list[str] | None = None) -> Any:
    import zenoh

    conf = zenoh.Config()
    endpoints = list(connect if connect is not None else cfg.connect)
    if not endpoints and os.environ.get(HUB_ENV):
        endpoints = os.environ[HUB_ENV].split(",")
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    listen_on = list(listen if listen is not None else cfg.listen)
    if cfg.mode == "client":
        listen_on = []  # clients only connect; their router does the listening
    conf.insert_json5("listen/endpoints", json.dumps(listen_on))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    conf.insert_json5("scouting/gossip/enabled", json.dumps(cfg.gossip_scouting))
    conf.insert_json5("transport/link/tx/lease", json.dumps(int(cfg.lease_s * 1000)))
    if cfg.shm_pool_mib:
        conf.insert_json5(
            "transport/shared_memory/transport_optimization/pool_size",
            json.dumps(cfg.shm_pool_mib * 1024 * 1024),
        )
    if cfg.user:
        conf.insert_json5(
            "transport/auth/usrpwd",
            json.dumps({"user": cfg.user, "password": cfg.password}),
        )
    if cfg.tls_root_ca or cfg.tls_cert:
        tls: dict[str, Any] = {}
        if cfg.tls_root_ca:
            tls["root_ca_certificate"] = cfg.tls_root_ca
        if cfg.tls_cert:
            tls["listen_certificate"] = cfg.tls_cert
            tls["listen_private_key"] = cfg.tls_key
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


def open_session(cfg: ZenohConfig, **kwargs: Any) -> Any:
    """Open a session; the caller must ``close()`` it (an unclosed one can hang exit)."""
    import zenoh

    try:
        return zenoh.open(zenoh_config(cfg, **kwargs))
    except Exception as exc:  # zenoh raises its own ZError
        raise RuntimeError(
            f"could not open a Zenoh session (mode={cfg.mode}, connect={cfg.connect}, "
            f"listen={cfg.listen}): {exc}. Check that the endpoints are free / reachable."
        ) from exc

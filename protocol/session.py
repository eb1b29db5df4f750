"""Opening Zenoh sessions from :class:`protocol.config.ZenohConfig`.

The embedded default is peer mode on loopback: multicast scouting off, each process
listening on a free loopback port and connecting to the launcher's hub, gossip telling
peers about each other over those links only. Nothing leaves the machine.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
from typing import Any

from protocol.config import ZenohConfig

HUB_ENV = "GCRL_ZENOH_CONNECT"
PASSWORD_ENV = "GCRL_ZENOH_PASSWORD"  # the password, where neither zenoh.password nor zenoh.password_file is set

log = logging.getLogger("gcrl.session")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now, for a listener (the hub, a test's peer) to take."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def connect_endpoints(cfg: ZenohConfig, connect: list[str] | None = None) -> list[str]:
    """Where a session connects: ``connect`` when given, else ``zenoh.connect``, else the
    launcher's hub (``$GCRL_ZENOH_CONNECT``)."""
    endpoints = list(connect if connect is not None else cfg.connect)
    if not endpoints and os.environ.get(HUB_ENV):
        endpoints = os.environ[HUB_ENV].split(",")
    return endpoints


def zenoh_config(cfg: ZenohConfig, *, listen: list[str] | None = None, connect: list[str] | None = None) -> Any:
    import zenoh

    conf = zenoh.Config()
    endpoints = connect_endpoints(cfg, connect)
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("connect/endpoints", json.dumps(endpoints))
    listen_on = list(listen if listen is not None else cfg.listen)
    if cfg.mode == "client":
        listen_on = []  # clients only connect; their router does the listening
    conf.insert_json5("listen/endpoints", json.dumps(listen_on))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(cfg.multicast_scouting))
    conf.insert_json5("scouting/gossip/enabled", json.dumps(cfg.gossip_scouting))
    conf.insert_json5("transport/link/tx/lease", json.dumps(int(cfg.lease_s * 1000)))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
    if cfg.shared_memory and cfg.shm_pool_mib:
        conf.insert_json5(
            "transport/shared_memory/transport_optimization/pool_size",
            json.dumps(cfg.shm_pool_mib * 1024 * 1024),
        )
    _check_security_files(cfg)
    # Keys as in Zenoh 1.x's config schema (transport/auth/usrpwd, transport/link/tls).
    if cfg.user:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(cfg.user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(zenoh_password(cfg)))
    if cfg.auth_dictionary_file:
        # The side that checks others' credentials (the router): one "user:password" a line.
        conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(cfg.auth_dictionary_file))
    if cfg.tls_root_ca or cfg.tls_cert:
        tls: dict[str, Any] = {"verify_name_on_connect": cfg.tls_verify_name}
        if cfg.tls_root_ca:
            tls["root_ca_certificate"] = cfg.tls_root_ca
        if cfg.tls_cert:
            tls["listen_certificate"] = cfg.tls_cert
            tls["listen_private_key"] = cfg.tls_key
        if cfg.tls_mutual:
            # mTLS: the router also checks each connecting process's certificate.
            tls["enable_mtls"] = True
            tls["connect_certificate"] = cfg.tls_cert
            tls["connect_private_key"] = cfg.tls_key
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


def zenoh_password(cfg: ZenohConfig) -> str:
    """The password this process presents: ``zenoh.password``, else the first line of
    ``zenoh.password_file`` (a mounted secret), else ``$GCRL_ZENOH_PASSWORD``; read here, when
    the session opens, so it is never on a command line nor in the resolved config."""
    if cfg.password:
        return cfg.password
    if cfg.password_file:
        with open(cfg.password_file, encoding="utf-8") as f:
            return f.readline().rstrip("\r\n")
    return os.environ.get(PASSWORD_ENV, "")


def _check_security_files(cfg: ZenohConfig) -> None:
    from protocol.config_loading import ConfigError

    if bool(cfg.tls_cert) != bool(cfg.tls_key):
        raise ConfigError("zenoh.tls_cert and zenoh.tls_key go together: set both or neither")
    if (cfg.password or cfg.password_file) and not cfg.user:
        raise ConfigError("zenoh.password is set but zenoh.user is empty: set both for user/password auth")
    if cfg.user and not (cfg.password or cfg.password_file or os.environ.get(PASSWORD_ENV)):
        raise ConfigError(f"zenoh.user = {cfg.user!r} has no password: set zenoh.password_file (a mounted "
                          f"secret) or the {PASSWORD_ENV} environment variable")
    for key in ("auth_dictionary_file", "tls_root_ca", "tls_cert", "tls_key", "password_file"):
        path = getattr(cfg, key)
        if path and not os.path.isfile(path):
            raise ConfigError(f"zenoh.{key} = {path!r}: no such file on this host")


def open_session(cfg: ZenohConfig, **kwargs: Any) -> Any:
    """Open a session; the caller must ``close()`` it (an unclosed one can hang exit).

    A client whose router is not there yet (a container started beside it, a name not yet in
    DNS) keeps trying for ``zenoh.router_wait_s``, and says so once, where Zenoh by itself
    gives a client one try: under compose or Kubernetes every role starts at once.
    """
    import zenoh

    conf = zenoh_config(cfg, **kwargs)  # a ConfigError here names the setting to fix
    if os.environ.get("RUST_LOG"):
        zenoh.try_init_log_from_env()  # Zenoh's own log (RUST_LOG=zenoh=debug, ...) on stderr
    waited = ""
    try:
        return zenoh.open(conf)
    except Exception as exc:  # zenoh raises its own ZError
        error = exc
    endpoints = connect_endpoints(cfg, kwargs.get("connect"))
    if cfg.mode == "client" and cfg.router_wait_s > 0 and not any(map(accepts_tcp, endpoints)):
        # Nothing listens there yet. One that listens and still refused us (a wrong password,
        # an unknown CA) fails at once: waiting would not change its answer.
        log.warning("no router reachable at %s yet (%s): trying again for up to %.0f s (zenoh.router_wait_s)",
                    ",".join(endpoints), _first_line(error), cfg.router_wait_s)
        conf = zenoh_config(cfg, **kwargs)
        conf.insert_json5("connect/timeout_ms", json.dumps(int(cfg.router_wait_s * 1000)))
        try:
            session = zenoh.open(conf)
        except Exception as exc:
            error, waited = exc, f" (tried for {cfg.router_wait_s:.0f} s, zenoh.router_wait_s)"
        else:
            log.info("connected to a router at %s", ",".join(endpoints))
            return session
    raise RuntimeError(
        f"could not open a Zenoh session (mode={cfg.mode}, connect={endpoints}, "
        f"listen={cfg.listen}){waited}: {error}. Check that the endpoints are free / reachable."
    ) from error


def accepts_tcp(endpoint: str, timeout_s: float = 2.0) -> bool:
    """Whether a ``tcp/`` or ``tls/`` endpoint's host:port takes a TCP connection now."""
    proto, _, address = endpoint.partition("/")
    address = address.split("?", 1)[0].split("#", 1)[0]
    host, _, port = address.rpartition(":")
    if proto not in ("tcp", "tls") or not port.isdigit():
        return False
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return True
    except OSError:  # refused, unreachable, or a name not (yet) resolvable
        return False


def _first_line(exc: BaseException) -> str:
    """Zenoh's error without the source location it appends (`` at /root/.cargo/...``)."""
    return str(exc).split(" at /", 1)[0].strip()


def subscribe(session: Any, key_expr: str, on_sample: Any) -> Any:
    """A subscriber whose ``on_sample`` runs on Zenoh's receive thread, not on a queue.

    zenoh-python runs a plain callback on a thread of its own fed by an unbounded queue.
    In a process whose main thread keeps the GIL busy (an actor stepping its envs), that
    thread falls behind a flood: a 10 s burst of bad messages queued all ~30k of them and
    left the actor 40-50 MB larger for good (freed, but fragmented across malloc arenas).
    Run in place, the callback holds back the link instead, so a fast sender waits
    (its congestion control) and this process's memory stays bounded. ``on_sample`` must
    only record (no blocking Zenoh calls): all callbacks of the roles do.
    """
    import zenoh

    return session.declare_subscriber(key_expr, zenoh.handlers.Callback(on_sample, indirect=False))


class LiveTokens:
    """The liveliness tokens under ``key_expr`` alive now (``names``; ``len()``), and whether
    one ever was (``seen``): kept by Zenoh's thread from a subscription with history, so the
    tokens already declared count from the start."""

    def __init__(self, session: Any, key_expr: str) -> None:
        self.names: set[str] = set()
        self.seen = False
        self._subscriber = session.liveliness().declare_subscriber(key_expr, self._on_sample, history=True)

    def _on_sample(self, sample: Any) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            self.names.add(str(sample.key_expr))
            self.seen = True
        else:
            self.names.discard(str(sample.key_expr))

    def __len__(self) -> int:
        return len(self.names)

    def undeclare(self) -> None:
        self._subscriber.undeclare()


def get(session: Any, key_expr: str, on_reply: Any, on_done: Any = None, **options: Any) -> None:
    """``session.get`` whose ``on_reply`` (each reply) and ``on_done`` (once, at the end) run on
    Zenoh's own threads.

    zenoh-python gives a plain callback handler a new Python thread of its own, and a ``get``
    makes a new handler each time: a thread started and ended per query. For an actor asking
    a mask every step that was 0.4 ms of CPU a query (0.6 against 0.2 ms for both ends on
    loopback) and a millisecond of latency. The callbacks must only record, as
    :func:`subscribe`'s. ``options`` go to ``session.get`` (payload, timeout, ...).
    """
    import zenoh

    session.get(key_expr, zenoh.handlers.Callback(on_reply, on_done, indirect=False), **options)


def declare_queryable(session: Any, key_expr: str, on_query: Any, **options: Any) -> Any:
    """A queryable whose ``on_query`` runs on Zenoh's receive thread (record-only, as above),
    not on a Python thread behind an unbounded queue."""
    import zenoh

    return session.declare_queryable(key_expr, zenoh.handlers.Callback(on_query, indirect=False), **options)


GIVE_UP_PROBE_EVERY_S = 5.0  # past zenoh.exit_without_router_s: how often RouterWatch asks whether the router listens


class ListeningProbe:
    """Which of a client's router endpoints take a TCP connection, asked off the caller's
    thread: on a cut link one probe blocks for its timeout, and a role's loop must not.
    ``answer_since(t, now)`` is the answer of a probe asked at ``t`` or later, starting one
    (if ``now`` has reached ``t`` and none is out), None until it has answered. ``run`` runs
    a probe: a daemon thread by default, the call itself in tests."""

    def __init__(self, endpoints: list[str], listening: Any, run: Any = None) -> None:
        self.endpoints, self.listening = endpoints, listening
        self.run = run or (lambda job: threading.Thread(target=job, name="router-probe", daemon=True).start())
        self.lock = threading.Lock()
        self.busy = False
        self.answer: tuple[float, list[str]] | None = None  # (asked at, endpoints that took a connection)

    def _probe(self, asked_at: float) -> None:
        up: list[str] = []
        try:
            up = [e for e in self.endpoints if self.listening(e)]
        finally:  # a probe that raised answers "none listening", and the next one can start
            with self.lock:
                self.answer, self.busy = (asked_at, up), False

    def _answered(self, t: float) -> list[str] | None:
        return self.answer[1] if self.answer is not None and self.answer[0] >= t else None

    def answer_since(self, t: float, now: float) -> list[str] | None:
        with self.lock:
            if (up := self._answered(t)) is not None or self.busy or now < t:
                return up
            self.busy = True
        self.run(lambda: self._probe(now))
        with self.lock:  # a probe run in place has answered already
            return self._answered(t)


class RouterWatch:
    """Whether a client-mode session has its router, said in the role's log.

    A client's Zenoh reconnects to its router by itself once a cut link is back; a log line
    when the router goes, a reminder every ``remind_s`` while it stays gone, and one when it
    is back make a reconnect that never comes visible on the host where it happens (stats
    cannot say it: they travel through the router). ``check`` is called on every stats turn.

    Once, under load, a client never reconnected though its router was up and listening
    (tests/test_multihost_netns.py; the cause is in Zenoh and not found). The reminder then
    says the router accepts connections, and past ``give_up_s`` (0: never) ``should_exit``
    turns true, so the role can exit for its supervisor to start it with a fresh session.
    Whether the router's port takes connections is asked by a ListeningProbe, so ``check``
    never waits on the network: a reminder comes when its probe has answered.
    """

    def __init__(self, session: Any, endpoints: list[str], clock: Any, remind_s: float = 30.0,
                 give_up_s: float = 0.0, listening: Any = None, run_probe: Any = None) -> None:
        self.session, self.endpoints, self.clock, self.remind_s = session, endpoints, clock, remind_s
        self.give_up_s = give_up_s
        self.probe = ListeningProbe(endpoints, listening or accepts_tcp, run_probe)
        self.lost_at: float | None = None
        self.reminded_at = 0.0
        self.remind_asked_at: float | None = None  # a reminder is due and waits for its probe
        self.should_exit = False
        self.give_up_asked_at: float | None = None  # past give_up_s: the probe that decides, asked then

    def routers(self) -> int:
        return len(list(self.session.info.routers_zid()))

    def check(self) -> tuple[int, str | None]:
        """(routers connected now, a line to log or None)."""
        count, now = self.routers(), self.clock()
        if count:
            self.remind_asked_at = self.give_up_asked_at = None
            if self.lost_at is None:
                return count, None
            gone, self.lost_at = now - self.lost_at, None
            return count, f"zenoh: router connected again after {gone:.0f} s"
        if self.lost_at is None:
            self.lost_at = self.reminded_at = now
            return 0, f"zenoh: no router connected (connect: {', '.join(self.endpoints) or 'none'}); Zenoh retries"
        gone = now - self.lost_at
        if self.give_up_s and gone >= self.give_up_s and not self.should_exit:
            if self.give_up_asked_at is None:
                self.give_up_asked_at = now
            up = self.probe.answer_since(self.give_up_asked_at, now)
            if up:
                self.should_exit = True
                return 0, (f"zenoh: no router for {gone:.0f} s though {', '.join(up)} accepts connections: "
                           f"this client's Zenoh has not reconnected by itself; exiting after "
                           f"zenoh.exit_without_router_s = {self.give_up_s:.0f} s, for a supervisor to restart it")
            if up is not None:  # the router is down, not our session: ask again later, not every turn
                self.give_up_asked_at = now + GIVE_UP_PROBE_EVERY_S
        if now - self.reminded_at >= self.remind_s:
            if self.remind_asked_at is None:
                self.remind_asked_at = now
            up = self.probe.answer_since(self.remind_asked_at, now)
            if up is None:
                return 0, None  # the probe is out; the reminder comes with its answer
            self.reminded_at, self.remind_asked_at = now, None
            if up:
                return 0, (f"zenoh: still no router after {gone:.0f} s, though {', '.join(up)} accepts "
                           "connections: this client's Zenoh has not reconnected by itself. Restart this "
                           "process, or set zenoh.exit_without_router_s to have it exit for its supervisor")
            return 0, (f"zenoh: still no router after {gone:.0f} s (connect: "
                       f"{', '.join(self.endpoints) or 'none'}): check that the link and the router are up")
        return 0, None

"""A client-mode role says in its own log when its router goes and when it is back."""

from __future__ import annotations

import logging

import pytest

from protocol.config import ZenohConfig
from protocol.session import RouterWatch, accepts_tcp, free_port, open_session
from testkit.poll import wait_until


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def router_on(endpoint: str):
    return open_session(ZenohConfig(mode="router", listen=[endpoint], gossip_scouting=False))


def test_the_watch_says_when_the_router_goes_reminds_and_says_when_it_is_back():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = router_on(endpoint)
    client = open_session(ZenohConfig(mode="client", connect=[endpoint], gossip_scouting=False, lease_s=1.0))
    clock = Clock()
    watch = RouterWatch(client, [endpoint], clock, remind_s=30.0)
    try:
        assert watch.check() == (1, None)
        router.close()
        lines = []
        wait_until(lambda: lines.append(watch.check()) or lines[-1][0] == 0, 30, "the client to lose its router")
        assert lines[-1][1].startswith("zenoh: no router connected (connect: " + endpoint)
        clock.now = 10.0
        assert watch.check() == (0, None)  # no line again before the reminder is due
        clock.now = 31.0
        routers, line = watch.check()
        assert routers == 0 and "still no router after 31 s" in line and "link and the router" in line

        router = router_on(endpoint)  # the same address: Zenoh's client reconnects by itself
        clock.now = 40.0
        wait_until(lambda: lines.append(watch.check()) or lines[-1][0] == 1, 60, "the client to reconnect")
        assert lines[-1][1] == "zenoh: router connected again after 40 s"
        assert watch.check() == (1, None)
    finally:
        client.close()
        router.close()


def test_a_client_started_before_its_router_waits_for_it_and_says_so(caplog):
    # Under compose or Kubernetes every role starts at once: an actor can be up before the
    # router listens (or before its name resolves). Zenoh alone gives a client one try.
    import threading

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    routers = []
    client_tried = threading.Event()

    class FirstTry(logging.Handler):
        def emit(self, record):
            if "no router reachable" in record.getMessage():
                client_tried.set()

    handler = FirstTry()
    logging.getLogger("gcrl.session").addHandler(handler)
    starter = threading.Thread(target=lambda: client_tried.wait(60) and routers.append(router_on(endpoint)))
    starter.start()
    try:
        with caplog.at_level(logging.INFO, logger="gcrl.session"):
            client = open_session(ZenohConfig(mode="client", connect=[endpoint], router_wait_s=120))
        client.close()
        assert client_tried.is_set()  # the router came up only after the client's first try failed
        assert f"no router reachable at {endpoint} yet" in caplog.text and "up to 120 s" in caplog.text
        assert f"connected to a router at {endpoint}" in caplog.text
    finally:
        logging.getLogger("gcrl.session").removeHandler(handler)
        starter.join()
        for router in routers:
            router.close()


def test_a_client_gives_up_after_its_wait_and_names_the_setting():
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nothing will ever listen there
    with pytest.raises(RuntimeError, match=r"tried for 1 s, zenoh.router_wait_s"):
        open_session(ZenohConfig(mode="client", connect=[endpoint], router_wait_s=1))
    with pytest.raises(RuntimeError, match="could not open a Zenoh session") as once:
        open_session(ZenohConfig(mode="client", connect=[endpoint], router_wait_s=0))
    assert "tried for" not in str(once.value)


def test_only_tcp_and_tls_endpoints_that_take_a_connection_count_as_listening():
    port = free_port()
    router = router_on(f"tcp/127.0.0.1:{port}")
    try:
        assert accepts_tcp(f"tcp/127.0.0.1:{port}") and accepts_tcp(f"tls/127.0.0.1:{port}#iface=lo")
    finally:
        router.close()
    assert not accepts_tcp(f"tcp/127.0.0.1:{free_port()}")
    assert not accepts_tcp("tcp/no-such-host.invalid:7447")
    assert not accepts_tcp(f"udp/127.0.0.1:{port}")

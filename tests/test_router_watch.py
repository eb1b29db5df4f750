"""A client-mode role says in its own log when its router goes and when it is back."""

from __future__ import annotations

from protocol.config import ZenohConfig
from protocol.session import RouterWatch, free_port, open_session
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

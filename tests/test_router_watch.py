"""A client-mode role says in its own log when its router goes and when it is back."""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from protocol.config import ZenohConfig
from protocol.session import RouterWatch, accepts_tcp, free_port, open_session
from testkit.launching import ROOT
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
    watch = RouterWatch(client, [endpoint], clock, remind_s=30.0, run_probe=lambda job: job())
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


LATE_CLIENT = """
import logging, sys
from protocol.config import ZenohConfig
from protocol.session import open_session
logging.basicConfig(level=logging.INFO, stream=sys.stdout, format="%(message)s")
session = open_session(ZenohConfig(mode="client", connect=[sys.argv[1]], router_wait_s=120))
print("session open", flush=True)
session.close()
"""


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                    reason="needs root and iproute2 to make a network namespace (ip netns)")
def test_a_client_waits_for_its_routers_name_to_resolve(tmp_path):
    # What CI's compose check met: an actor's container up before the router's name was in
    # its DNS. In a namespace of its own, /etc/netns/<ns>/hosts is the client's /etc/hosts.
    ns = f"gcrl-late-{uuid.uuid4().hex[:6]}"
    hosts_file = Path("/etc/netns") / ns / "hosts"
    port = free_port()
    subprocess.run(["ip", "netns", "add", ns], check=True)
    client = None
    try:
        subprocess.run(["ip", "-n", ns, "link", "set", "lo", "up"], check=True)
        hosts_file.parent.mkdir(parents=True)
        hosts_file.write_text("127.0.0.1 localhost\n")
        out = tmp_path / "client.log"
        client = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-c", LATE_CLIENT,
                                   f"tcp/gcrl-late-router:{port}"], cwd=ROOT, stdout=open(out, "w"),
                                  stderr=subprocess.STDOUT)
        wait_until(lambda: "no router reachable" in out.read_text() or client.poll() is not None, 60,
                   "the client's first try to fail")
        assert client.poll() is None, out.read_text()
        router = subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "deploy.cli", "router",
                                   "--listen", f"tcp/127.0.0.1:{port}"], cwd=ROOT,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            with open(hosts_file, "a") as f:  # the same file the client's namespace sees
                f.write("127.0.0.1 gcrl-late-router\n")
            assert client.wait(120) == 0, out.read_text()
        finally:
            router.terminate()
            router.wait(30)
        text = out.read_text()
        assert "no router reachable at tcp/gcrl-late-router" in text and "session open" in text
    finally:
        if client is not None and client.poll() is None:
            client.kill()
        subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        shutil.rmtree(hosts_file.parent, ignore_errors=True)


def test_a_router_that_listens_but_never_comes_back_is_named_and_past_the_limit_ends_the_role():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = router_on(endpoint)
    client = open_session(ZenohConfig(mode="client", connect=[endpoint], gossip_scouting=False, lease_s=1.0))
    clock, up = Clock(), {"listening": True}
    watch = RouterWatch(client, [endpoint], clock, remind_s=30.0, give_up_s=90.0,
                        listening=lambda e: up["listening"], run_probe=lambda job: job())
    try:
        router.close()
        wait_until(lambda: watch.check()[0] == 0, 30, "the client to lose its router")
        clock.now = 31.0
        line = watch.check()[1]
        assert f"though {endpoint} accepts connections" in line and "has not reconnected by itself" in line
        assert "zenoh.exit_without_router_s" in line and not watch.should_exit
        up["listening"] = False  # the router is down, not our session: wait, never exit for that
        clock.now = 95.0
        assert "check that the link and the router are up" in watch.check()[1] and not watch.should_exit
        up["listening"] = True
        clock.now = 96.0
        assert watch.check() == (0, None) and not watch.should_exit  # probed at 95: not again within 5 s
        clock.now = 100.0
        routers, line = watch.check()
        assert watch.should_exit and "exiting after zenoh.exit_without_router_s = 90 s" in line
    finally:
        client.close()


def test_the_watch_never_waits_on_its_probe_and_reminds_when_the_probe_answers():
    # On a cut link a TCP probe blocks for its timeout: the role's loop calls check() on every
    # stats turn, so check() must return at once and say what the probe found once it has.
    import threading

    from protocol.session import ListeningProbe

    class NoRouter:
        class info:
            @staticmethod
            def routers_zid():
                return []

    release, asked = threading.Event(), []
    def blocked_probe(endpoint):
        asked.append(endpoint)
        release.wait(60)
        return True

    clock = Clock()
    watch = RouterWatch(NoRouter(), ["tcp/10.0.0.1:7447"], clock, remind_s=30.0, listening=blocked_probe)
    assert "no router connected" in watch.check()[1]
    clock.now = 31.0
    assert watch.check() == (0, None)  # the reminder is due; its probe is out, and check() did not wait
    wait_until(lambda: asked, 10, "the probe to start on its own thread")
    assert watch.check() == (0, None) and len(asked) == 1  # one probe out at a time
    release.set()
    wait_until(lambda: not watch.probe.busy, 10, "the probe to answer")
    line = watch.check()[1]
    assert "though tcp/10.0.0.1:7447 accepts connections" in line
    assert watch.check() == (0, None)  # reminded: not again until remind_s has passed

    probe = ListeningProbe(["a"], lambda e: (_ for _ in ()).throw(OSError("unreachable")), run=lambda job: job())
    try:
        probe.answer_since(0.0, 0.0)
    except OSError:
        pass
    assert probe.answer_since(0.0, 0.0) == [] and not probe.busy  # a probe that raised answers "none"


class Idle:
    """A role that only keeps its loop turning (the harness does the rest)."""

    role, name, loop, stats_interval_s, withdraw_before_close = "actor", "actor0", "collect loop", 0.05, False

    def setup(self, harness):
        harness.declare_alive()

    def step(self):
        import time

        time.sleep(0.02)

    def status(self):
        return "idle"

    def figures(self):
        return {}

    def close(self):
        pass


def test_a_client_role_whose_zenoh_never_reconnects_exits_for_its_supervisor(loopback_config):
    # The signature of the stuck client: nothing Zenoh answers at the router's address, yet
    # the port takes TCP connections. Here a bare socket holds the port once the router is gone.
    import socket
    import threading

    from protocol.config_loading import with_settings
    from protocol.role import EXIT_NO_SESSION, RoleHarness

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    router = router_on(endpoint)
    config = with_settings(loopback_config, {"zenoh.mode": "client", "zenoh.connect": [endpoint],
                                             "zenoh.lease_s": 1.0, "zenoh.exit_without_router_s": 0.5})
    harness = RoleHarness(config, "actor", "actor0")
    code: list[int] = []
    runner = threading.Thread(target=lambda: code.append(harness.run(Idle())))
    runner.start()
    holder = None
    try:
        wait_until(lambda: harness._router_watch is not None and harness._router_watch.routers() == 1, 30,
                   "the role's client to reach its router")
        router.close()
        wait_until(lambda: harness._router_watch.lost_at is not None, 30, "the role to notice its router gone")
        holder = socket.create_server(("127.0.0.1", port))
        runner.join(120)
        assert not runner.is_alive(), "the role did not end"
        assert code == [EXIT_NO_SESSION] and harness.stop_reason == "no router (zenoh.exit_without_router_s)"
    finally:
        harness.request_stop("test over")
        runner.join(30)
        if holder is not None:
            holder.close()

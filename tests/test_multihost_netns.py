"""The system across four network namespaces: router | learner + detector | actor | actor.

Each namespace is a "host" with its own network stack; a bridge inside the router's
namespace joins them on 10.213.0.0/24 (addresses exist only inside these namespaces; the
root namespace is never touched). The processes are the ones a multi-host user starts:
``gcrl router``, ``gcrl learner``, ``gcrl detector`` and ``gcrl actor --connect``, all
loading deploy/configs/multihost/run.toml. The test cuts one actor's link for 10 s,
restores it, and checks that the actor's chunks reach the learner again, that the other
actor never stopped, and that every process is alive and stops cleanly on SIGTERM.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from deploy.ledger import describe, reconcile
from testkit.launching import ROOT, TINY
from testkit.poll import wait_until

pytestmark = [
    pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None,
                       reason="needs root and iproute2 to make network namespaces (ip netns)"),
    # It cuts a link for 10 s and reads its timeline by the clock: tests/check.sh runs it with
    # nothing beside it. (Beside launched systems it once failed 2 runs in 4, both actors paused
    # on acks the router had dropped; the learner now repeats its acks. deploy/README.md.)
    pytest.mark.alone,
]

SUBNET = "10.213.0"
ROUTER = f"{SUBNET}.1"
PORT = 7447
HOSTS = {"router": 1, "gpu": 2, "cpu0": 3, "cpu1": 4}  # namespace -> last address byte
GCRL = [sys.executable, "-m", "deploy.cli"]
FLOW_FIGURES = {"chunks_sent", "chunks_acked", "chunks_unacknowledged", "chunks_held", "chunks_resent", "version",
                "policy_version", "loop_stalls"}  # what a failure shows of each role's last stats
CONFIG = str(ROOT / "deploy/configs/multihost/run.toml")

# Prints the learner's and actors' Stats as JSON lines; runs inside the router's namespace.
PROBE = """
import json, sys, time
from protocol import keys
from protocol.config import ZenohConfig
from protocol.messages import Stats
from protocol.session import open_session
session = open_session(ZenohConfig(mode="client", connect=[sys.argv[2]]))
def show(sample):
    s = Stats.decode(sample.payload.to_bytes())
    print(json.dumps({"name": s.name, "status": s.status, "unix_time": s.unix_time, "figures": s.figures}),
          flush=True)
sub = session.declare_subscriber(keys.stats(sys.argv[1], "*", "*"), show)
while True:
    time.sleep(1)
"""


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, text=True)


class Hosts:
    """Four namespaces named after this test run, joined by a bridge in the router's."""

    def __init__(self) -> None:
        tag = uuid.uuid4().hex[:6]
        self.ns = {host: f"gcrl-{tag}-{host}" for host in HOSTS}
        self.made: list[str] = []

    def build(self) -> None:
        for name in self.ns.values():
            sh("ip", "netns", "add", name)
            self.made.append(name)
            sh("ip", "-n", name, "link", "set", "lo", "up")
        r = self.ns["router"]
        sh("ip", "-n", r, "link", "add", "br0", "type", "bridge")
        sh("ip", "-n", r, "addr", "add", f"{ROUTER}/24", "dev", "br0")
        sh("ip", "-n", r, "link", "set", "br0", "up")
        for host, last in HOSTS.items():
            if host == "router":
                continue
            # Created inside the namespaces: no interface ever appears in the root one.
            sh("ip", "-n", r, "link", "add", self.port(host), "type", "veth", "peer", "name", "eth0",
               "netns", self.ns[host])
            sh("ip", "-n", r, "link", "set", self.port(host), "master", "br0", "up")
            sh("ip", "-n", self.ns[host], "addr", "add", f"{SUBNET}.{last}/24", "dev", "eth0")
            sh("ip", "-n", self.ns[host], "link", "set", "eth0", "up")

    @staticmethod
    def port(host: str) -> str:
        return f"to-{host}"

    def set_link(self, host: str, up: bool) -> None:
        sh("ip", "-n", self.ns["router"], "link", "set", self.port(host), "up" if up else "down")

    def run(self, host: str, args: list[str], log: Path) -> subprocess.Popen:
        # Zenoh's connector at debug: a failure's dump then shows each reconnect attempt and its end.
        env = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1",
                   RUST_LOG="warn,zenoh::net::runtime::orchestrator=debug")
        return subprocess.Popen(["ip", "netns", "exec", self.ns[host], *args], cwd=ROOT, env=env,
                                stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True)

    def remove(self) -> None:
        for name in self.made:
            subprocess.run(["ip", "netns", "del", name], capture_output=True)


class StatsProbe:
    """Latest Stats figures per process name, read from the probe's output."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc, self.latest, self.lock = proc, {}, threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                item = json.loads(line)
            except ValueError:
                continue
            with self.lock:
                self.latest[item["name"]] = item

    def figure(self, name: str, key: str) -> float:
        with self.lock:
            return float(self.latest.get(name, {}).get("figures", {}).get(key, 0.0))

    def seen(self, name: str) -> bool:
        with self.lock:
            return name in self.latest


def overrides(run_id: str, run_dir: Path) -> list[str]:
    settings = TINY + [
        f"run.id='{run_id}'", f"run.dir='{run_dir}'", "run.total_steps=100000000",
        "learner.device='cpu'", "learner.stats_interval_s=1", "learner.max_policy_lag=100",
        "archive.enabled=false", "actors.mask_timeout_s=1.0", "detector.stats_interval_s=1",
        "run.stall_warn_s=5",  # a loop held past this logs its stack: what a failure below shows
        f"zenoh.connect=['tcp/{ROUTER}:{PORT}']", "zenoh.lease_s=3",
    ]
    return [arg for s in settings for arg in ("--set", s)]


def test_two_actor_hosts_survive_a_cut_link(tmp_path: Path) -> None:
    hosts = Hosts()
    procs: dict[str, subprocess.Popen] = {}
    run_id = f"netns{uuid.uuid4().hex[:6]}"
    logs = tmp_path / "logs"
    logs.mkdir()
    try:
        hosts.build()
        procs["router"] = hosts.run("router", GCRL + ["router", str(ROOT / "deploy/configs/multihost/router.toml"),
                                                      "--listen", f"tcp/{ROUTER}:{PORT}"], logs / "router.log")
        time.sleep(1.0)
        common = overrides(run_id, tmp_path / "run")
        procs["learner"] = hosts.run("gpu", GCRL + ["learner", CONFIG] + common, logs / "learner.log")
        procs["detector"] = hosts.run("gpu", GCRL + ["detector", CONFIG] + common, logs / "detector.log")
        for i in (0, 1):
            procs[f"actor{i}"] = hosts.run(f"cpu{i}", GCRL + ["actor", CONFIG, "--id", str(i), "--connect",
                                                              f"tcp/{ROUTER}:{PORT}"] + common,
                                           logs / f"actor{i}.log")
        probe_proc = subprocess.Popen(["ip", "netns", "exec", hosts.ns["router"], sys.executable, "-c", PROBE,
                                       run_id, f"tcp/{ROUTER}:{PORT}"], cwd=ROOT, stdout=subprocess.PIPE,
                                      stderr=subprocess.DEVNULL, text=True, start_new_session=True)
        procs["probe"] = probe_proc
        probe = StatsProbe(probe_proc)

        def dump() -> str:
            """Every role's stack (SIGUSR1: the harness's faulthandler), log tail and last stats."""
            for name in ("learner", "detector", "actor0", "actor1"):
                if procs[name].poll() is None:
                    os.kill(procs[name].pid, signal.SIGUSR1)
            time.sleep(1.0)  # the dumps are written in the signal handler; let the logs take them
            with probe.lock:
                last = {name: (item["status"], f"{time.time() - item.get('unix_time', 0):.0f} s ago",
                               {k: v for k, v in item["figures"].items() if k in FLOW_FIGURES})
                        for name, item in probe.latest.items()}
            return "\n".join([f"last stats: {last}"] + [f"--- {p.name}\n{p.read_text()[-4000:]}"
                                                          for p in sorted(logs.glob("*.log"))])

        def received(i: int) -> float:
            return probe.figure("learner", f"chunks_received/actor{i}")

        try:
            wait_until(lambda: received(0) >= 3 and received(1) >= 3 and probe.figure("learner", "version") >= 3,
                     90, "both actors' chunks to reach the learner and two updates")
        except AssertionError:
            pytest.fail(f"training did not start across namespaces:\n{dump()}")

        # Cut actor1's host off for 10 s: actor0 must keep going meanwhile.
        before_cut = {i: received(i) for i in (0, 1)}
        hosts.set_link("cpu1", up=False)
        timeline = []  # (s since the cut, actor0's chunks, actor1's chunks, learner version)
        for second in range(10):
            time.sleep(1.0)
            timeline.append((second + 1, received(0), received(1), probe.figure("learner", "version")))
        during = {i: received(i) for i in (0, 1)}
        hosts.set_link("cpu1", up=True)
        print("during the cut (s, actor0 chunks, actor1 chunks, version):", timeline)
        assert during[0] > before_cut[0], f"actor0 stopped while actor1's link was down: {timeline}\n{dump()}"
        restored_from = during[1]
        try:
            wait_until(lambda: received(1) >= restored_from + 3, 40, "actor1's chunks to flow again after restore")
        except AssertionError:
            pytest.fail(f"actor1 did not come back (received {received(1)}, was {restored_from}):\n{dump()}")
        # actor0 goes on too; on a loaded machine it may be paused at its in-flight bound while the
        # learner trains on actor1's resent chunks, so wait for it rather than look once.
        try:
            wait_until(lambda: received(0) > during[0], 40, "actor0's chunks to go on after the restore")
        except AssertionError:
            pytest.fail(f"actor0 stopped after the restore (received {received(0)}, was {during[0]}):\n{dump()}")
        # What actor1 sent into the cut link is held until the learner has trained on it and
        # resent after the restore: none is given up (the one way a chunk could be lost).
        assert "chunks_held" in probe.latest["actor1"]["figures"], "actor1 publishes no chunk-holding figures"
        assert probe.figure("actor1", "chunks_written_off") == 0, dump()
        actor1_log = (logs / "actor1.log").read_text()
        assert "now acting with policy version" in actor1_log

        for name, proc in procs.items():
            assert proc.poll() is None, f"{name} died:\n{dump()}"
        # Responsive: fresh stats from learner and both actors after the restore.
        version = probe.figure("learner", "version")
        wait_until(lambda: probe.figure("learner", "version") > version, 30, "another learner update")
        for name in ("actor0", "actor1", "detector"):
            assert probe.seen(name), f"no stats from {name}"

        # Clean stop: SIGTERM each role, actors first; each exits on its own with 0.
        for name in ("actor0", "actor1", "learner", "detector", "router"):
            os.killpg(procs[name].pid, signal.SIGTERM)
            try:
                code = procs[name].wait(30)
            except subprocess.TimeoutExpired:
                pytest.fail(f"{name} did not stop within 30 s of SIGTERM (deadlocked?):\n{dump()}")
            assert code == 0, f"{name} exited with {code}:\n{dump()}"
        assert (tmp_path / "run" / "checkpoints").exists()
        # What actor1 sent into the cut link and resent after it: each chunk counted once.
        ledger = reconcile(tmp_path / "run")
        assert ledger["processes"] == {"actor": 2, "learner": 1} and ledger["holds"], describe(ledger)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
        hosts.remove()

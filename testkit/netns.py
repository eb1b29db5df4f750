"""Hosts as Linux network namespaces: router | learner + detector | actor | actor.

Each namespace is a "host" with its own network stack; a bridge inside the router's
namespace joins them on 10.213.0.0/24 (addresses exist only inside these namespaces; the
root namespace is never touched). The processes are the ones a multi-host user starts
(``gcrl router``, ``gcrl learner``, ``gcrl detector``, ``gcrl actor --connect``), all loading
deploy/configs/multihost/run.toml. Root and iproute2 only. Used by
``tests/test_multihost_netns.py`` and ``benchmarks/reliability/cut_link_soak.py``.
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
from typing import Any

from testkit.launching import ROOT, TINY

SUBNET = "10.213.0"
ROUTER = f"{SUBNET}.1"
PORT = 7447
ENDPOINT = f"tcp/{ROUTER}:{PORT}"
HOSTS = {"router": 1, "gpu": 2, "cpu0": 3, "cpu1": 4}  # namespace -> last address byte
GCRL = [sys.executable, "-m", "deploy.cli"]
CONFIG = str(ROOT / "deploy/configs/multihost/run.toml")
ROUTER_CONFIG = str(ROOT / "deploy/configs/multihost/router.toml")
FLOW_FIGURES = {"chunks_sent", "chunks_acked", "chunks_unacknowledged", "chunks_held", "chunks_resent", "version",
                "policy_version", "loop_stalls", "zenoh_routers"}  # what a failure shows of each role's last stats
ROLES = ("learner", "detector", "actor0", "actor1")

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


def can_make_namespaces() -> bool:
    return os.geteuid() == 0 and shutil.which("ip") is not None


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, text=True)


class Hosts:
    """Four namespaces named after this run, joined by a bridge in the router's."""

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

    def received(self, actor: int) -> float:
        """The learner's count of chunks received from actor ``actor``."""
        return self.figure("learner", f"chunks_received/actor{actor}")


def overrides(run_id: str, run_dir: Path, extra: list[str] = ()) -> list[str]:
    """``--set`` arguments: the tiny shapes, this run's id and directory, the router's address."""
    settings = TINY + [
        f"run.id='{run_id}'", f"run.dir='{run_dir}'", "run.total_steps=100000000",
        "learner.device='cpu'", "learner.stats_interval_s=1", "learner.max_policy_lag=100",
        "archive.enabled=false", "actors.mask_timeout_s=1.0", "detector.stats_interval_s=1",
        "run.stall_warn_s=5",  # a loop held past this logs its stack: what a failure shows
        f"zenoh.connect=['{ENDPOINT}']", "zenoh.lease_s=3", *extra,
    ]
    return [arg for s in settings for arg in ("--set", s)]


class System:
    """The four hosts, their five processes and a stats probe; ``with`` tears all of it down."""

    def __init__(self, run_dir: Path, logs: Path, extra: list[str] = ()) -> None:
        self.hosts, self.procs = Hosts(), {}
        self.run_id = f"netns{uuid.uuid4().hex[:6]}"
        self.run_dir, self.logs, self.extra = run_dir, logs, list(extra)
        self.probe: StatsProbe | None = None

    def __enter__(self) -> System:
        self.logs.mkdir(parents=True, exist_ok=True)
        try:
            self.start()
        except BaseException:
            self.__exit__()
            raise
        return self

    def start(self) -> None:
        self.hosts.build()
        self.procs["router"] = self.hosts.run("router", GCRL + ["router", ROUTER_CONFIG, "--listen", ENDPOINT],
                                              self.logs / "router.log")
        time.sleep(1.0)
        common = overrides(self.run_id, self.run_dir, self.extra)
        self.procs["learner"] = self.hosts.run("gpu", GCRL + ["learner", CONFIG] + common, self.logs / "learner.log")
        self.procs["detector"] = self.hosts.run("gpu", GCRL + ["detector", CONFIG] + common,
                                                self.logs / "detector.log")
        for i in (0, 1):
            self.procs[f"actor{i}"] = self.hosts.run(
                f"cpu{i}", GCRL + ["actor", CONFIG, "--id", str(i), "--connect", ENDPOINT] + common,
                self.logs / f"actor{i}.log")
        probe = subprocess.Popen(["ip", "netns", "exec", self.hosts.ns["router"], sys.executable, "-c", PROBE,
                                  self.run_id, ENDPOINT], cwd=ROOT, stdout=subprocess.PIPE,
                                 stderr=subprocess.DEVNULL, text=True, start_new_session=True)
        self.procs["probe"] = probe
        self.probe = StatsProbe(probe)

    def dump(self) -> str:
        """Every role's stack (SIGUSR1: the harness's faulthandler), log tail and last stats."""
        for name in ROLES:
            if self.procs[name].poll() is None:
                os.kill(self.procs[name].pid, signal.SIGUSR1)
        time.sleep(1.0)  # the dumps are written in the signal handler; let the logs take them
        with self.probe.lock:
            last = {name: (item["status"], f"{time.time() - item.get('unix_time', 0):.0f} s ago",
                           {k: v for k, v in item["figures"].items() if k in FLOW_FIGURES})
                    for name, item in self.probe.latest.items()}
        return "\n".join([f"last stats: {last}"] + [f"--- {p.name}\n{p.read_text()[-4000:]}"
                                                      for p in sorted(self.logs.glob("*.log"))])

    def stop(self, timeout_s: float = 30.0) -> dict[str, Any]:
        """SIGTERM each role, actors first: name -> exit status, or 'hung' when it did not stop."""
        codes: dict[str, Any] = {}
        for name in ("actor0", "actor1", "learner", "detector", "router"):
            proc = self.procs[name]
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
            try:
                codes[name] = proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                codes[name] = "hung"
        return codes

    def __exit__(self, *exc_info: Any) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
        self.hosts.remove()

"""Launching the real system from tests: a tiny config, subprocesses, and waiting helpers."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from deploy.live_view import RunMonitor
from protocol.config import ZenohConfig
from protocol.session import free_port, open_session

ROOT = Path(__file__).resolve().parent.parent
TINY = [
    "env.image_size=36", "env.max_steps=40", "env.n_objects=2", "env.control='ee_delta'",
    "actors.envs_per_actor=1", "actors.chunk_steps=32", "actors.mask_sync='latest'",
    "learner.steps_per_update=128", "learner.minibatch_size=64", "learner.epochs=1",
    "learner.hidden=32", "learner.checkpoint_interval_s=5", "detector.backend='oracle'",
    "archive.rotate_episodes=5",
]


def launch(tmp_path: Path, run_id: str, extra: list[str], flags: tuple[str, ...] = ()) -> subprocess.Popen:
    """``gcrl launch`` of the tiny config in its own session (so a test can signal the group);
    ``flags``: more arguments, e.g. ``("--resume",)``."""
    args = [sys.executable, "-m", "deploy.cli", "launch", str(ROOT / "deploy/configs/smoke.toml"), "--no-live",
            *flags]
    for item in TINY + [f"run.id='{run_id}'", f"run.dir='{tmp_path / run_id}'"] + extra:
        args += ["--set", item]
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1")
    return subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)


def finish(proc: subprocess.Popen, timeout: float) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        pytest.fail(f"launch did not finish in {timeout} s:\n{out[-4000:]}")
    return out


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is as good as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def read_processes(run_dir: Path) -> dict:
    for _ in range(100):
        try:
            return json.loads((run_dir / "processes.json").read_text())
        except (OSError, ValueError):
            time.sleep(0.1)
    raise AssertionError("launcher never wrote processes.json")


def log_text(path: Path) -> str:
    return path.read_text() if path.exists() else ""


def wait_for(predicate, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


class Run:
    """A launched run plus a Zenoh session watching its stats, stopped with Ctrl-C at the end."""

    def __init__(self, tmp_path: Path, name: str, extra: list[str]) -> None:
        self.port = free_port()
        self.run_dir = tmp_path / name
        self.proc = launch(tmp_path, name, [f"zenoh.hub_port={self.port}"] + extra)
        self.session = None
        for _ in range(50):
            try:
                self.session = open_session(ZenohConfig(), listen=[], connect=[f"tcp/127.0.0.1:{self.port}"])
                break
            except RuntimeError:
                time.sleep(0.2)
        assert self.session is not None, "could not connect to the launcher's hub"
        self.monitor = RunMonitor(self.session, name)
        self.subscribers: list = []

    def pid(self, name: str) -> int:
        return next(p["pid"] for p in read_processes(self.run_dir)["processes"] if p["name"] == name)

    def restarts(self, name: str) -> int:
        return next(p["restarts"] for p in read_processes(self.run_dir)["processes"] if p["name"] == name)

    def log(self, name: str) -> str:
        return log_text(self.run_dir / "logs" / f"{name}.log")

    def stop(self) -> str:
        for sub in self.subscribers:
            sub.undeclare()
        self.monitor.close()
        self.session.close()
        os.killpg(self.proc.pid, signal.SIGINT)
        return finish(self.proc, 90)

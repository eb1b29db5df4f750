"""Launching the real system as a subprocess: a tiny config, its processes.json, its logs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from protocol.run_dir import pid_running as pid_alive  # a zombie counts as gone

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "deploy/configs/smoke.toml"
TINY = [
    "env.image_size=36", "env.max_steps=40", "env.n_objects=2", "env.control='ee_delta'",
    "actors.envs_per_actor=1", "actors.chunk_steps=32", "actors.mask_sync='latest'",
    "learner.steps_per_update=128", "learner.minibatch_size=64", "learner.epochs=1",
    "learner.hidden=32", "learner.checkpoint_interval_s=5", "detector.backend='oracle'",
    "archive.rotate_episodes=5",
]
__all__ = ["ROOT", "SMOKE", "TINY", "Run", "finish", "launch", "launch_command", "log_text", "pid_alive", "process_table",
           "read_processes"]


def launch_command(config: str | Path | None, settings: Sequence[str], flags: Sequence[str] = ()) -> list[str]:
    """``gcrl launch CONFIG --no-live FLAGS`` with one ``--set`` per setting (later ones win);
    ``config`` None: the embedded default config."""
    args = [sys.executable, "-m", "deploy.cli", "launch", *([str(config)] if config else []), "--no-live", *flags]
    for item in settings:
        args += ["--set", item]
    return args


def launch(tmp_path: Path, run_id: str, extra: Sequence[str], flags: Sequence[str] = (), *,
           config: str | Path = SMOKE, base: Sequence[str] = TINY, stdout: Any = subprocess.PIPE) -> subprocess.Popen:
    """``gcrl launch`` of ``config`` shrunk by ``base`` (the tiny settings), then ``extra``, in
    ``tmp_path / run_id`` and in its own session, so the caller can signal the whole group;
    ``flags``: more arguments, e.g. ``("--resume",)``; ``stdout``: where its output goes (text)."""
    settings = [*base, *extra, f"run.id='{run_id}'", f"run.dir='{tmp_path / run_id}'"]
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1")
    return subprocess.Popen(launch_command(config, settings, flags), cwd=ROOT, env=env, stdout=stdout,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def finish(proc: subprocess.Popen, timeout: float) -> str:
    """The launcher's output once it exits; past ``timeout`` its group is killed and the test fails."""
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        raise AssertionError(f"launch did not finish in {timeout} s:\n{(out or '')[-4000:]}") from None
    return out


def read_processes(run_dir: Path, timeout_s: float = 10.0) -> dict[str, Any]:
    """The run's ``processes.json`` (launcher pid, each process's name, role, pid, restarts),
    waiting up to ``timeout_s`` for the launcher to write it (it replaces the file whole)."""
    give_up = time.monotonic() + timeout_s
    while True:
        try:
            return dict(json.loads((Path(run_dir) / "processes.json").read_text()))
        except (OSError, ValueError):
            if time.monotonic() > give_up:
                raise AssertionError(f"{run_dir}/processes.json never appeared: did gcrl launch start?") from None
            time.sleep(0.1)


def process_table(run_dir: Path, timeout_s: float = 10.0) -> dict[str, dict[str, Any]]:
    """:func:`read_processes`' processes by name."""
    return {p["name"]: p for p in read_processes(run_dir, timeout_s)["processes"]}


def log_text(path: Path) -> str:
    return path.read_text() if path.exists() else ""


class Run:
    """A launched tiny run plus a Zenoh session watching it (``monitor``: the live view's
    ``RunMonitor``), stopped with Ctrl-C at the end."""

    def __init__(self, tmp_path: Path, name: str, extra: Sequence[str]) -> None:
        from deploy.live_view import RunMonitor
        from protocol.config import ZenohConfig
        from protocol.session import free_port, open_session
        from testkit.poll import eventually

        self.port = free_port()
        self.run_dir = tmp_path / name
        self.proc = launch(tmp_path, name, [f"zenoh.hub_port={self.port}", *extra])
        self.session: Any = None

        def connected() -> bool:
            try:
                self.session = open_session(ZenohConfig(), listen=[], connect=[f"tcp/127.0.0.1:{self.port}"])
            except RuntimeError:
                return False
            return True

        assert eventually(connected, 10.0, 0.2), "could not connect to the launcher's hub"
        self.monitor = RunMonitor(self.session, name)
        self.subscribers: list[Any] = []

    def pid(self, name: str) -> int:
        return int(process_table(self.run_dir)[name]["pid"])

    def restarts(self, name: str) -> int:
        return int(process_table(self.run_dir)[name]["restarts"])

    def log(self, name: str) -> str:
        return log_text(self.run_dir / "logs" / f"{name}.log")

    def stop(self) -> str:
        for sub in self.subscribers:
            sub.undeclare()
        self.monitor.close()
        self.session.close()
        os.killpg(self.proc.pid, signal.SIGINT)
        return finish(self.proc, 90)

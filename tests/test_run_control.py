"""Configuration errors stop a launch at once, one run per directory, no orphans (issue 17: 2, 4, 5)."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from protocol.exit_status import EXIT_CONFIG
from protocol.run_dir import LOCK_NAME, RunDirHoldsRun, RunDirInUse, RunDirLock, claim_run_dir
from testkit.launching import ROOT, Run, finish, launch, log_text, pid_alive, read_processes
from testkit.poll import eventually, wait_until

ENV = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1")


def gcrl(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], cwd=ROOT, env=ENV, capture_output=True,
                          text=True, timeout=timeout)


def checksums(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


class LockHolder:
    """Another process holding a run directory, as a running launcher would."""

    def __init__(self, run_dir: Path) -> None:
        code = ("import sys; from protocol.run_dir import RunDirLock; "
                f"RunDirLock.acquire({str(run_dir)!r}, 'a test holder'); print('held', flush=True); sys.stdin.read()")
        self.proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        assert self.proc.stdout.readline().strip() == "held"

    def kill(self) -> None:
        self.proc.kill()  # as SIGKILL / the OOM killer would: the lock file stays behind
        self.proc.wait(30)


def test_a_held_directory_is_refused_naming_its_holder_and_a_dead_holder_is_taken_over(tmp_path: Path) -> None:
    holder = LockHolder(tmp_path)
    try:
        with pytest.raises(RunDirInUse, match=rf"in use by a test holder \(pid {holder.proc.pid} on host '"):
            RunDirLock.acquire(tmp_path, "gcrl launch")
    finally:
        holder.kill()
    assert (tmp_path / LOCK_NAME).is_file()
    lock = RunDirLock.acquire(tmp_path, "gcrl launch")
    assert lock.took_over is not None and lock.took_over["pid"] == holder.proc.pid
    assert "not running" in lock.took_over["stale_because"]
    with pytest.raises(RunDirInUse, match=f"pid {os.getpid()}"):  # held by this process: no second holder
        RunDirLock.acquire(tmp_path, "gcrl launch")
    lock.release()
    assert not (tmp_path / LOCK_NAME).exists()


def test_an_earlier_run_needs_resume_or_fresh_and_fresh_moves_it_aside_untouched(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "ckpt_00000006.pt").write_bytes(b"weights")
    (run_dir / "metrics.csv").write_text("update,version\n1,1\n")
    (run_dir / "logs").mkdir()
    (run_dir / "logs" / "learner.log").write_text("trained\n")
    before = checksums(run_dir)
    with pytest.raises(RunDirHoldsRun) as refused:
        claim_run_dir(run_dir, "gcrl launch")
    for choice in ("--resume", "--fresh", "run.dir", "run.old-<timestamp>", "checkpoints/ckpt_00000006.pt"):
        assert choice in str(refused.value)
    assert checksums(run_dir) == before  # the refusal left no trace, not even a lock
    claim_run_dir(run_dir, "gcrl launch", resume=True).release()
    assert checksums(run_dir) == before

    lock = claim_run_dir(run_dir, "gcrl launch", fresh=True)
    try:
        assert lock.moved_aside is not None and lock.moved_aside.name.startswith("run.old-")
        assert checksums(lock.moved_aside) == before
        assert [p.name for p in run_dir.iterdir()] == [LOCK_NAME]
    finally:
        lock.release()
    assert list(run_dir.iterdir()) == []


def test_a_learner_by_hand_holds_its_directory_too(tmp_path: Path) -> None:
    """Refused before it opens any session: a directory with an earlier run's checkpoints,
    and one held by another process."""
    config = [str(ROOT / "deploy/configs/smoke.toml"), "--set", f"run.dir='{tmp_path}'"]
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / "latest.pt").write_bytes(b"weights")
    refused = gcrl("learner", *config)
    assert refused.returncode == EXIT_CONFIG, refused.stderr
    assert "already holds a run" in refused.stderr and "--resume" in refused.stderr and "--fresh" in refused.stderr
    holder = LockHolder(tmp_path)
    try:
        busy = gcrl("learner", *config, "--resume")
    finally:
        holder.kill()
    assert busy.returncode == EXIT_CONFIG and f"in use by a test holder (pid {holder.proc.pid}" in busy.stderr, busy.stderr


def test_detector_check_loads_the_backend_or_says_what_is_missing() -> None:
    ok = gcrl("detector", "--check", str(ROOT / "deploy/configs/smoke.toml"))
    assert ok.returncode == 0 and "'oracle' loads" in ok.stdout, ok.stdout + ok.stderr
    missing = gcrl("detector", "--check", str(ROOT / "deploy/configs/smoke.toml"),
                   "--set", "detector.backend='grounding_dino'", "--set", "detector.model_dir='/nowhere/gd'")
    assert missing.returncode == EXIT_CONFIG
    assert "detector.model_dir '/nowhere/gd' does not exist" in missing.stderr and "Traceback" not in missing.stderr


def test_a_launch_whose_backend_cannot_load_stops_within_30_s_with_its_message_last(tmp_path: Path) -> None:
    started = time.monotonic()
    proc = launch(tmp_path, "nomodel", ["detector.backend='grounding_dino'"])
    out = finish(proc, 120)
    seconds = time.monotonic() - started
    assert proc.returncode == EXIT_CONFIG, out[-3000:]
    assert seconds < 30, f"took {seconds:.0f} s:\n{out[-3000:]}"
    last = out.strip().splitlines()[-1]
    assert last.startswith("detector cannot start: cannot start the grounding_dino backend:"), out[-3000:]
    assert "needs detector.model_dir" in last and "--set detector.model_dir=DIR" in last
    assert "restarting" not in out
    run_dir = tmp_path / "nomodel"
    assert not list((run_dir / "logs").glob("actor*.log")), "no actor may start before the detector serves"
    assert [p["exit_codes"] for p in read_processes(run_dir)["processes"] if p["role"] == "detector"] == [[EXIT_CONFIG]]
    assert not (run_dir / LOCK_NAME).exists()


def test_launching_twice_at_once_and_twice_in_a_row_refuses_and_changes_nothing(tmp_path: Path) -> None:
    run_dir = tmp_path / "twice"
    budget = ["actors.count=1", "run.total_steps=256", "run.time_budget_s=150"]
    first = launch(tmp_path, "twice", budget)
    try:
        wait_until(lambda: (run_dir / LOCK_NAME).is_file() and (run_dir / "processes.json").is_file(), 60,
                 "the first launch to hold its directory")
        started = time.monotonic()
        second = launch(tmp_path, "twice", budget)
        out = finish(second, 60)
        assert second.returncode == EXIT_CONFIG, out[-3000:]
        assert f"is in use by gcrl launch (pid {first.pid} on host" in out and "command: gcrl launch" in out, out
        assert time.monotonic() - started < 30, "a refusal is said at once"
    finally:
        first_out = finish(first, 240)
    assert first.returncode == 0, first_out[-3000:]
    assert "already holds a run" not in first_out
    before = checksums(run_dir)
    assert "metrics.csv" in before and any(k.startswith("rollouts/") for k in before)

    again = launch(tmp_path, "twice", budget)
    out = finish(again, 60)
    assert again.returncode == EXIT_CONFIG, out[-3000:]
    assert "already holds a run" in out and "--resume" in out and "--fresh" in out and "run.dir" in out, out
    assert checksums(run_dir) == before, "a refused launch must not touch the earlier run"


def test_a_sigkilled_launcher_leaves_no_process_behind_and_the_run_resumes(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    from learner.checkpoint import load_checkpoint
    from protocol.config import ZenohConfig

    lease_s = ZenohConfig().lease_s
    run_dir = tmp_path / "orphans"
    proc = launch(tmp_path, "orphans", ["actors.count=2", "run.total_steps=100000000", "run.time_budget_s=600"])
    try:
        wait_until(lambda: (run_dir / "checkpoints" / "latest.pt").is_file()
                 and all("collecting with policy version" in log_text(run_dir / "logs" / f"actor{i}.log")
                         for i in (0, 1)), 180, "a checkpoint and both actors collecting")
        names = {p["pid"]: p["name"] for p in read_processes(run_dir)["processes"] if p["pid"]}
        children = list(names)
        assert len(children) == 4 and all(pid_alive(pid) for pid in children)
        os.kill(proc.pid, signal.SIGKILL)  # what the OOM killer or a closed terminal does
        killed = time.monotonic()
        proc.wait(timeout=30)  # the launcher itself; its children may hold its output pipe a while yet
        # Drained beside the wait below, so a child still writing to the pipe never blocks on it.
        threading.Thread(target=proc.communicate, daemon=True).start()
        last_exit: dict[int, float] = {}

        def all_gone() -> bool:
            for pid in children:
                if pid not in last_exit and not pid_alive(pid):
                    last_exit[pid] = time.monotonic() - killed
            return len(last_exit) == len(children)

        assert eventually(all_gone, lease_s + 60), \
            f"still running {lease_s + 60:g} s after the launcher: {[names[p] for p in children if p not in last_exit]}"
        gone_after = max(last_exit.values())
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    exits = {p["name"]: round(last_exit[p["pid"]], 1) for p in read_processes(run_dir)["processes"]}
    assert gone_after <= lease_s + 5, f"its processes outlived the launcher by {gone_after:.1f} s: {exits}"
    assert "stopping (SIGTERM): final checkpoint" in log_text(run_dir / "logs" / "learner.log"), \
        "the learner stops through its own SIGTERM handling, with a final checkpoint"

    files = sorted((run_dir / "rollouts").glob("*.mcap"))
    steps = 0
    for path in files:  # every file closed cleanly: the stock reader reads it to the end
        with open(path, "rb") as f:
            reader = make_reader(f)
            assert reader.get_summary() is not None, f"{path.name} was not closed"
            steps += sum(1 for schema, _, _ in reader.iter_messages() if schema and schema.name == "gcrl.StepRecord")
    assert files and steps > 0
    trained = load_checkpoint(run_dir)["progress"]

    resumed = launch(tmp_path, "orphans", ["actors.count=2", f"run.total_steps={trained['env_steps'] + 256}",
                                           "run.time_budget_s=600"], flags=("--resume",))
    out = finish(resumed, 240)
    assert resumed.returncode == 0, out[-3000:]
    assert "took over the lock" in out and "learner reached its step budget" in out, out[-3000:]
    assert f"resumed from {run_dir}/checkpoints at version {trained['version']}" in log_text(
        run_dir / "logs" / "learner.log")
    assert load_checkpoint(run_dir)["progress"]["version"] > trained["version"]


def test_a_stop_during_a_long_update_ends_it_and_a_second_signal_hurries_but_leaves_nothing(tmp_path: Path) -> None:
    # An update of many epochs on a tiny network stands in for the paper's 224 px update on a
    # CPU (minutes): the stop must not wait for it. Then SIGTERM twice, as `timeout` passing on
    # a SIGTERM the shell sent too does: every process still ends, none is left behind.
    run = Run(tmp_path, "longupdate", ["actors.count=1", "learner.epochs=100000", "run.total_steps=100000000",
                                       "run.time_budget_s=600"])
    try:
        def learner_status() -> str:
            with run.monitor.lock:
                stats = run.monitor.stats.get(("learner", "learner"))
            return stats.status if stats else ""

        wait_until(lambda: learner_status().startswith("updating"), 180, "the learner inside its first update")
        children = [p["pid"] for p in read_processes(run.run_dir)["processes"] if p["pid"]]
        run.monitor.close()
        run.session.close()
        os.kill(run.proc.pid, signal.SIGTERM)
        time.sleep(0.3)
        os.kill(run.proc.pid, signal.SIGTERM)
        out = finish(run.proc, 90)
    finally:
        if run.proc.poll() is None:
            os.killpg(run.proc.pid, signal.SIGKILL)
    assert all(not pid_alive(pid) for pid in children), out[-2000:]
    learner_log = run.log("learner")
    assert "stopping during update v0 -> v1" in learner_log, learner_log[-2000:]
    assert "final checkpoint at version 0" in learner_log, learner_log[-2000:]

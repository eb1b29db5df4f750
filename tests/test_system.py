"""The whole system on real processes and real Zenoh: launch, learn, scale, restart, stop."""

from __future__ import annotations

import csv
import os
import re
import signal
from pathlib import Path

from launching import finish, launch, log_text, pid_alive, read_processes, wait_for


def test_launch_two_actors_trains_and_switches_policies(tmp_path: Path) -> None:
    run_dir = tmp_path / "two"
    proc = launch(tmp_path, "two", ["actors.count=2", "run.total_steps=640", "run.time_budget_s=150"])
    out = finish(proc, 200)
    assert proc.returncode == 0, out[-4000:]
    assert "learner reached its step budget" in out, out[-3000:]
    rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
    assert len(rows) >= 4, "expected several PPO updates"
    for actor in (0, 1):
        actor_log = (run_dir / "logs" / f"actor{actor}.log").read_text()
        versions = [int(v) for v in re.findall(r"now acting with policy version (\d+)", actor_log)]
        assert versions and max(versions) >= 2, f"actor{actor} never switched to a newer policy:\n{actor_log[-2000:]}"
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert (run_dir / "learning_curves.png").stat().st_size > 0
    assert list((run_dir / "checkpoints").glob("*")), learner_log[-2000:]
    table = read_processes(run_dir)
    assert not any(pid_alive(p["pid"]) for p in table["processes"] if p["pid"])


def test_count_override_restart_and_ctrl_c(tmp_path: Path) -> None:
    run_dir = tmp_path / "three"
    proc = launch(tmp_path, "three", ["actors.count=3", "run.total_steps=1000000", "run.time_budget_s=300"])
    try:
        table = read_processes(run_dir)
        actors = [p for p in table["processes"] if p["role"] == "actor"]
        assert len(actors) == 3
        wait_for(lambda: "now acting with policy version" in log_text(run_dir / "logs/actor1.log"),
                 90, "actor1 to collect")
        victim = actors[1]["pid"]
        os.kill(victim, signal.SIGKILL)
        wait_for(lambda: read_processes(run_dir)["processes"][3]["restarts"] == 1, 30, "actor1 restart")
        restarted = read_processes(run_dir)["processes"][3]
        assert restarted["pid"] != victim and pid_alive(restarted["pid"])
        wait_for(lambda: log_text(run_dir / "logs/actor1.log").count("collecting with policy version") >= 2,
                 90, "restarted actor1 to collect again")
    finally:
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in the terminal does
    out = finish(proc, 60)
    assert "restarting (1/3) actor1 exited with code -9" in out, out[-3000:]
    table = read_processes(run_dir)
    pids = [p["pid"] for p in table["processes"] if p["pid"]] + [table["launcher_pid"]]
    wait_for(lambda: not any(pid_alive(pid) for pid in pids), 10, "every process to exit")

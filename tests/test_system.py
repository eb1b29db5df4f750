"""The whole system on real processes and real Zenoh: launch, learn, scale, restart, stop."""

from __future__ import annotations

import csv
import os
import re
import signal
from pathlib import Path

from testkit.launching import Run, finish, launch, log_text, pid_alive, read_processes
from testkit.poll import wait_until


def test_launch_two_actors_trains_and_switches_policies(tmp_path: Path) -> None:
    run_dir = tmp_path / "two"
    proc = launch(tmp_path, "two", ["actors.count=2", "run.total_steps=640", "run.time_budget_s=150",
                                    "detector.replicas=2", "detector.stats_interval_s=0.5"])
    out = finish(proc, 200)
    assert proc.returncode == 0, out[-4000:]
    assert "learner reached its step budget" in out, out[-3000:]
    rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
    assert len(rows) >= 4, "expected several PPO updates"
    for actor in (0, 1):
        actor_log = (run_dir / "logs" / f"actor{actor}.log").read_text()
        versions = [int(v) for v in re.findall(r"now acting with policy version (\d+)", actor_log)]
        assert versions and max(versions) >= 2, f"actor{actor} never switched to a newer policy:\n{actor_log[-2000:]}"
    for replica in ("detector0", "detector1"):  # both served: the actors spread their requests
        served = re.findall(r"([\d.]+) req/s", (run_dir / "logs" / f"{replica}.log").read_text())
        assert any(float(rate) > 0 for rate in served), f"{replica} served no request"
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert (run_dir / "learning_curves.png").stat().st_size > 0
    assert list((run_dir / "checkpoints").glob("*")), learner_log[-2000:]
    table = read_processes(run_dir)
    assert not any(pid_alive(p["pid"]) for p in table["processes"] if p["pid"])


def test_env_seeds_are_new_for_every_incarnation_and_stable_for_the_first() -> None:
    from actors.process import env_seed

    first = {env_seed(0, a, e) for a in range(3) for e in range(4)}
    assert len(first) == 12 and env_seed(0, 1, 2) == env_seed(0, 1, 2, "train", 0)
    later = {env_seed(0, a, e, "train", k) for a in range(3) for e in range(4) for k in (1, 2, 1000)}
    assert len(later) == 36 and not later & first
    assert env_seed(0, 0, 0, "eval") not in first | later


def test_a_resumed_launch_counts_its_launches_and_the_time_already_spent(tmp_path: Path) -> None:
    from deploy.launch import Launcher
    from protocol.config import SystemConfig
    from protocol.config_loading import load_config

    config = load_config(SystemConfig, overrides=[f"run.dir='{tmp_path}'", "run.time_budget_s=600"])
    first = Launcher(config)
    assert (first.launch_number, first.seconds_before) == (0, 0.0)
    (tmp_path / "processes.json").write_text('{"launch": 2, "processes": []}')
    (tmp_path / "metrics.csv").write_text("update,wall_s\n1,50.5\n2,120.25\n")
    resumed = Launcher(config, resume=True)
    assert resumed.launch_number == 3 and resumed.seconds_before == 120.25
    actor_kwargs = [p.kwargs for p in resumed.processes if p.role == "actor"]
    assert actor_kwargs and all(k["incarnation"] == 3000 for k in actor_kwargs)


def test_count_override_restart_and_ctrl_c(tmp_path: Path) -> None:
    run_dir = tmp_path / "three"
    proc = launch(tmp_path, "three", ["actors.count=3", "run.total_steps=1000000", "run.time_budget_s=300"])
    try:
        table = read_processes(run_dir)
        actors = [p for p in table["processes"] if p["role"] == "actor"]
        assert len(actors) == 3
        wait_until(lambda: "now acting with policy version" in log_text(run_dir / "logs/actor1.log"),
                 90, "actor1 to collect")
        # Read again: the first table may be written while only the detector has started.
        victim = [p for p in read_processes(run_dir)["processes"] if p["role"] == "actor"][1]["pid"]
        os.kill(victim, signal.SIGKILL)
        wait_until(lambda: read_processes(run_dir)["processes"][3]["restarts"] == 1, 30, "actor1 restart")
        restarted = read_processes(run_dir)["processes"][3]
        assert restarted["pid"] != victim and pid_alive(restarted["pid"])
        wait_until(lambda: log_text(run_dir / "logs/actor1.log").count("collecting with policy version") >= 2,
                 90, "restarted actor1 to collect again")
        assert "(incarnation 1)" in log_text(run_dir / "logs/actor1.log"), "a restart must play new episodes"
    finally:
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in the terminal does
    out = finish(proc, 60)
    assert "restarting (1/3) actor1 exited with code -9" in out, out[-3000:]
    table = read_processes(run_dir)
    pids = [p["pid"] for p in table["processes"] if p["pid"]] + [table["launcher_pid"]]
    wait_until(lambda: not any(pid_alive(pid) for pid in pids), 10, "every process to exit")


def test_archive_of_a_real_launch_matches_what_actors_sent(tmp_path: Path) -> None:
    """Read with the stock mcap reader: steps, actions and rewards equal the chunks on the wire."""
    import json as jsonlib
    from collections import defaultdict

    import numpy as np
    from mcap.reader import make_reader

    from protocol import keys
    from protocol.messages import EpisodeReport, TrajectoryChunk

    chunks: dict[tuple[int, int], dict[int, TrajectoryChunk]] = defaultdict(dict)
    reports: list = []
    run = Run(tmp_path, "archived", ["actors.count=2", "run.total_steps=512", "run.time_budget_s=150"])
    run.subscribers.append(run.session.declare_subscriber(
        keys.trajectories("archived"),
        lambda s: (lambda c: chunks[(c.actor_id, c.env_id)].__setitem__(c.chunk_index, c))(
            TrajectoryChunk.decode(s.payload.to_bytes()))))
    run.subscribers.append(run.session.declare_subscriber(
        keys.episodes("archived"), lambda s: reports.append(EpisodeReport.decode(s.payload.to_bytes()).summary)))
    out = finish(run.proc, 200)
    run.stop()
    assert run.proc.returncode == 0, out[-3000:]

    archived: dict[tuple[int, int], list[dict]] = defaultdict(list)
    for path in sorted((run.run_dir / "rollouts").glob("*.mcap")):
        with open(path, "rb") as f:
            reader = make_reader(f)
            for schema, _channel, message in reader.iter_messages():
                if schema is not None and schema.name == "gcrl.StepRecord":
                    record = jsonlib.loads(message.data)
                    archived[(record["actor_id"], record["env_id"])].append(record)
    assert set(archived) == {(0, 0), (1, 0)}
    compared = 0
    for key, records in archived.items():
        records.sort(key=lambda r: (r["episode"], r["step"]))
        got = chunks[key]
        assert 0 in got, f"the test missed the first chunk of {key}"
        sent = [got[i] for i in range(len(got)) if i in got]
        actions = np.concatenate([c.actions for c in sent])
        rewards = np.concatenate([c.rewards for c in sent])
        n = min(len(actions), len(records))
        assert n >= 64
        np.testing.assert_allclose([r["action"] for r in records[:n]], actions[:n], rtol=1e-6)
        np.testing.assert_allclose([r["reward"] for r in records[:n]], rewards[:n], rtol=1e-6)
        compared += n
    for summary in reports:  # every finished episode is in the archive with its full length
        steps = [r for r in archived[(summary.actor_id, summary.env_id)] if r["episode"] == summary.episode]
        assert len(steps) == summary.length
        assert abs(sum(r["reward"] for r in steps) - summary.episode_return) < 1e-3
    assert reports and compared > 0

"""Bad input at full speed against a real launched system (benchmarks/reliability/fuzz_stress.py).

A separate process floods every key and queryable of a run with malformed payloads while
the actors, the detector and the learner train; every malformed one must be counted by
its receiver under a name, mask requests refused as 'bad_request', nothing may crash or
restart, a garbage Control must stop nothing, and training must go on.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from protocol.session import free_port
from testkit.launching import ROOT, finish, launch, log_text, pid_alive, read_processes
from testkit.poll import wait_until


def test_flood_of_bad_messages_is_counted_and_training_goes_on(tmp_path: Path) -> None:
    port = free_port()
    run_dir = tmp_path / "fuzz"
    proc = launch(tmp_path, "fuzz", ["actors.count=2", "run.total_steps=100000000", "run.time_budget_s=300",
                                     f"zenoh.hub_port={port}", "learner.stats_interval_s=1",
                                     "detector.stats_interval_s=1", "archive.enabled=false"])
    try:
        wait_until(lambda: all("now acting with policy version 1" in log_text(run_dir / f"logs/actor{i}.log")
                             for i in (0, 1)), 120, "both actors to act with a trained policy")
        report_path = tmp_path / "fuzz.json"
        fuzzer = subprocess.run(
            [sys.executable, "-m", "benchmarks.reliability.fuzz_stress", "--connect", f"tcp/127.0.0.1:{port}",
             "--run-id", "fuzz", "--seconds", "15", "--json", str(report_path)],
            cwd=ROOT, capture_output=True, text=True, timeout=120,
        )
        report = json.loads(report_path.read_text())["figures"]  # benchmarks/record.py's layout
        assert report["actors"] == 2, fuzzer.stdout
        # Bad input really went to every key, at speed.
        for key in ("trajectory", "weights", "control", "stats", "episodes", "ack_0", "ack_1"):
            assert report[f"sent_{key}"] > 50, fuzzer.stdout
        assert report["sent_mask_malformed"] > 20 and report["sent_mask_valid"] > 0, fuzzer.stdout
        # Each malformed message counted by each of its receivers, under its name.
        for key, expected in report.items():
            if key.startswith("expected_"):
                assert report["counted_" + key[9:]] == expected, (key, fuzzer.stdout)
        assert report["reply_mask_malformed_to_bad_request"] == report["sent_mask_malformed"], fuzzer.stdout
        assert report["decoder_crashes"] == 0
        assert report["latest_weights_always_answered"], fuzzer.stdout
        # Good traffic kept flowing meanwhile.
        assert report["counted_learner_version"] >= 1, fuzzer.stdout
        assert report["counted_learner_chunks_received"] >= 2, fuzzer.stdout
        assert report["counted_detector_served"] > 0, fuzzer.stdout
        assert fuzzer.returncode == 0, fuzzer.stdout + fuzzer.stderr
        # Nothing crashed, nothing restarted, and the garbage Control stopped nothing.
        table = read_processes(run_dir)
        assert all(p["restarts"] == 0 and pid_alive(p["pid"]) for p in table["processes"]), table
    finally:
        os.killpg(proc.pid, signal.SIGINT)
    out = finish(proc, 90)
    assert f"ignored {report['sent_stats']} malformed stats messages" in out, out[-2000:]
    table = read_processes(run_dir)
    assert not any(pid_alive(p["pid"]) for p in table["processes"] if p["pid"])

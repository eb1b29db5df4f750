"""Fault report: a run of several minutes with faults injected on a schedule.

It starts ``gcrl launch --no-live`` on a small CPU config with the hub on a known port,
watches every process's Stats, liveliness and EpisodeReports over Zenoh, and injects, in
turn: SIGKILL of an actor, of the detector, of the learner; SIGSTOP of an actor (the
launcher must notice the hang within ``zenoh.lease_s`` and kill and restart it; SIGCONT
follows in case it did not); and a burst of malformed messages on every key
(benchmarks/reliability/fuzz_stress.py). Each fault counts as survived when the role came back and
the run went on (named below). At the end it stops the run with Ctrl-C and prints:

* faults injected / survived;
* chunks accepted by the learner vs used in updates (dropped stale, and what was
  still waiting in a batch when a learner died or the run stopped), summed over every
  learner process of the run;
* episodes the actors finished (EpisodeReports) vs complete episodes in the MCAP
  archive (protocol.archive.reader), and episodes cut off by a kill;
* bad messages sent vs rejected (counted by name by their receivers).

    python -m benchmarks.reliability.faults --minutes 4 --json faults.json
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks.record import (
    ROOT,
    write_json,
)
from protocol.metric_names import Actor as A
from protocol.metric_names import Learner as L
from protocol.session import free_port
from protocol.stats_watch import StatsWatch
from testkit.launching import launch_command as kit_launch_command
from testkit.launching import process_table
from testkit.poll import eventually

SMALL = [
    "env.image_size=36", "env.max_steps=40", "env.n_objects=2", "env.control='ee_delta'",
    "actors.envs_per_actor=1", "actors.chunk_steps=32", "actors.mask_sync='latest'", "actors.count=2",
    "actors.mask_timeout_s=0.5", "learner.steps_per_update=128", "learner.minibatch_size=64",
    "learner.epochs=1", "learner.hidden=32", "learner.checkpoint_interval_s=5", "learner.stats_interval_s=1",
    "detector.backend='oracle'", "detector.stats_interval_s=1", "archive.rotate_episodes=20",
    "zenoh.lease_s=3.0", "run.total_steps=100000000",
]


def episode_key(summary: Any) -> tuple[int, int, int, int]:
    """An EpisodeSummary's identity in a run: a restarted actor plays new seeds."""
    return (summary.actor_id, summary.env_id, summary.episode, summary.seed)


class Observer(StatsWatch):
    """Stats of every process incarnation (``StatsWatch``: keyed by pid too), and EpisodeReports."""

    def __init__(self, session: Any, run_id: str) -> None:
        from protocol import keys

        super().__init__(session, run_id)
        self.episodes: Counter[int] = Counter()
        self.finished: set[tuple[int, int, int, int]] = set()  # episode_key of every EpisodeReport
        self.bad_episode_reports = 0
        # What the episodes were like, summed: a policy that changes what its episodes do
        # changes what an env step costs, so the soak shows these beside its throughput.
        self.episode_steps = 0
        self.episodes_succeeded = 0
        self.episodes_touched = 0
        self._episodes_sub = session.declare_subscriber(keys.episodes(run_id, "*"), self._on_episode)

    def _on_episode(self, sample: Any) -> None:
        from protocol.messages import EpisodeReport

        try:
            report = EpisodeReport.decode(sample.payload.to_bytes())
        except ValueError:
            with self.lock:
                self.bad_episode_reports += 1
            return
        with self.lock:
            self.episodes[report.summary.actor_id] += 1
            self.finished.add(episode_key(report.summary))
            self.episode_steps += report.summary.length
            self.episodes_succeeded += bool(report.summary.success)
            self.episodes_touched += bool(report.summary.touched)

    def close(self) -> None:
        super().close()
        self._episodes_sub.undeclare()


def restarted(run_dir: Path, name: str, before: int) -> Callable[[], bool]:
    return lambda: process_table(run_dir)[name]["restarts"] > before


# Progress that proves a role is back: beyond what an actor may send unacknowledged
# (actors.max_chunks_in_flight, 4 by default), so flow control works again too.
ENOUGH = 10


def kill_and_recover(run_dir: Path, obs: Observer, name: str, role: str, progress_key: str,
                     sig: int = signal.SIGKILL, recover_s: float = 120.0) -> dict[str, Any]:
    """Send ``sig`` to ``name``; survived when the launcher restarted it and its new
    incarnation reports progress (``progress_key`` at least ENOUGH)."""
    table = process_table(run_dir)[name]
    pid, restarts = table["pid"], table["restarts"]
    injected = time.monotonic()
    os.kill(pid, sig)
    noticed = eventually(restarted(run_dir, name, restarts), 60.0)
    noticed_s = time.monotonic() - injected
    if sig == signal.SIGSTOP:
        try:
            os.kill(pid, signal.SIGCONT)  # in case the launcher never noticed: let it go on
        except ProcessLookupError:
            pass
    new_pid = process_table(run_dir)[name]["pid"]
    recovered = noticed and eventually(lambda: obs.figure(role, name, progress_key, pid=new_pid) >= ENOUGH,
                                          recover_s)
    return {"noticed_s": round(noticed_s, 1), "survived": bool(recovered), "new_pid": new_pid}


def learner_flow(obs: Observer) -> dict[str, float]:
    """Chunk counts summed over every learner process of the run (and the actors' losses).

    A chunk a killed learner had taken in but not trained on is resent by its actor and
    taken in again by the next learner, flagged ``resent``: counted once as accepted.
    What the actors gave up untrained (``chunks_written_off``) is what was lost.
    """
    s = {k: obs.summed("learner", "learner", k) for k in
         (L.CHUNKS_RECEIVED, L.CHUNKS_RESENT, L.CHUNKS_DUPLICATE, L.CHUNKS_USED, L.CHUNKS_DROPPED,
          L.CHUNKS_REJECTED)}
    s["version"] = obs.largest("learner", "learner", L.VERSION)  # a resumed learner goes on counting
    s["chunks_accepted"] = s[L.CHUNKS_RECEIVED] - s[L.CHUNKS_RESENT]
    s["chunks_waiting_at_stop"] = s["chunks_accepted"] - s[L.CHUNKS_USED] - s[L.CHUNKS_DROPPED]
    s["chunks_lost"] = sum(obs.summed("actor", f"actor{a}", A.CHUNKS_WRITTEN_OFF) for a in (0, 1))
    return s


@dataclass
class Launched:
    """A ``gcrl launch --no-live`` under test: where it runs, and how it is watched."""

    run_id: str
    run_dir: Path
    workdir: Path
    launcher: subprocess.Popen
    session: Any
    obs: Observer


def launch_command(config: str, run_id: str, run_dir: Path, port: int, budget_s: float,
                   extra: Sequence[str] = ()) -> list[str]:
    """SMALL, then ``extra`` (later settings win), then this run's own id, directory, port and budget."""
    return kit_launch_command(config, [*SMALL, *extra, f"run.id='{run_id}'", f"run.dir='{run_dir}'",
                                       f"zenoh.hub_port={port}", f"run.time_budget_s={budget_s:.0f}"])


@contextmanager
def watched_launch(config: str, workdir: Path, run_id: str, minutes: float,
                   extra: Sequence[str] = ()) -> Iterator[Launched]:
    """Start the run and watch it; yields once it has trained (version 1). On the way out
    it stops the run with Ctrl-C; the Observer keeps what it heard, final Stats included."""
    from protocol.config import ZenohConfig
    from protocol.session import open_session

    run_dir, port = workdir / run_id, free_port()
    args = launch_command(config, run_id, run_dir, port, minutes * 60.0 + 600, extra)
    env = dict(os.environ, MUJOCO_GL="egl", PYTHONUNBUFFERED="1")
    launcher_log = open(workdir / "launcher.out", "w")
    launcher = subprocess.Popen(args, cwd=ROOT, env=env, stdout=launcher_log, stderr=subprocess.STDOUT,
                                start_new_session=True)
    time.sleep(2.0)
    session = open_session(ZenohConfig(), listen=[], connect=[f"tcp/127.0.0.1:{port}"])
    run = Launched(run_id, run_dir, workdir, launcher, session, Observer(session, run_id))
    try:
        trained = eventually(lambda: run.obs.figure("learner", "learner", "version") >= 1
                             or launcher.poll() is not None, 240)
        if not trained or launcher.poll() is not None:
            # A launcher that refused to start (a run already in --dir, a bad setting) says why on its output.
            launcher_log.flush()
            said = (workdir / "launcher.out").read_text(errors="replace")[-2000:]
            state = f"exited with {launcher.returncode}" if launcher.poll() is not None else "not training after 240 s"
            raise RuntimeError(f"the run did not start training (launcher {state}); its output ends:\n{said}\n"
                               f"process logs: {run_dir}/logs")
        yield run
    finally:
        with suppress(ProcessLookupError):  # a launcher that refused to start is gone already
            os.killpg(launcher.pid, signal.SIGINT)
        try:
            launcher.wait(120)
        except subprocess.TimeoutExpired:
            os.killpg(launcher.pid, signal.SIGKILL)
            launcher.wait()
        launcher_log.close()
        time.sleep(1.0)
        run.obs.close()
        session.close()


# The faults, each judged as docs/faults.md says; each returns at least {"survived": bool}.
def kill_actor(run: Launched, name: str = "actor0") -> dict[str, Any]:
    return kill_and_recover(run.run_dir, run.obs, name, "actor", "chunks_sent")


def kill_detector(run: Launched) -> dict[str, Any]:
    return kill_and_recover(run.run_dir, run.obs, "detector", "detector", "total_served")


def kill_learner(run: Launched) -> dict[str, Any]:
    obs = run.obs
    version_before = obs.figure("learner", "learner", "version")
    fault = kill_and_recover(run.run_dir, obs, "learner", "learner", "update")
    new_pid = fault["new_pid"]
    # The new learner resumed from its checkpoint and both actors' chunks flow to it
    # again, past the flow-control window (their acks from it count).
    fault["survived"] &= eventually(
        lambda: all(obs.figure("learner", "learner", f"chunks_received/actor{a}", pid=new_pid) >= ENOUGH
                    for a in (0, 1)), 90)
    fault["version_before"] = version_before
    return fault


def stop_actor(run: Launched, name: str = "actor1") -> dict[str, Any]:
    return kill_and_recover(run.run_dir, run.obs, name, "actor", "chunks_sent", sig=signal.SIGSTOP)


def bad_burst(run: Launched, seed: int = 7, seconds: float = 10.0) -> dict[str, Any]:
    """fuzz_stress's burst; what it sent and counted rides along under "fuzz"."""
    from benchmarks.reliability.fuzz_stress import fuzz

    bad = fuzz(run.session, run.run_id, seconds, seed=seed)
    survived = bad["all_malformed_counted"] and bad["learner_kept_updating"] and bad["detector_kept_serving"]
    return {"survived": bool(survived), "fuzz": bad}


def final_flow(obs: Observer, end_flow: dict[str, float]) -> dict[str, float]:
    """learner_flow after the stop, with the stopped learner's final Stats (or, should they
    not have come, the flow read just before the stop)."""
    flow = learner_flow(obs)
    return end_flow if flow[L.CHUNKS_RECEIVED] < end_flow[L.CHUNKS_RECEIVED] else flow


def chunk_counts(flow: dict[str, float]) -> dict[str, float]:
    """The report's lines of learner_flow."""
    return {
        "learner_last_version": flow["version"],
        "chunks_accepted": flow["chunks_accepted"], "chunks_used": flow[L.CHUNKS_USED],
        "chunks_dropped_stale": flow[L.CHUNKS_DROPPED], "chunks_rejected": flow[L.CHUNKS_REJECTED],
        "chunks_resent_to_restarted_learner": flow[L.CHUNKS_RESENT],
        "chunks_duplicate": flow[L.CHUNKS_DUPLICATE],
        "chunks_waiting_at_stop": flow["chunks_waiting_at_stop"],
        "chunks_lost": flow["chunks_lost"],
    }


def episode_counts(run_dir: Path, obs: Observer) -> dict[str, int]:
    """Episodes the actors announced vs complete in the archive (read once the run stopped)."""
    from protocol.archive.reader import read_infos

    complete = read_infos(run_dir)
    everything = read_infos(run_dir, include_incomplete=True)
    by_actor_archived = Counter(info.actor_id for info in complete)
    return {
        "episodes_finished": sum(obs.episodes.values()),
        "episodes_archived": len(complete),
        "episodes_cut_off_in_archive": len(everything) - len(complete),
        **{f"episodes_finished_actor{a}": obs.episodes[a] for a in sorted(obs.episodes)},
        **{f"episodes_archived_actor{a}": by_actor_archived[a] for a in sorted(obs.episodes)},
    }


def bad_message_counts(bad: dict[str, Any], launcher_out: str, obs: Observer) -> dict[str, int]:
    """What the bursts sent vs what their receivers counted (``bad``: fuzz's report)."""
    # A malformed control message is counted by every role that hears it: count receptions.
    receivers = [k[9:] for k in bad if k.startswith("expected_")]
    expected = sum(bad[f"expected_{k}"] for k in receivers)
    rejected = sum(min(bad[f"counted_{k}"], bad[f"expected_{k}"]) for k in receivers)
    stats_line = re.search(r"the launcher ignored (\d+) malformed stats messages", launcher_out)
    return {
        "bad_messages_sent": bad.get("sent_total", 0),
        "bad_receptions_to_count": expected,
        "bad_receptions_counted": rejected,
        "bad_mask_requests_sent": bad.get("sent_mask_malformed", 0),
        "bad_mask_requests_refused_bad_request": bad.get("reply_mask_malformed_to_bad_request", 0),
        "bad_stats_sent": bad.get("sent_stats", 0),
        "bad_stats_counted_by_launcher": int(stats_line.group(1)) if stats_line else 0,
        "bad_episode_reports_sent": bad.get("sent_episodes", 0),
        "bad_episode_reports_counted_here": obs.bad_episode_reports,
    }


# The fault report's schedule: (name, what is printed, the fault, fraction of the run).
SCHEDULE: list[tuple[str, str, Callable[[Launched], dict[str, Any]], float]] = [
    ("kill_actor", "SIGKILL actor0", kill_actor, 0.10),
    ("kill_detector", "SIGKILL detector", kill_detector, 0.27),
    ("kill_learner", "SIGKILL learner", kill_learner, 0.44),
    ("stop_actor", "SIGSTOP actor1", stop_actor, 0.62),
    ("bad_burst", "burst of bad messages (10 s)", bad_burst, 0.80),
]


def run_report(minutes: float, config: str, workdir: Path) -> dict[str, Any]:
    duration = minutes * 60.0
    faults: dict[str, dict[str, Any]] = {}
    with watched_launch(config, workdir, "faults", minutes) as run:
        start = time.monotonic()
        for name, label, inject, fraction in SCHEDULE:
            time.sleep(max(0.0, start + fraction * duration - time.monotonic()))
            print(f"[{time.monotonic() - start:4.0f} s] {label}", flush=True)
            faults[name] = inject(run)
        time.sleep(max(0.0, start + duration - time.monotonic()))
        end_flow = learner_flow(run.obs)
    flow = final_flow(run.obs, end_flow)
    table = process_table(run.run_dir)
    report: dict[str, Any] = {
        "minutes": minutes,
        "faults_injected": len(faults),
        "faults_survived": sum(bool(f["survived"]) for f in faults.values()),
        **{f"{name}_survived": bool(f["survived"]) for name, f in faults.items()},
        **{f"{name}_noticed_s": f["noticed_s"] for name, f in faults.items() if "noticed_s" in f},
        "restarts_total": sum(p["restarts"] for p in table.values()),
        **chunk_counts(flow),
        **episode_counts(run.run_dir, run.obs),
        **bad_message_counts(faults["bad_burst"]["fuzz"], (workdir / "launcher.out").read_text(), run.obs),
        "launcher_exit_code": run.launcher.returncode,
    }
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=4.0, help="length of the faulted run (default 4)")
    parser.add_argument("--config", default=str(ROOT / "deploy/configs/smoke.toml"))
    parser.add_argument("--dir", help="keep the run here (default: a temporary directory)")
    parser.add_argument("--json", metavar="PATH", help="write the report as one flat JSON object")
    args = parser.parse_args(argv)
    if args.dir:
        workdir = Path(args.dir)
        workdir.mkdir(parents=True, exist_ok=True)
        report = run_report(args.minutes, args.config, workdir)
    else:
        with tempfile.TemporaryDirectory(prefix="gcrl-faults-") as tmp:
            report = run_report(args.minutes, args.config, Path(tmp))
    width = max(len(k) for k in report)
    print("\nfault report")
    for key, value in report.items():
        print(f"  {key:<{width}}  {value}")
    if args.json:
        write_json(args.json, "faults", report)
    return 0 if report["faults_survived"] == report["faults_injected"] else 1


if __name__ == "__main__":
    sys.exit(main())

"""Soak: the fault report's run for as long as you like, watching for slow leaks and decay.

It starts ``gcrl launch --no-live`` on the embedded default (deploy/configs/smoke.toml)
shrunk as benchmarks/reliability/faults.py shrinks it (faults.SMALL, with ``actors.restart_limit``
raised: every fault costs a restart), and injects a fault every ``--fault-every-s``
seconds, cycling through faults.py's faults: SIGKILL actor0, SIGKILL the detector,
SIGKILL the learner, SIGSTOP actor0, a 10 s burst of malformed messages (``--faults``
picks and orders them, to find which fault a growth follows). A fault waits for the
previous one's recovery. Each is judged survived as docs/faults.md says. actor1 is never
faulted itself, so one actor lives the whole soak through everybody else's deaths (as
does the launcher): their growth is the soak's length, while a faulted role's is one
life (a cycle at most).

Every ``--report-every-s`` seconds and at the end it prints one block: per role (the
launcher and each process in the run's processes.json) resident memory (VmRSS) and open
file descriptors of the current process, each one's growth since its own warm-up
(``--warmup-s`` of its life; a restarted role is a new process, and its restart is not
growth) and the largest growth of any process of that role; the window's throughput
(env steps/s from the actors' Stats, samples trained/s and updates/s from the learners');
what the machine did in the window, to tell a run that slowed itself from a machine other
jobs loaded: the 1-minute load average at the window's start and end, the CPU seconds the
run's own processes used (the launcher and its roles: each live one's utime+stime, plus the
children's times of the ones reaped, so a role killed and restarted within the window
counts to its last tick), the machine's busy CPU seconds (/proc/stat), the share of those
that other processes used (busy less the run's and this script's), and env steps per CPU
second of the run's own processes; what the window's episodes were like (their mean length,
the shares that succeeded and touched an object: what an env step costs follows them); chunks
accepted vs used and lost; episodes finished vs archived; faults injected and survived. Then a
summary judges the soak's goals, each pass or FAIL (or not judged, saying why): RSS growth
after warm-up under 50 MB and descriptors flat (at most 10 more) per role, every window's env
steps per own CPU-second, taken at the machine's median speed (a fixed piece of work the
soak times every 10 s: ``machine_probe_ms``), within 20% of the windows' median (every window at least half a
report interval long is judged, faults and their recoveries included: every window has its
share of them, and each window lists its own; a run that slowed itself does less with each
CPU-second, while one that other jobs crowded out gets fewer of them), every fault survived,
no accepted chunk lost (by the chunk ledger, deploy/ledger.py), no finished episode lost.
Beside it, not in the verdict, the same on env steps/s by the wall clock; and a note for each
window unsteady by either, saying whether other processes used more than 25% of the
machine's busy CPU in it.

The policy is frozen by default (``--policy frozen``: learning rate 1e-12, every update's work
still done), so that an env step costs the same all run; ``--policy learning`` soaks a run as
a user's learns, whose throughput follows what its policy does.

    python -m benchmarks.reliability.soak --minutes N [--config deploy/configs/smoke.toml] [--fault-every-s 90]
        [--report-every-s 300] [--warmup-s 120] [--faults kill_actor,...] [--dir DIR]
        [--policy frozen|learning] [--json out.json] [--out-md report.md]
    python -m benchmarks.reliability.soak --rebuild soak.json --out-md README.md
    python -m benchmarks.reliability.soak --minutes 60 --json results/soak/soak.json --out-md results/soak/README.md

The judgement and the reports are soak_report.py's: pure functions of the recorded figures.

``--json`` writes every sample, window and fault with the summary (benchmarks/record.py's
layout); ``--out-md`` a markdown report of tables. Exit status 0 when every goal passed.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from benchmarks.record import provenance, write_json
from benchmarks.reliability.faults import (
    ROOT,
    SMALL,
    Launched,
    bad_burst,
    bad_message_counts,
    chunk_counts,
    episode_counts,
    episode_key,
    final_flow,
    kill_actor,
    kill_detector,
    kill_learner,
    learner_flow,
    stop_actor,
    watched_launch,
)
from benchmarks.reliability.soak_report import (
    block,
    combine_bursts,
    cpu_steadiness,
    episodes_lost,
    growth_by_role,
    judge,
    ledger_counts,
    markdown,
    overall,
    role_cpu_per_step,
    steadiness,
    summary_text,
    unsteady_notes,
    windows,
)
from deploy.ledger import reconcile
from protocol.metric_names import Actor as A
from protocol.metric_names import Learner as L
from testkit.launching import process_table, read_processes

SAMPLE_EVERY_S = 10.0  # memory, descriptors, CPU; fine enough to catch each process soon after warm-up
LAST_FAULT_BEFORE_END_S = 30.0  # no fault so late that its recovery would be the run's end
SOAK_SETTINGS = ["actors.restart_limit=999"]  # the default (3) would give up on a role within a cycle
# --policy frozen: Adam moves a weight about 1e-12 an update, below float32's resolution at the
# weights' size, so the actors act by the policy they started with all hour while the learner does
# every update's work. A policy that learns changes what an env step costs (contacts, episode
# lengths), and the soak judges the system's throughput, not the policy's.
FROZEN_POLICY = ["learner.learning_rate=1e-12", "learner.lr_schedule='constant'"]

# The cycle: (name, what is printed, the fault given the run and the fault's number).
CYCLE: list[tuple[str, str, Callable[[Launched, int], dict[str, Any]]]] = [
    ("kill_actor", "SIGKILL actor0", lambda run, n: kill_actor(run, "actor0")),
    ("kill_detector", "SIGKILL detector", lambda run, n: kill_detector(run)),
    ("kill_learner", "SIGKILL learner", lambda run, n: kill_learner(run)),
    ("stop_actor", "SIGSTOP actor0", lambda run, n: stop_actor(run, "actor0")),
    ("bad_burst", "burst of bad messages (10 s)", lambda run, n: bad_burst(run, seed=7 + n)),
]


# --- reading the processes --------------------------------------------------------------------
def read_proc(pid: int) -> dict[str, float] | None:
    """RSS (MB), open descriptors, age (s), CPU seconds used (utime+stime) and those of its
    children it has reaped (cutime+cstime) of a live process; None once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        fds = len(os.listdir(f"/proc/{pid}/fd"))
        stat = Path(f"/proc/{pid}/stat").read_text()
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, ValueError):
        return None
    rss_kb = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:")), None)
    if rss_kb is None:
        return None  # a zombie: no memory left to measure
    # Fields 14-17 of stat (utime, stime, cutime, cstime) and 22 (the start time), in clock
    # ticks; the name (field 2) may hold spaces, so count from its closing parenthesis.
    fields, tick = stat.rsplit(")", 1)[1].split(), os.sysconf("SC_CLK_TCK")
    age_s = uptime_s - int(fields[19]) / tick
    return {"rss_mb": round(rss_kb / 1024, 2), "fds": fds, "age_s": round(age_s, 1),
            "cpu_s": (int(fields[11]) + int(fields[12])) / tick,
            "children_cpu_s": (int(fields[13]) + int(fields[14])) / tick}


def read_machine() -> dict[str, float]:
    """The machine's 1-minute load average and CPU seconds so far (/proc/stat), and this
    script's own (it watches the run and injects the faults: not another job)."""
    own = os.times()
    return {"load1": round(os.getloadavg()[0], 2), **cpu_seconds(Path("/proc/stat").read_text()),
            "harness_cpu_s": round(own.user + own.system + own.children_user + own.children_system, 2)}


PROBE_ELEMENTS = 1 << 20  # 8 MB of float64: past the L2 cache, as the roles' images and batches are
PROBE_REPEATS = 3  # the median of three: one landing on a context switch does not move it


def machine_probe_ms() -> float:
    """CPU milliseconds this thread spends on one fixed piece of work (Python bytecode, numpy
    arithmetic over 8 MB and a copy back), the median of PROBE_REPEATS. The same work takes
    more CPU time on a slower machine (a busy SMT sibling, a lower clock, the host's other
    guests), which neither the load average nor the steal counter shows. About 40 ms a try."""
    import numpy as np

    a = np.arange(PROBE_ELEMENTS, dtype=np.float64)
    tries = []
    for _ in range(PROBE_REPEATS):
        start, total = time.thread_time(), 0
        for i in range(200_000):
            total += i * i % 7
        for _ in range(4):
            a[:] = np.sqrt(a * 1.0001 + 1.0)
        tries.append((time.thread_time() - start) * 1000)
    return round(statistics.median(tries), 3)


def cpu_seconds(proc_stat: str) -> dict[str, float]:
    """/proc/stat's "cpu" line (all CPUs, clock ticks) as seconds: busy (user, nice, system,
    irq, softirq; guest time is inside user), all (idle and iowait too) and stolen by the host."""
    ticks = [int(x) for x in next(line for line in proc_stat.splitlines() if line.startswith("cpu ")).split()[1:9]]
    user, nice, system, idle, iowait, irq, softirq, steal = ticks + [0] * (8 - len(ticks))
    tick = os.sysconf("SC_CLK_TCK")
    return {"machine_busy_cpu_s": (user + nice + system + irq + softirq) / tick,
            "machine_all_cpu_s": sum(ticks) / tick, "machine_steal_cpu_s": steal / tick}


def run_cpu_s(rows: list[dict[str, Any]]) -> float | None:
    """CPU seconds the run's processes have used, from one tick's samples: each live one's own
    and those of its reaped children (a role killed and restarted is the launcher's reaped
    child: its time moves from its own row into the launcher's, all of it, its last moments
    since the previous tick too). None without the launcher's row (a tick that could not read
    processes.json, or a run whose launcher is gone): the sum would drop."""
    if not any(r["name"] == "launcher" for r in rows):
        return None
    return round(sum(r["cpu_s"] + r["children_cpu_s"] for r in rows), 2)


def sample_processes(run: Launched, t_s: float) -> list[dict[str, Any]]:
    """One sample of every process the launcher runs, and of the launcher."""
    try:
        table = read_processes(run.run_dir, timeout_s=0)
    except AssertionError:
        return []  # not written yet (the launcher replaces it whole, so only at the very start)
    pids = {"launcher": table["launcher_pid"], **{p["name"]: p["pid"] for p in table["processes"]}}
    samples = []
    for name, pid in pids.items():
        measured = read_proc(pid) if pid else None
        if measured is not None:
            samples.append({"t_s": round(t_s, 1), "name": name, "pid": pid, **measured})
    return samples


class ArchivedEpisodes:
    """The complete episodes in the run's archive so far, by episode_key; a file is read again
    only when it changed (an hour's archive is hundreds of files; only the open ones change)."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = run_dir
        self.files: dict[Path, tuple[tuple[int, int], frozenset[tuple[int, int, int, int]]]] = {}

    def keys(self) -> set[tuple[int, int, int, int]]:
        from protocol.archive.reader import ArchiveError, archive_files, read_infos

        try:
            files = archive_files(self.run_dir)
        except ArchiveError:
            return set()  # no file yet
        for file in files:
            try:
                st = file.stat()
            except OSError:
                continue
            stamp, cached = (st.st_size, st.st_mtime_ns), self.files.get(file)
            if cached is None or cached[0] != stamp:
                try:
                    self.files[file] = (stamp, frozenset(episode_key(i.summary) for i in read_infos(file)))
                except (ArchiveError, OSError):
                    pass  # caught in the middle of a write: the next call reads it again
        return set().union(*(episodes for _, episodes in self.files.values()))


def counters(run: Launched, archive: ArchivedEpisodes) -> dict[str, float]:
    """The run's totals so far: what the windows' throughput and the blocks' counts come from."""
    obs, flow = run.obs, learner_flow(run.obs)
    with obs.lock:  # the Zenoh callback adds to it
        finished = float(sum(obs.episodes.values()))
        episode_figures = {"episode_steps": float(obs.episode_steps), "episodes_succeeded": float(obs.episodes_succeeded),
                           "episodes_touched": float(obs.episodes_touched)}
    return {
        "env_steps": sum(obs.summed("actor", f"actor{a}", A.STEPS) for a in (0, 1)),  # actors count from 0
        "samples_trained": obs.progress("learner", "learner", L.ENV_STEPS),  # a learner resumes its count
        "updates": obs.progress("learner", "learner", L.UPDATE),
        "chunks_accepted": flow["chunks_accepted"], "chunks_used": flow[L.CHUNKS_USED],
        "chunks_lost": flow["chunks_lost"],
        "episodes_finished": finished, "episodes_archived": float(len(archive.keys())), **episode_figures,
    }


# --- the run -----------------------------------------------------------------------------------
class SoakState:
    """What the fault schedule (the main thread) and the sampler (a thread of its own) share."""

    def __init__(self, run: Launched, warmup_s: float, cycle: list[str]) -> None:
        self.run, self.warmup_s = run, warmup_s
        self.cycle = [entry for name in cycle for entry in CYCLE if entry[0] == name]
        self.start = time.monotonic()
        self.lock = threading.Lock()
        self.samples: list[dict[str, Any]] = []  # memory, descriptors and CPU, every SAMPLE_EVERY_S
        self.ticks: list[dict[str, Any]] = []  # the machine and the run's CPU sum at each sampling
        self.snapshots: list[dict[str, Any]] = []  # the totals at each report
        self.faults: list[dict[str, Any]] = []
        self.archive = ArchivedEpisodes(run.run_dir)

    def now_s(self) -> float:
        return time.monotonic() - self.start

    def sample(self) -> None:
        t_s = self.now_s()
        rows = sample_processes(self.run, t_s)
        tick = {"t_s": round(t_s, 1), **read_machine(), "run_cpu_s": run_cpu_s(rows), "probe_ms": machine_probe_ms()}
        with self.lock:
            self.samples += rows
            self.ticks.append(tick)

    def report(self) -> None:
        """Take the totals and print the block of the window since the last report. A report
        follows a sampling at once: its machine and CPU figures are the window's end."""
        snap = {"t_s": round(self.now_s(), 1), **counters(self.run, self.archive)}
        with self.lock:
            snap.update({k: v for k, v in (self.ticks[-1] if self.ticks else {}).items() if k != "t_s"})
            self.snapshots.append(snap)
            latest = windows(self.snapshots[-2:], self.faults, self.ticks)
            for w in latest:
                w["n"] = len(self.snapshots) - 1  # the window's number in the summary
            text = block(snap["t_s"], growth_by_role(self.samples, self.warmup_s), latest[-1] if latest else None,
                         snap, self.faults)
        print(text, flush=True)

    def sample_until(self, stop: threading.Event, report_every_s: float) -> None:
        next_report = self.start + report_every_s
        while not stop.wait(SAMPLE_EVERY_S):
            try:
                self.sample()
                if time.monotonic() >= next_report:
                    next_report += report_every_s
                    self.report()
            except Exception as exc:  # a sampler that died would leave an hour without figures
                print(f"[{self.now_s():5.0f} s] sampling failed, going on: {exc!r}", flush=True)

    def inject(self, n: int) -> None:
        """Fault number ``n`` of the cycle, recorded; one that raised counts as not survived."""
        name, label, fault = self.cycle[n % len(self.cycle)]
        record: dict[str, Any] = {"n": n + 1, "name": name, "t_s": round(self.now_s(), 1), "survived": None}
        with self.lock:
            self.faults.append(record)
        print(f"[{record['t_s']:5.0f} s] fault {n + 1}: {label}", flush=True)
        try:
            result = fault(self.run, n)
        except Exception as exc:  # an hour's soak goes on; the fault is not survived, and says why
            result = {"survived": False, "error": repr(exc)}
        with self.lock:
            record.update(result, survived=bool(result["survived"]), judged_t_s=round(self.now_s(), 1))
        print(f"[{self.now_s():5.0f} s] fault {n + 1}: {'survived' if record['survived'] else 'NOT SURVIVED'}"
              + (f" ({result['error']})" if "error" in result else ""), flush=True)


def run_schedule(state: SoakState, every_s: float, end_s: float) -> None:
    """A fault due every ``every_s`` until ``end_s``; a fault waits for the previous one's
    recovery, and none starts within LAST_FAULT_BEFORE_END_S of the end."""
    n = 0
    while (due := max((n + 1) * every_s, state.now_s())) <= end_s - LAST_FAULT_BEFORE_END_S:
        time.sleep(max(0.0, due - state.now_s()))
        state.inject(n)
        n += 1
    time.sleep(max(0.0, end_s - state.now_s()))


def results(state: SoakState, end_flow: dict[str, float], settings: dict[str, Any]) -> dict[str, Any]:
    """Everything the summary, --json and --out-md show, read once the run has stopped."""
    run, warmup_s = state.run, settings["warmup_s"]
    flow = final_flow(run.obs, end_flow)
    episodes = episode_counts(run.run_dir, run.obs)
    with run.obs.lock:
        finished = set(run.obs.finished)
    bursts = combine_bursts([f["fuzz"] for f in state.faults if "fuzz" in f])
    wins = windows(state.snapshots, state.faults, state.ticks)
    role_cpu_per_step(state.samples, wins)
    steady = steadiness(wins, settings["report_every_s"] / 2)
    cpu_steady = cpu_steadiness(wins, settings["report_every_s"] / 2)
    summary: dict[str, Any] = {
        "minutes_planned": settings["minutes"], "minutes_run": round(state.snapshots[-1]["t_s"] / 60, 2),
        "warmup_s": warmup_s, "faults_injected": len(state.faults),
        "faults_survived": sum(bool(f["survived"]) for f in state.faults),
        **{f"{name}_survived": f"{sum(bool(f['survived']) for f in state.faults if f['name'] == name)} of "
                               f"{sum(f['name'] == name for f in state.faults)}" for name, _, _ in state.cycle},
        "restarts_total": sum(p["restarts"] for p in process_table(run.run_dir).values()),
        **chunk_counts(flow), **episodes, **episodes_lost(finished, state.archive.keys()),
        **bad_message_counts(bursts, (run.workdir / "launcher.out").read_text(), run.obs),
        "launcher_exit_code": run.launcher.returncode,
    }
    ledger = reconcile(run.run_dir)
    summary.update(ledger_counts(ledger))
    roles = growth_by_role(state.samples, warmup_s)
    goals = judge(roles, steady, summary, warmup_s, cpu_steady)
    summary["verdict"] = overall(goals)
    return {"settings": settings, "summary": summary, "goals": goals, "notes": unsteady_notes(wins), "ledger": ledger,
            "roles": roles, "steadiness": steady, "cpu_steadiness": cpu_steady, "windows": wins,
            "faults": state.faults, "samples": state.samples, "ticks": state.ticks}


def soak(settings: dict[str, Any], workdir: Path) -> dict[str, Any]:
    stop = threading.Event()
    extra = [*SOAK_SETTINGS, *(FROZEN_POLICY if settings["policy"] == "frozen" else [])]
    with watched_launch(settings["config"], workdir, "soak", settings["minutes"], extra) as run:
        state = SoakState(run, settings["warmup_s"], settings["faults"])
        state.sample()
        state.report()  # the first window starts here, at the first update
        sampler = threading.Thread(target=state.sample_until, args=(stop, settings["report_every_s"]), daemon=True)
        sampler.start()
        try:
            run_schedule(state, settings["fault_every_s"], settings["minutes"] * 60.0)
        finally:
            stop.set()
            sampler.join()
        state.sample()
        state.report()
        end_flow = learner_flow(run.obs)
    return results(state, end_flow, settings)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, help="length of the soak, from the first update (required to run)")
    parser.add_argument("--config", default=str(ROOT / "deploy/configs/smoke.toml"))
    parser.add_argument("--fault-every-s", type=float, default=90.0, help="a fault every this many seconds (90)")
    parser.add_argument("--report-every-s", type=float, default=300.0, help="a block every this many seconds (300)")
    parser.add_argument("--warmup-s", type=float, default=120.0,
                        help="a process's growth counts from this age on (120)")
    parser.add_argument("--faults", default=",".join(name for name, _, _ in CYCLE),
                        help="the cycle, names separated by commas (default: %(default)s)")
    parser.add_argument("--dir", help="keep the run here (default: a temporary directory)")
    parser.add_argument("--json", metavar="PATH", help="every sample, window and fault, and the summary")
    parser.add_argument("--out-md", metavar="PATH", help="the report as markdown tables")
    parser.add_argument("--policy", choices=("frozen", "learning"), default="frozen",
                        help="frozen (the default): the learner does every update at learning rate 1e-12, so "
                             "an env step costs the same all run; learning: as a user's run")
    parser.add_argument("--rebuild", metavar="JSON", help="a JSON this wrote: write --out-md from it, run nothing")
    args = parser.parse_args(argv)
    if args.rebuild:
        if not args.out_md:
            parser.error("--rebuild writes the report again: give --out-md PATH")
        record = json.loads(Path(args.rebuild).read_text())
        Path(args.out_md).write_text(markdown(record["figures"], record["provenance"]) + "\n")
        print(f"wrote {args.out_md}")
        return 0
    if args.minutes is None:
        parser.error("--minutes N: how long to soak (or --rebuild JSON --out-md PATH to write a report again)")
    cycle = args.faults.split(",")
    if not cycle or any(name not in [c[0] for c in CYCLE] for name in cycle):
        parser.error(f"--faults takes names among {', '.join(c[0] for c in CYCLE)}")
    settings = {"minutes": args.minutes, "config": args.config, "fault_every_s": args.fault_every_s,
                "report_every_s": args.report_every_s, "warmup_s": args.warmup_s,
                "faults": cycle, "policy": args.policy,
                "launch_settings": [*SMALL, *SOAK_SETTINGS, *(FROZEN_POLICY if args.policy == "frozen" else [])]}
    if args.dir:
        workdir = Path(args.dir)
        workdir.mkdir(parents=True, exist_ok=True)
        result = soak(settings, workdir)
    else:
        with tempfile.TemporaryDirectory(prefix="gcrl-soak-") as tmp:
            result = soak(settings, Path(tmp))
    print(summary_text(result))
    shown_result, prov = result, provenance()
    if args.json:
        write_json(args.json, "soak", result)
        record = json.loads(Path(args.json).read_text())  # the report is what --rebuild makes of the JSON
        shown_result, prov = record["figures"], record["provenance"]
    if args.out_md:
        Path(args.out_md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out_md).write_text(markdown(shown_result, prov) + "\n")
        print(f"wrote {args.out_md}")
    return 0 if result["summary"]["verdict"] == "PASS" else 1


if __name__ == "__main__":
    sys.exit(main())

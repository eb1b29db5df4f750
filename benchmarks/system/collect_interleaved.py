"""Collect-only against bare loops, the two taking turns in short slices of one run.

``system_throughput`` measures the system and the bare loops one after the other, 20 s each;
on a shared VM the machine's own speed moves 30% between such windows, more than the gap
being measured. Here both run at once and are frozen in turns: the launched system's whole
process group (launcher, Zenoh hub, learner, actors) and ``n`` bare loops in the actors'
shape (``system_throughput.BareLoop``) get SIGSTOP and SIGCONT so that only one of them runs
at a time, ``--slice-s`` each, for ``--slices`` turns each, the order swapped every turn.
A slow spell of the machine then hits both alike.

Figures, per actor count:
- **CPU ratio** (the figure the 0.9 goal is judged on): a bare loop's CPU per env step over the
  whole system's (the actors' own, from their stats, where steps and CPU come from the same
  message; the learner's and launcher's from /proc). Where the cores are the limit (idle ~0,
  printed), it is the steps/s ratio.
- **Wall ratio**: the system's env steps per second of its slices over the bare loops'. The
  actors' steps come from their stats (every ``actors.stats_interval_s``, 0.5 s here), so
  each end of the run counts up to that much of a slice more or less.
- The bare loops' rate in each of their slices (exact: shared counters), which shows how much
  the machine's speed moved in the run.

Slices stay well under ``zenoh.lease_s`` (10 s), so no peer is declared gone while frozen.

    .venv/bin/python -m benchmarks.system.collect_interleaved --config deploy/configs/cpu_learn.toml \\
        --counts 2,4 [--slices 12 --slice-s 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import signal
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

from benchmarks.record import write_json
from benchmarks.system.system_throughput import (
    CPU_PARTS,
    BareLoop,
    actor_totals,
    by_role,
    file_overrides,
    launched_system,
    machine_ticks,
    role_cpu_seconds,
    system_overrides,
)

# The shared counters of a bare loop: env steps, process CPU s, main-thread CPU s in the env and in the policy.
STEPS, CPU_S, ENV_S, POLICY_S = range(4)


def _counting_bare_loop(seed: int, extra: list[str], counters: Any, ready: Any) -> None:
    """A ``BareLoop`` that runs until killed, its counters in shared memory after every step."""
    loop = BareLoop(seed, extra)
    for _ in range(5):  # the first steps (GL contexts, caches) are no one's
        loop.step()
    loop.policy_s = loop.env_s = 0.0
    steps, cpu_start = 0, time.process_time()
    ready.set()
    while True:
        steps += loop.step()
        counters[STEPS], counters[CPU_S] = steps, time.process_time() - cpu_start
        counters[ENV_S], counters[POLICY_S] = loop.env_s, loop.policy_s


class BareLoops:
    """``n`` counting bare loops, running once built: ``freeze()`` and ``run()`` send SIGSTOP/SIGCONT."""

    def __init__(self, n: int, extra: list[str]) -> None:
        ctx = mp.get_context("spawn")
        # No lock: a loop frozen while holding it would freeze the reader too. They are read while
        # the loops are frozen; one caught between two of its writes is off by one step's CPU.
        self.counters = [ctx.Array("d", 4, lock=False) for _ in range(n)]
        ready = [ctx.Event() for _ in range(n)]
        self.procs = [ctx.Process(target=_counting_bare_loop, args=(i, extra, c, r), daemon=True)
                      for i, (c, r) in enumerate(zip(self.counters, ready))]
        for p in self.procs:
            p.start()
        for p, r in zip(self.procs, ready):
            if not r.wait(300):
                raise RuntimeError(f"bare loop {p.pid} built no envs in 300 s; see its output above")

    def signal(self, sig: int) -> None:
        for p in self.procs:
            os.kill(p.pid, sig)

    def freeze(self) -> None:
        self.signal(signal.SIGSTOP)

    def run(self) -> None:
        self.signal(signal.SIGCONT)

    def totals(self) -> list[float]:
        """[env steps, CPU s, env s, policy s], summed over the loops."""
        sums = [0.0] * 4
        for c in self.counters:
            for k in range(4):
                sums[k] += c[k]
        return sums

    def close(self) -> None:
        self.run()
        for p in self.procs:
            p.kill()
            p.join(10)


def run_slice(resume: Callable[[], None], freeze: Callable[[], None], seconds: float) -> tuple[float, dict[str, int]]:
    """Let one side run for ``seconds``; -> (the wall seconds it ran, the machine's ticks in them)."""
    ticks, start = machine_ticks(), time.monotonic()
    resume()
    time.sleep(seconds)
    freeze()
    ran, after = time.monotonic() - start, machine_ticks()
    return ran, {k: after[k] - ticks[k] for k in ticks}


def interleaved(n: int, extra: list[str], slices: int, slice_s: float, system_only: Sequence[str] = ()) -> dict[str, Any]:
    """One actor count: the system collect-only and ``n`` bare loops in ``slices`` turns each;
    ``system_only``: settings for the system and not the bare loops (Zenoh's, say)."""
    overrides = extra + system_overrides(n, None) + ["learner.epochs=0", "actors.stats_interval_s=0.5",
                                                     *system_only]
    # The bare loops are built first: a system frozen while they build would outlast zenoh.lease_s.
    bare = BareLoops(n, extra)
    bare.freeze()
    try:
        with launched_system(overrides, budget_s=slices * 2 * slice_s + 300) as (proc, monitor, names, run_dir):
            def system(sig: int) -> Callable[[], None]:
                return lambda: os.killpg(proc.pid, sig)

            sides = {"system": (system(signal.SIGCONT), system(signal.SIGSTOP)), "bare": (bare.run, bare.freeze)}
            sides["system"][1]()
            time.sleep(0.6)  # the actors' last stats before the freeze reach the monitor
            actors_0, roles_0, bare_0 = actor_totals(monitor, names), role_cpu_seconds(run_dir), bare.totals()
            wall = dict.fromkeys(sides, 0.0)
            idle = dict.fromkeys(sides, 0)
            total_ticks = dict.fromkeys(sides, 0)
            bare_slice_rates = []
            for turn in range(slices):
                for side in (("system", "bare") if turn % 2 == 0 else ("bare", "system")):
                    steps_before = bare.totals()[STEPS] if side == "bare" else 0.0
                    ran, ticks = run_slice(*sides[side], slice_s)
                    if side == "bare":
                        bare_slice_rates.append((bare.totals()[STEPS] - steps_before) / ran)
                    wall[side] += ran
                    idle[side] += ticks["idle"]
                    total_ticks[side] += ticks["total"]
            time.sleep(0.6)
            actors_1, roles_1, bare_1 = actor_totals(monitor, names), role_cpu_seconds(run_dir), bare.totals()
    finally:
        bare.close()
    steps = actors_1["steps"] - actors_0["steps"]
    bare_steps = bare_1[STEPS] - bare_0[STEPS]
    roles = by_role(roles_0, roles_1)
    actors_cpu_s = sum(actors_1[p] - actors_0[p] for p in CPU_PARTS)
    system_cpu_us = (actors_cpu_s + sum(s for r, s in roles.items() if r != "actors")) / steps * 1e6
    bare_cpu_us = (bare_1[CPU_S] - bare_0[CPU_S]) / bare_steps * 1e6
    got: dict[str, Any] = {
        "system_steps": steps, "bare_steps": bare_steps,
        "system_steps_per_s": steps / wall["system"], "bare_steps_per_s": bare_steps / wall["bare"],
        "system_cpu_us_per_step": system_cpu_us, "bare_cpu_us_per_step": bare_cpu_us,
        "cpu_ratio": bare_cpu_us / system_cpu_us,
        "bare_cpu_us_per_step_env": (bare_1[ENV_S] - bare_0[ENV_S]) / bare_steps * 1e6,
        "bare_cpu_us_per_step_policy": (bare_1[POLICY_S] - bare_0[POLICY_S]) / bare_steps * 1e6,
        **{f"actors_cpu_us_per_step_{p}": (actors_1[p] - actors_0[p]) / steps * 1e6 for p in CPU_PARTS},
        **{f"role_cpu_us_per_step_{r}": s / steps * 1e6 for r, s in roles.items() if r != "actors"},
        "actors_paused_fraction": (actors_1["paused_s"] - actors_0["paused_s"]) / (n * wall["system"]),
        "system_idle_fraction": idle["system"] / max(total_ticks["system"], 1),
        "bare_idle_fraction": idle["bare"] / max(total_ticks["bare"], 1),
        "bare_slice_steps_per_s": bare_slice_rates,
    }
    got["wall_ratio"] = got["system_steps_per_s"] / got["bare_steps_per_s"]
    return got


def print_row(label: Any, got: dict[str, Any]) -> None:
    rates = got["bare_slice_steps_per_s"]
    print(f"{label:>6} {got['bare_steps_per_s']:8.0f} {got['system_steps_per_s']:9.0f} {got['wall_ratio']:11.3f}"
          f" {got['bare_cpu_us_per_step']:8.0f} {got['system_cpu_us_per_step']:10.0f} {got['cpu_ratio']:10.3f}"
          f" {got['system_idle_fraction']:6.1%} {min(rates):11.0f}-{max(rates):.0f}"
          f" (median {statistics.median(rates):.0f})")
    print("       per env step (us): actors " + ", ".join(
        f"{p} {got[f'actors_cpu_us_per_step_{p}']:.0f}" for p in CPU_PARTS)
        + f"; bare env {got['bare_cpu_us_per_step_env']:.0f}, policy {got['bare_cpu_us_per_step_policy']:.0f}; "
        + ", ".join(f"{k[len('role_cpu_us_per_step_'):]} {v:.0f}" for k, v in got.items()
                    if k.startswith("role_cpu_us_per_step_")))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="deploy/configs/cpu_learn.toml",
                        help="a config file whose settings (but its run section and actor count) both sides take")
    parser.add_argument("--counts", default="2,4", help="actor counts (and as many bare loops), comma-separated")
    parser.add_argument("--slices", type=int, default=12, help="turns each side runs")
    parser.add_argument("--slice-s", type=float, default=3.0, help="seconds of one turn (under zenoh.lease_s)")
    parser.add_argument("--against", metavar="KEY=VALUE",
                        help="also run each count with this setting on the system (zenoh.shared_memory=true, "
                             "say), the two runs in turns, each against its own bare loops")
    parser.add_argument("--json", dest="json_path")
    args = parser.parse_args()
    if not 0.5 <= args.slice_s <= 6.0:
        parser.error(f"--slice-s {args.slice_s}: use 0.5 to 6 s (a frozen system must not outlast zenoh.lease_s, "
                     "10 s, and a slice must hold several stats intervals)")
    extra = file_overrides(args.config)
    fig: dict[str, Any] = {"config": args.config, "slices": args.slices, "slice_s": args.slice_s}
    print(f"collect-only against bare loops, {args.slices} turns of {args.slice_s:g} s each ({args.config})")
    print(f"{'actors':>6} {'bare/s':>8} {'system/s':>9} {'wall ratio':>11} {'bare us':>8} {'system us':>10}"
          f" {'CPU ratio':>10} {'idle':>6} {'bare slices/s (min-max)':>24}")
    arms: dict[str, list[str]] = {"as_is": []}
    if args.against:
        arms["against"] = [args.against]
        fig["against_setting"] = args.against
    for k, n in enumerate(int(c) for c in args.counts.split(",")):
        for arm in list(arms)[:: 1 if k % 2 == 0 else -1]:  # the order swaps from count to count
            got = interleaved(n, extra, args.slices, args.slice_s, arms[arm])
            prefix = "" if arm == "as_is" else "against_"
            fig.update({f"{prefix}{key}_{n}": value for key, value in got.items()})
            print_row(n if arm == "as_is" else f"{n}+", got)
    if args.against:
        print(f"(+: with {args.against})")
    if args.json_path:
        write_json(args.json_path, "collect_interleaved", fig)


if __name__ == "__main__":
    main()

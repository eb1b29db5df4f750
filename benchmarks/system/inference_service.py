"""Shared policy inference against each actor's own forward, side by side in one run on this machine.

The launched system collect-only (``learner.epochs=0``: every chunk still crosses Zenoh and is
acknowledged, no gradient steps), at 224 px with paper.toml's actor network (hidden 512) and
ground-truth masks in the actors (no detector process), with N actors of E envs each, once
with ``actors.inference = "local"`` and once with ``"service"`` (one inference service on the
CPU), for each N. Per run, over a window after every actor collects:

- env steps/s (the actors' ``steps``);
- CPU per env step of every process together (launcher, learner, actors, the inference
  service; /proc), and the part of it the actors' and the service's processes took;
- a step's wait for its actions, median and p95 over the latest answers of each actor: the
  local forward's wall time, or the request -> answer round trip through the service.

Usage: python -m benchmarks.system.inference_service [--counts 2 4] [--envs-per-actor 2]
       [--seconds 20] [--json results/benchmarks/inference_service.json]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import tempfile
import time

import numpy as np

from benchmarks.record import ROOT, write_json
from benchmarks.system.system_throughput import machine_ticks, role_cpu_seconds
from protocol.metric_names import Actor as A
from protocol.session import free_port
from testkit.launching import finish, launch_command
from testkit.poll import eventually

os.environ.setdefault("MUJOCO_GL", "egl")
BASE = [
    "env.image_size=224", "env.n_objects=3", "env.control='ee_delta'", "env.max_steps=100",
    "actors.mask_sync='gt_local'", "actors.chunk_steps=64", "learner.hidden=512", "learner.epochs=0",
    "learner.steps_per_update=2048", "learner.minibatch_size=64", "archive.enabled=false",
    "run.total_steps=100000000", "inference.device='cpu'",
]


def measure(mode: str, count: int, envs: int, seconds: float, settle_s: float) -> dict[str, float]:
    """One launch: ``count`` actors of ``envs`` envs acting ``mode``ly; figures over ``seconds``."""
    from deploy.live_view import RunMonitor
    from protocol.config import ZenohConfig
    from protocol.session import open_session

    port = free_port()
    run_id = f"infer{port}"
    run_dir = tempfile.mkdtemp(prefix="gcrl-infer-")
    settings = BASE + [f"actors.count={count}", f"actors.envs_per_actor={envs}", f"actors.inference='{mode}'",
                       f"run.id='{run_id}'", f"run.dir='{run_dir}'", f"zenoh.hub_port={port}",
                       f"run.time_budget_s={settle_s + seconds + 240}"]
    proc = subprocess.Popen(launch_command(None, settings), cwd=ROOT, stdout=subprocess.PIPE, text=True,
                            stderr=subprocess.STDOUT, start_new_session=True)
    names = [f"actor{i}" for i in range(count)]
    time.sleep(1.0)
    session = open_session(ZenohConfig(), connect=[f"tcp/127.0.0.1:{port}"])
    monitor = RunMonitor(session, run_id)
    try:
        if not eventually(lambda: all(monitor.figure("actor", n, A.STEPS) > 0 for n in names), 180, 0.5):
            raise RuntimeError(f"{mode} with {count} actors: not every actor collected within 180 s ({run_dir})")
        time.sleep(settle_s)

        def steps() -> float:
            return sum(monitor.figure("actor", n, A.STEPS) for n in names)

        steps_before, cpu_before, ticks_before = steps(), role_cpu_seconds(run_dir), machine_ticks()
        start = time.monotonic()
        time.sleep(seconds)
        steps_after, cpu_after, ticks_after = steps(), role_cpu_seconds(run_dir), machine_ticks()
        elapsed = time.monotonic() - start
        done = steps_after - steps_before
        if done <= 0:
            raise RuntimeError(f"{mode} with {count} actors: no steps in the window ({run_dir})")
        used = {name: cpu_after[name] - cpu_before[name] for name in cpu_before.keys() & cpu_after.keys()}
        actors_cpu = sum(v for name, v in used.items() if name.startswith("actor"))
        inference_cpu = sum(v for name, v in used.items() if name.startswith("inference"))
        ticks = max(ticks_after["total"] - ticks_before["total"], 1)
        p50 = [monitor.figure("actor", n, A.INFERENCE_LATENCY_P50_MS) for n in names]
        p95 = [monitor.figure("actor", n, A.INFERENCE_LATENCY_P95_MS) for n in names]
        return {
            "env_steps_per_s": done / elapsed,
            "cpu_ms_per_env_step_all_processes": sum(used.values()) / done * 1000,
            "cpu_ms_per_env_step_actors": actors_cpu / done * 1000,
            "cpu_ms_per_env_step_inference_service": inference_cpu / done * 1000,
            "step_wait_for_actions_p50_ms": float(np.median(p50)),
            "step_wait_for_actions_p95_ms": float(np.median(p95)),
            "machine_idle_fraction": (ticks_after["idle"] - ticks_before["idle"]) / ticks,
        }
    finally:
        for closing in (monitor, session):
            closing.close()
        os.killpg(proc.pid, signal.SIGINT)
        finish(proc, 90)  # past that its group is killed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", type=int, nargs="+", default=[2, 4])
    parser.add_argument("--envs-per-actor", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=20.0, help="measurement window per launch")
    parser.add_argument("--settle", type=float, default=8.0, help="seconds after every actor collects, unmeasured")
    parser.add_argument("--json", default="")
    args = parser.parse_args()
    figures: dict[str, float] = {"image_size": 224, "hidden": 512, "envs_per_actor": args.envs_per_actor,
                                 "window_s": args.seconds}
    print(f"{'actors':>6} {'mode':>8} {'steps/s':>8} {'CPU ms/step all':>16} {'actors':>7} {'service':>8} "
          f"{'wait p50 ms':>12} {'p95':>7}")
    for count in args.counts:
        for mode in ("local", "service"):
            got = measure(mode, count, args.envs_per_actor, args.seconds, args.settle)
            figures.update({f"{mode}_{count}_actors_{name}": value for name, value in got.items()})
            print(f"{count:>6} {mode:>8} {got['env_steps_per_s']:8.1f} {got['cpu_ms_per_env_step_all_processes']:16.1f} "
                  f"{got['cpu_ms_per_env_step_actors']:7.1f} {got['cpu_ms_per_env_step_inference_service']:8.1f} "
                  f"{got['step_wait_for_actions_p50_ms']:12.1f} {got['step_wait_for_actions_p95_ms']:7.1f}", flush=True)
        local, service = (f"local_{count}_actors_", f"service_{count}_actors_")
        ratios = {
            "steps_per_s_service_over_local": figures[service + "env_steps_per_s"] / figures[local + "env_steps_per_s"],
            "cpu_per_step_service_over_local": (figures[service + "cpu_ms_per_env_step_all_processes"]
                                                / figures[local + "cpu_ms_per_env_step_all_processes"]),
            "added_wait_p50_ms": (figures[service + "step_wait_for_actions_p50_ms"]
                                  - figures[local + "step_wait_for_actions_p50_ms"]),
            "added_wait_p95_ms": (figures[service + "step_wait_for_actions_p95_ms"]
                                  - figures[local + "step_wait_for_actions_p95_ms"]),
        }
        figures.update({f"{count}_actors_{name}": value for name, value in ratios.items()})
        print(f"{count} actors: service / local steps/s {ratios['steps_per_s_service_over_local']:.2f}, "
              f"CPU per step {ratios['cpu_per_step_service_over_local']:.2f}; added wait p50 "
              f"{ratios['added_wait_p50_ms']:+.1f} ms, p95 {ratios['added_wait_p95_ms']:+.1f} ms", flush=True)
    if args.json:
        write_json(args.json, "inference_service", figures)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()

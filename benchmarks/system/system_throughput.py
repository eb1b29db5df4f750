"""Whole-system throughput, side by side in one run on this machine.

1. Collection steps/s of the launched system (detector service with the oracle, learner,
   N actors) with 1, 2, 4 actors, beside N bare env loops in the actors' shape (each as many
   envs as an actor, the same policy forward batched over them, physics then frames; no Zenoh,
   detector or learner) run at the same time. The system is measured twice:
   with the learner training (what a run does: on a 2-core machine the learner takes CPU
   from the actors) and collect-only (``learner.epochs=0``: every chunk still crosses
   Zenoh, is decoded and acknowledged, only the gradient steps are skipped), which
   isolates what the system's plumbing costs the actors. For the collect-only runs the
   actors' CPU per env step is printed split as their stats report it
   (``actors/cpu_breakdown.py``: env, policy, masks, send, archive, the loop's rest, and
   the other threads: Zenoh's, the archive writer's and the renderer's); and every process's CPU
   per env step (/proc), beside a bare loop's: where the cores go. Their ratio, a bare loop's CPU
   per env step over the whole system's ("CPU ratio"), is what the plumbing costs where the cores
   are the limit; unlike the steps/s ratio it hardly moves with other jobs' load on the machine.
2. With a detector that takes 100 ms a batch (noisy oracle ``latency_ms``): ``latest``
   against ``block``, and against stable-baselines3 PPO driving the same env whose every
   step calls the same detector service synchronously.
3. The learner's PPO update against SB3's (``benchmarks/parts/ppo_update.py``).

4. ``--render-threads-rounds N`` (alone): the software renderer's thread count, which each
   process takes from ``LP_NUM_THREADS`` when it makes its first GL context. The collect-only
   system at 2 actors, and 2 bare loops, with Mesa's default (one thread per core) against 0
   (the calling thread, ``actors/sim/frames.py``'s default), rounds interleaved.

5. ``--against KEY=VALUE`` (alone): at ``--counts`` actors, the system (training and
   collect-only) and the bare loops with the settings as they are, against the same with
   ``KEY=VALUE`` on top, the two taking turns in each of ``--rounds`` rounds.

Usage: python -m benchmarks.system.system_throughput [--seconds 25] [--json PATH]
       [--envs-per-actor 4 --skip-slow-detector --skip-ppo]   (item 1 only, batched actors)
       [--rounds 3]   (item 1 over every count in turn, 3 times: medians, and each round kept)
       [--config deploy/configs/cpu_learn.toml --counts 2,4 --collect-only --skip-slow-detector --skip-ppo
        --rounds 3]   (collect-only in the actor's default mode: cpu_learn.toml's settings on top)
       [--envs-per-actor 4 --render-threads-rounds 3 --seconds 20]   (item 4 only)
       [--config deploy/configs/cpu_learn.toml --counts 2 --against env.cull_out_of_view=false --rounds 3]
           (item 5 only)
       [--counts 1 --image-size 224 --hidden 512 --envs-per-actor 2 --skip-slow-detector --skip-ppo]
           (one actor as paper.toml runs it: the capacity plan's 224 px actor)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import tomllib

from benchmarks.record import ROOT, read_figures, write_json
from protocol.config import SystemConfig
from protocol.config_loading import load_config
from protocol.session import free_port
from testkit.launching import launch_command
from testkit.poll import eventually

os.environ.setdefault("MUJOCO_GL", "egl")

BASE = [
    "env.image_size=64", "env.n_objects=3", "env.control='ee_delta'", "env.max_steps=100",
    "actors.envs_per_actor=1", "actors.chunk_steps=64", "learner.steps_per_update=512",
    "learner.minibatch_size=128", "learner.epochs=2", "learner.hidden=256", "archive.enabled=false",
    "run.total_steps=100000000",
]


CPU_PARTS = ("env", "policy", "masks", "send", "archive", "main_rest", "other_threads")  # actors.cpu_breakdown


def role_cpu_seconds(run_dir: str) -> dict[str, float]:
    """CPU seconds so far (all threads) of each process the launcher runs, by role name, and its own."""
    from benchmarks.reliability.soak import read_proc
    from testkit.launching import read_processes

    try:
        table = read_processes(Path(run_dir), timeout_s=0)
    except AssertionError:
        return {}
    pids = {"launcher": table["launcher_pid"], **{p["name"]: p["pid"] for p in table["processes"]}}
    measured = {name: read_proc(pid) for name, pid in pids.items() if pid}
    return {name: m["cpu_s"] for name, m in measured.items() if m is not None}


def machine_ticks() -> dict[str, int]:
    """The machine's CPU time so far (/proc/stat, clock ticks): all of it, idle (iowait too), stolen."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    return {"total": sum(fields[:8]), "idle": fields[3] + fields[4], "steal": fields[7]}


@contextlib.contextmanager
def launched_system(overrides: list[str], warmup_s: float = 25.0, budget_s: float = 90.0,
                    ) -> Iterator[tuple[subprocess.Popen, Any, list[str], str]]:
    """Launch the system (its launcher leads a process group of its own), wait until every actor
    collects and ``warmup_s`` has passed; -> (the launcher, a ``RunMonitor`` on the run, the actors'
    names, the run directory). The run's time budget is ``warmup_s + budget_s``; on leaving, the
    group gets SIGINT (SIGKILL after 60 s)."""
    from deploy.live_view import RunMonitor
    from protocol.config import ZenohConfig
    from protocol.session import open_session

    port = free_port()
    run_id = f"bench{port}"
    run_dir = tempfile.mkdtemp(prefix="gcrl-bench-")
    args = launch_command(None, BASE + overrides + [f"run.id='{run_id}'", f"run.dir='{run_dir}'",
                                                   f"zenoh.hub_port={port}", f"run.time_budget_s={warmup_s + budget_s}"])
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                            start_new_session=True)
    count = int(next(o for o in overrides if o.startswith("actors.count=")).split("=")[1])
    names = [f"actor{i}" for i in range(count)]
    time.sleep(1.0)
    session = open_session(ZenohConfig(), connect=[f"tcp/127.0.0.1:{port}"])
    monitor = RunMonitor(session, run_id)
    try:
        eventually(lambda: all(monitor.figure("actor", n, "steps") > 0 for n in names), 120, 0.5)
        time.sleep(max(0.0, warmup_s - 20))
        yield proc, monitor, names, run_dir
    finally:
        monitor.close()
        session.close()
        os.killpg(proc.pid, signal.SIGCONT)  # a group left stopped would not see the SIGINT
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)


def actor_totals(monitor: Any, names: list[str]) -> dict[str, float]:
    """The actors' steps, paused seconds and CPU seconds by part, summed, as their last stats say."""
    keys = {"steps": "steps", "paused_s": "paused_s", **{part: f"cpu/{part}_s" for part in CPU_PARTS}}
    return {name: sum(monitor.figure("actor", n, key) for n in names) for name, key in keys.items()}


def by_role(roles_before: dict[str, float], roles_after: dict[str, float]) -> dict[str, float]:
    """CPU seconds each role used between two ``role_cpu_seconds`` readings (actors summed); a
    process restarted between them is left out."""
    used: dict[str, float] = {}
    for name in roles_before.keys() & roles_after.keys():
        role = "actors" if name.startswith("actor") else name.rstrip("0123456789") or name
        used[role] = used.get(role, 0.0) + roles_after[name] - roles_before[name]
    return used


def system_rate(overrides: list[str], seconds: float, warmup_s: float = 25.0,
                cpu_us_per_step: dict[str, float] | None = None,
                role_cpu_us_per_step: dict[str, float] | None = None,
                machine: dict[str, float] | None = None) -> float:
    """Launch the system, wait until every actor collects, then count steps for ``seconds``.

    ``cpu_us_per_step`` (when given) is filled with the actors' CPU per env step in the
    window, split as their stats report it (``actors/cpu_breakdown.py``);
    ``role_cpu_us_per_step`` with every process's CPU per env step (actors summed), read
    from /proc: where the machine's cores went; ``machine`` with the fractions of the cores'
    time that were idle and stolen by the hypervisor in the window."""
    with launched_system(overrides, warmup_s, seconds + 90) as (_, monitor, names, run_dir):
        before, roles_before, ticks_before = actor_totals(monitor, names), role_cpu_seconds(run_dir), machine_ticks()
        start = time.monotonic()
        time.sleep(seconds)
        after, roles_after, ticks_after = actor_totals(monitor, names), role_cpu_seconds(run_dir), machine_ticks()
        if machine is not None:
            elapsed = max(ticks_after["total"] - ticks_before["total"], 1)
            machine.update({f"{kind}_fraction": (ticks_after[kind] - ticks_before[kind]) / elapsed
                            for kind in ("idle", "steal")})
        steps = after["steps"] - before["steps"]
        if machine is not None:  # the share of the actors' time they paused for the learner
            machine["actors_paused_fraction"] = (after["paused_s"] - before["paused_s"]) / (len(names) * seconds)
        if cpu_us_per_step is not None and steps > 0:
            cpu_us_per_step.update({part: (after[part] - before[part]) / steps * 1e6 for part in CPU_PARTS})
        if role_cpu_us_per_step is not None and steps > 0:
            role_cpu_us_per_step.update({role: cpu / steps * 1e6
                                         for role, cpu in by_role(roles_before, roles_after).items()})
        return steps / (time.monotonic() - start)


class BareLoop:
    """One bare loop in an actor's shape: ``actors.envs_per_actor`` envs behind one batched forward,
    every env's physics first and then every env's frames (``actors/process.py``'s step), nothing else."""

    def __init__(self, seed: int, extra: list[str]) -> None:
        import torch

        from actors.sim import ReachGraspEnv
        from protocol.policy import build_policy
        from protocol.spaces import action_dim, observation_shapes

        torch.set_num_threads(1)
        cfg = load_config(SystemConfig, None, BASE + extra + ["actors.mask_sync='gt_local'"])
        self.n_envs = cfg.actors.envs_per_actor
        self.envs = [ReachGraspEnv(cfg.env) for _ in range(self.n_envs)]
        self.policy = build_policy(observation_shapes(cfg.env), action_dim(cfg.env), cfg.learner)
        self.current = [env.reset(seed=seed * self.n_envs + i)[0] for i, env in enumerate(self.envs)]
        self.policy_s = self.env_s = 0.0  # this thread's CPU in each part, as actors/cpu_breakdown.py splits an actor's

    def step(self) -> int:
        """One batched step of every env; -> the env steps taken."""
        envs, current = self.envs, self.current
        t0 = time.thread_time()
        actions, _, _ = self.policy.act({k: np.stack([obs[k] for obs in current]) for k in current[0]})
        t1 = time.thread_time()
        stepped = [env.step_deferring_frames(np.clip(action, -1, 1)) for env, action in zip(envs, actions)]
        for env, (obs, _, _, _, info) in zip(envs, stepped):
            env.render_frames(obs, info)
        for i, (obs, _, terminated, truncated, _) in enumerate(stepped):
            current[i] = envs[i].reset()[0] if terminated or truncated else obs
        self.policy_s, self.env_s = self.policy_s + t1 - t0, self.env_s + time.thread_time() - t1
        return self.n_envs


def _bare_loop(seconds: float, seed: int, queue: mp.Queue, extra: list[str]) -> None:
    """A ``BareLoop`` for ``seconds``; puts (steps/s, CPU s per env step, main thread's split in us)."""
    loop = BareLoop(seed, extra)
    steps, start, cpu = 0, time.monotonic(), time.process_time()
    while time.monotonic() - start < seconds:
        steps += loop.step()
    per_step = max(steps, 1)
    queue.put((steps / (time.monotonic() - start), (time.process_time() - cpu) / per_step,
               {"env": loop.env_s / per_step * 1e6, "policy": loop.policy_s / per_step * 1e6}))


def bare_rate(n: int, seconds: float, extra: list[str]) -> tuple[float, float, dict[str, float]]:
    """(steps/s of ``n`` bare loops together, each of an actor's envs, their mean CPU us per env step:
    all threads, the renderer's too, and their main thread's CPU us per env step in the env and the
    policy); ``extra``: overrides on top of ``BASE`` (the image size, say)."""
    ctx = mp.get_context("spawn")
    queue: mp.Queue = ctx.Queue()
    procs = [ctx.Process(target=_bare_loop, args=(seconds, i, queue, extra)) for i in range(n)]
    for p in procs:
        p.start()
    results = [queue.get(timeout=seconds + 120) for _ in procs]
    for p in procs:
        p.join()
    split = {part: float(np.mean([r[2][part] for r in results])) for part in results[0][2]}
    return float(sum(r[0] for r in results)), float(np.mean([r[1] for r in results])) * 1e6, split


def _detector_process(config_data: dict) -> None:
    from detector_service.service import main as detector_main
    from protocol.config import SystemConfig
    from protocol.config_loading import from_dict

    detector_main(from_dict(SystemConfig, config_data))


def sb3_synchronous_detector_rate(latency_ms: float, steps: int) -> float:
    """SB3 PPO on the same env, each step waiting for the detector service's mask (the paper's loop)."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO

    from actors.masks.client import MaskClient, reply_to_mask, wait_for_service
    from actors.sim import ReachGraspEnv
    from protocol.config import SystemConfig
    from protocol.config_loading import load_config, to_dict
    from protocol.messages import MaskRequest
    from protocol.session import open_session

    torch.set_num_threads(1)
    port = free_port()
    cfg = load_config(SystemConfig, None, BASE + [
        f"run.id='sb3{port}'", "detector.backend='noisy_oracle'", f"detector.latency_ms={latency_ms}",
        "actors.mask_sync='block'", f"zenoh.listen=['tcp/127.0.0.1:{port}']"])
    ctx = mp.get_context("spawn")
    detector = ctx.Process(target=_detector_process, args=(to_dict(cfg),))
    detector.start()
    session = open_session(cfg.zenoh, listen=[], connect=[f"tcp/127.0.0.1:{port}"])
    try:
        if not wait_for_service(session, cfg.run.id, timeout_s=60):
            raise RuntimeError("detector service did not come up")
        client = MaskClient(session, cfg.run.id, timeout_s=5.0, frame_encoding="jpeg")

        class SynchronousDetectorMask(gym.Wrapper):
            request_id = 0

            def _with_mask(self, obs: dict, info: dict) -> dict:
                self.request_id += 1
                client.request(0, MaskRequest(
                    run_id=cfg.run.id, actor_id=0, env_id=0, request_id=self.request_id,
                    prompt=info["prompt"], frame=np.ascontiguousarray(obs["rgb"].transpose(1, 2, 0)),
                    policy_size=cfg.env.image_size, gt_boxes=info["gt_boxes"] * (cfg.env.image_size / cfg.env.detector_size),
                    gt_labels=list(info["gt_labels"]), n_objects=info["n_objects"]))
                reply = client.wait(0, 5.0)
                mask = reply_to_mask(reply, cfg.env.image_size) if reply is not None else None
                obs = dict(obs)
                obs["goal_mask"] = mask if mask is not None else np.zeros_like(obs["goal_mask"])
                return obs

            def reset(self, **kwargs):
                obs, info = self.env.reset(**kwargs)
                return self._with_mask(obs, info), info

            def step(self, action):
                obs, reward, terminated, truncated, info = self.env.step(action)
                return self._with_mask(obs, info), reward, terminated, truncated, info

        env = SynchronousDetectorMask(ReachGraspEnv(cfg.env))
        model = PPO("MultiInputPolicy", env, n_steps=128, batch_size=64, n_epochs=1, device="cpu", verbose=0)
        start = time.monotonic()
        model.learn(total_timesteps=steps)
        return steps / (time.monotonic() - start)
    finally:
        session.close()
        detector.terminate()
        detector.join(10)


def slow_detector_comparison(seconds: float, fig: dict[str, float]) -> None:
    print("\nwith a 100 ms detector (noisy oracle latency), 2 actors")
    slow = ["actors.count=2", "detector.backend='noisy_oracle'", "detector.latency_ms=100", "learner.epochs=0",
            "actors.mask_timeout_s=5.0"]
    latest = system_rate(slow + ["actors.mask_sync='latest'"], seconds)
    block = system_rate(slow + ["actors.mask_sync='block'"], seconds)
    sb3 = sb3_synchronous_detector_rate(100.0, steps=256)
    fig.update({"slow_detector_latest_steps_per_s": latest, "slow_detector_block_steps_per_s": block,
                "slow_detector_sb3_sync_steps_per_s": sb3, "latest_over_block": latest / block,
                "latest_over_sb3_sync": latest / sb3})
    print(f"latest {latest:.1f} steps/s   block {block:.1f}   SB3 + synchronous detector (1 env) {sb3:.1f}")
    print(f"latest / block = {latest / block:.1f}x   latest / SB3 = {latest / sb3:.1f}x")


def system_overrides(n: int, mask_sync: str | None = "latest") -> list[str]:
    """The launched system of item 1: ``n`` actors with oracle masks through the detector service
    (``mask_sync`` 'gt_local': ground-truth masks in the actors, no detector; None: the config's)."""
    return [f"actors.count={n}", "detector.backend='oracle'"] + ([] if mask_sync is None else
                                                                  [f"actors.mask_sync='{mask_sync}'"])


def file_overrides(path: str) -> list[str]:
    """A config file's settings as overrides (``section.key=value``), so that the system and the
    bare loops run with them on top of ``BASE``: the file's actor shape, image size and learner
    batch. Its run section (id, directory, budget) and actor count are the benchmark's own, and the
    archive stays off (``benchmarks/parts/archive_overhead.py`` measures it) as in ``BASE``."""
    data = tomllib.loads(Path(path).read_text())
    return [f"{section}.{key}={json.dumps(value)}" for section, table in data.items() if section != "run"
            for key, value in table.items() if f"{section}.{key}" != "actors.count"] + ["archive.enabled=false"]


def render_threads_comparison(rounds: int, seconds: float, fig: dict[str, float], extra: list[str]) -> None:
    """Collect-only at 2 actors and 2 bare loops, LP_NUM_THREADS = the core count against 0."""
    settings = {"threads": str(os.cpu_count() or 1), "in_thread": "0"}
    system = extra + system_overrides(2) + ["learner.epochs=0"]
    runs: dict[str, list[tuple[float, float, float]]] = {mode: [] for mode in settings}
    before = os.environ.get("LP_NUM_THREADS")
    print(f"render threads: LP_NUM_THREADS {settings['threads']} (Mesa's default) against 0, 2 actors collect-only")
    print(f"{'round':>5} {'setting':>10} {'bare':>8} {'system':>8} {'actors CPU us/step':>19}")
    try:
        for r in range(rounds):
            for mode, value in settings.items():
                os.environ["LP_NUM_THREADS"] = value  # the launcher and the bare loops inherit it
                bare, _, _ = bare_rate(2, seconds, extra)
                roles: dict[str, float] = {}
                collect = system_rate(system, seconds, role_cpu_us_per_step=roles)
                runs[mode].append((bare, collect, roles.get("actors", float("nan"))))
                print(f"{r:>5} {mode:>10} {bare:8.1f} {collect:8.1f} {roles.get('actors', float('nan')):19.0f}")
    finally:
        if before is None:
            os.environ.pop("LP_NUM_THREADS", None)
        else:
            os.environ["LP_NUM_THREADS"] = before
    for mode in settings:
        for i, name in enumerate(("bare_steps_per_s", "collect_only_steps_per_s", "actors_cpu_us_per_step")):
            fig[f"render_threads_{mode}_{name}"] = float(np.median([run[i] for run in runs[mode]]))
            fig.update({f"render_threads_{mode}_{name}_round{r}": run[i] for r, run in enumerate(runs[mode])})
    fig["render_threads_rounds"] = rounds
    for name in ("bare_steps_per_s", "collect_only_steps_per_s", "actors_cpu_us_per_step"):
        ratio = fig[f"render_threads_in_thread_{name}"] / fig[f"render_threads_threads_{name}"]
        fig[f"render_threads_in_thread_over_threads_{name}"] = ratio
        print(f"{name}: in-thread / threads = {ratio:.3f} (medians of {rounds} rounds)")


def setting_comparison(setting: str, rounds: int, counts: list[int], seconds: float, fig: dict[str, Any],
                       extra: list[str], mask_sync: str | None) -> None:
    """Item 5: at each of ``counts`` actors, the system training and collect-only, and as many bare
    loops, with the settings as they are against ``setting`` on top (bare loops included), the two
    taking turns in every round; medians of ``rounds``, and each round kept."""
    modes = {"as_is": extra, "against": extra + [setting]}
    names = ("bare_steps_per_s", "system_steps_per_s", "collect_only_steps_per_s", "collect_only_cpu_us_per_step")
    runs: dict[tuple[int, str], list[dict[str, float]]] = {(n, mode): [] for n in counts for mode in modes}
    print(f"{setting} against the settings as they are (training, collect-only, bare loops)")
    print(f"{'round':>5} {'actors':>6} {'setting':>8} {'bare':>8} {'system':>8} {'collect-only':>13} "
          f"{'system CPU us/step':>19}")
    for r in range(rounds):
        for n in counts:
            # The order alternates round by round: the machine's speed drifts.
            for mode in list(modes)[:: 1 if r % 2 == 0 else -1]:
                got = measure_count(n, seconds, modes[mode], mask_sync)
                runs[(n, mode)].append(got)
                print(f"{r:>5} {n:>6} {mode:>8} " + " ".join(f"{got[k]:{w}.1f}" for k, w in zip(names, (8, 8, 13, 19))))
    fig.update({"against_setting": setting, "against_rounds": rounds})
    for (n, mode), got in runs.items():
        for name in names:
            fig[f"{mode}_{name}_{n}"] = float(np.median([g[name] for g in got]))
            fig.update({f"{mode}_{name}_{n}_round{r}": g[name] for r, g in enumerate(got)})
    for n in counts:
        for name in names:
            fig[f"against_over_as_is_{name}_{n}"] = fig[f"against_{name}_{n}"] / fig[f"as_is_{name}_{n}"]
        print(f"{n} actors, {setting} over as is (medians of {rounds} rounds): "
              + ", ".join(f"{name} {fig[f'against_over_as_is_{name}_{n}']:.3f}" for name in names))


def measure_count(n: int, seconds: float, extra: list[str], mask_sync: str | None = "latest",
                  skip_training: bool = False) -> dict[str, float]:
    """One round at ``n`` actors: n bare loops in the actors' shape, the system training (unless
    ``skip_training``: nan), the system collect-only."""
    bare, bare_cpu_us, bare_split = bare_rate(n, seconds, extra)
    system = extra + system_overrides(n, mask_sync)
    trained = float("nan") if skip_training else system_rate(system, seconds)
    split: dict[str, float] = {}
    roles: dict[str, float] = {}
    machine: dict[str, float] = {}
    collect = system_rate(system + ["learner.epochs=0"], seconds, cpu_us_per_step=split,
                          role_cpu_us_per_step=roles, machine=machine)
    # On a machine shared with other jobs the wall rates move with their load; CPU per env step
    # moves much less: a bare loop's against all the system's processes' (collect-only) is what
    # the plumbing costs where the cores are the limit.
    system_cpu_us = sum(roles.values()) if roles else float("nan")
    return {
        "bare_steps_per_s": bare, "bare_cpu_us_per_step": bare_cpu_us, "system_steps_per_s": trained,
        **{f"bare_cpu_us_per_step_{part}": us for part, us in bare_split.items()},
        "system_over_bare": trained / bare, "collect_only_steps_per_s": collect,
        "collect_only_over_bare": collect / bare,
        "collect_only_cpu_us_per_step": system_cpu_us, "collect_only_cpu_over_bare": bare_cpu_us / system_cpu_us,
        **{f"collect_only_cpu_us_per_step_{part}": us for part, us in split.items()},
        **{f"collect_only_role_cpu_us_per_step_{role}": us for role, us in roles.items()},
        **{f"collect_only_machine_{kind}": value for kind, value in machine.items()},
    }


def rate_row(got: dict[str, float]) -> str:
    return (f"{got['bare_steps_per_s']:8.1f} {got['system_steps_per_s']:8.1f} {got['system_over_bare']:6.2f} "
            f"{got['collect_only_steps_per_s']:13.1f} {got['collect_only_over_bare']:6.2f}"
            f" {got['collect_only_cpu_over_bare']:9.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=25.0, help="measurement window per system run")
    parser.add_argument("--counts", default="1,2,4")
    parser.add_argument("--rounds", type=int, default=1, help="rounds over the counts; figures are their medians")
    parser.add_argument("--json", dest="json_path")
    parser.add_argument("--skip-ppo", action="store_true", help="skip the PPO-update comparison")
    parser.add_argument("--skip-slow-detector", action="store_true", help="skip the 100 ms detector comparison")
    parser.add_argument("--render-threads-rounds", type=int, default=0,
                        help="only compare the renderer's thread settings, in this many rounds")
    parser.add_argument("--config", help="a config file whose settings (but its run section) go on top of the"
                                         " benchmark's: deploy/configs/cpu_learn.toml, the actor's default mode")
    parser.add_argument("--image-size", type=int, help="the policy's image side (64; paper: 224)")
    parser.add_argument("--hidden", type=int, help="the policy's head width (256; paper: 512)")
    parser.add_argument("--envs-per-actor", type=int,
                        help="envs each actor (and each bare loop) steps behind one batched policy forward (1)")
    parser.add_argument("--mask-sync", choices=("latest", "gt_local"),
                        help="'latest' (without --config): oracle masks through the detector service; "
                             "'gt_local': in the actors")
    parser.add_argument("--collect-only", action="store_true", help="skip the training runs of item 1")
    parser.add_argument("--against", metavar="KEY=VALUE",
                        help="only item 5: at --counts actors, this setting against the settings as they are "
                             "(env.cull_out_of_view=false, say), in --rounds interleaved rounds")
    args = parser.parse_args()
    counts = [int(c) for c in args.counts.split(",")]
    shape = file_overrides(args.config) if args.config else []
    for value, key in ((args.image_size, "env.image_size"), (args.hidden, "learner.hidden"),
                       (args.envs_per_actor, "actors.envs_per_actor")):
        if value is not None:
            shape.append(f"{key}={value}")
    mask_sync = args.mask_sync or (None if args.config else "latest")
    resolved = load_config(SystemConfig, None, BASE + shape + ([] if mask_sync is None else
                                                               [f"actors.mask_sync='{mask_sync}'"]))
    fig: dict[str, Any] = {"config": args.config or "", "envs_per_actor": resolved.actors.envs_per_actor,
                           "bare_envs_per_loop": resolved.actors.envs_per_actor,
                           "image_size": resolved.env.image_size, "hidden": resolved.learner.hidden,
                           "n_objects": resolved.env.n_objects, "mask_sync": resolved.actors.mask_sync,
                           "control": resolved.env.control, "steps_per_update": resolved.learner.steps_per_update}
    policy_size = shape
    if args.against:
        setting_comparison(args.against, args.rounds, counts, args.seconds, fig, policy_size, mask_sync)
        if args.json_path:
            write_json(args.json_path, "system_throughput", fig)
        return
    if args.render_threads_rounds:
        render_threads_comparison(args.render_threads_rounds, args.seconds, fig, policy_size)
        if args.json_path:
            write_json(args.json_path, "system_throughput", fig)
        return
    print("collection steps/s (" + ("oracle masks through the detector service)" if resolved.uses_detector_service
                                    else "GT masks in the actors)"))
    print(f"{'round':>5} {'actors':>6} {'bare':>8} {'system':>8} {'ratio':>6} {'collect-only':>13} {'ratio':>6}"
          f" {'CPU ratio':>9}")
    # Rounds run every count in turn, so a slow spell of the machine hits all of them; each
    # figure is the median over the rounds (one round: the figure itself).
    rounds: dict[int, list[dict[str, float]]] = {n: [] for n in counts}
    for r in range(args.rounds):
        for n in counts:
            got = measure_count(n, args.seconds, policy_size, mask_sync, args.collect_only)
            rounds[n].append(got)
            print(f"{r:>5} {n:>6} {rate_row(got)}")
    fig["rounds"] = args.rounds
    splits: dict[int, dict[str, float]] = {}
    role_splits: dict[int, dict[str, float]] = {}
    machines: dict[int, dict[str, float]] = {}
    for n in counts:
        median = {key: float(np.median([got[key] for got in rounds[n] if key in got]))
                  for key in rounds[n][0]}
        fig.update({f"{key}_{n}": value for key, value in median.items()})
        if args.rounds > 1:
            for key in ("collect_only_over_bare", "system_over_bare", "collect_only_cpu_over_bare"):
                fig.update({f"{key}_{n}_round{r}": got[key] for r, got in enumerate(rounds[n])})
        prefix = "collect_only_cpu_us_per_step_"
        splits[n] = {k[len(prefix):]: v for k, v in median.items() if k.startswith(prefix)}
        prefix = "collect_only_role_cpu_us_per_step_"
        role_splits[n] = {"bare loop": median["bare_cpu_us_per_step"],
                          **{k[len(prefix):]: v for k, v in median.items() if k.startswith(prefix)}}
        machines[n] = {k[len("collect_only_machine_"):]: v for k, v in median.items()
                       if k.startswith("collect_only_machine_")}
    if args.rounds > 1:
        print(f"medians of {args.rounds} rounds:")
        for n in counts:
            print(f"{'':>5} {n:>6} {rate_row({key: fig[f'{key}_{n}'] for key in rounds[n][0]})}")
    print("\nactors' CPU per env step, collect-only (us; main thread by part, then Zenoh's and the writer's threads)")
    print(f"{'actors':>6} " + " ".join(f"{part:>13}" for part in CPU_PARTS))
    for n, split in splits.items():
        print(f"{n:>6} " + " ".join(f"{split.get(part, float('nan')):13.0f}" for part in CPU_PARTS))
        bare_split = {part: fig.get(f"bare_cpu_us_per_step_{part}_{n}", float("nan")) for part in ("env", "policy")}
        print(f"{'bare':>6} " + " ".join(f"{bare_split.get(part, float('nan')):13.0f}" for part in CPU_PARTS)
              + "   (a bare loop's main thread, beside them)")
    print("\nCPU per env step by process, collect-only (us, all threads; a bare loop's beside them)")
    role_names = ["bare loop", "actors", "detector", "learner", "launcher"]
    print(f"{'actors':>6} " + " ".join(f"{role:>10}" for role in role_names) + f" {'system':>10}"
          f" {'cores idle':>11} {'stolen':>7} {'paused':>7}")
    for n, roles in role_splits.items():
        total = sum(us for role, us in roles.items() if role != "bare loop")
        print(f"{n:>6} " + " ".join(f"{roles.get(role, float('nan')):10.0f}" for role in role_names) + f" {total:10.0f}"
              f" {machines[n].get('idle_fraction', float('nan')):11.1%} {machines[n].get('steal_fraction', float('nan')):7.1%}"
              f" {machines[n].get('actors_paused_fraction', float('nan')):7.1%}")

    if args.skip_slow_detector:
        print("\n(the 100 ms detector comparison skipped)")
    else:
        slow_detector_comparison(args.seconds, fig)
    if not args.skip_ppo:
        with tempfile.NamedTemporaryFile(suffix=".json") as tmp:
            subprocess.run([sys.executable, "-m", "benchmarks.parts.ppo_update", "--json", tmp.name],
                           check=True, cwd=ROOT)
            fig.update({f"ppo_{k}": v for k, v in read_figures(tmp.name).items()})
    if args.json_path:
        write_json(args.json_path, "system_throughput", fig)


if __name__ == "__main__":
    main()

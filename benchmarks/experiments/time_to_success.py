"""Learning through a slow detector: time to success side by side, and what staleness costs.

Two tables, one harness. Every arm trains the ``cpu_learn`` task
(``deploy/configs/cpu_learn.toml``: ee_delta, 48 px camera, one object, 100-step episodes,
2 actors x 8 envs, its PPO settings) with the MCAP archive off, one run per arm and seed,
one after another, through ``gcrl experiment``'s runner (``deploy/experiment.py``: run
directories, resumable: the same command continues an interrupted measurement).

``--table time`` (default): equal wall-clock time (``--minutes`` per run); detector masks
are exact (noisy oracle, every error rate 0) at 120 ms a backend call, about G.DINO-T's
unbatched cost on a GPU (its paper: about 8 images/s). Arms:

- ``sb3_sync``: the paper's stack, stable-baselines3 PPO over ``SubprocVecEnv`` (8 envs,
  spawn), each env step waiting for the detector service (``baselines/sb3_ppo.py``);
- ``block``: gcrl, ``mask_sync = "block"`` (an actor's envs ask together and wait for all);
- ``latest``: gcrl, ``mask_sync = "latest"`` (act on the newest mask, never wait);
- ``latest_tracking``: ``latest`` with ``actors.mask_tracking = "lk"`` (optical flow
  carries the last box between replies);
- ``latest_pose``: ``latest`` with ``actors.mask_tracking = "pose"`` (the box moved with the
  camera's pose, from the arm's kinematics: ``actors/masks/pose.py``);
- ``bounded``: ``mask_sync = "bounded"``, ``actors.max_mask_age = 4``;
- ``gt_local``: ground truth in the actors, no detector: the ceiling.

Per arm (mean over seeds, and per seed): wall-clock minutes to a success rate (both pads,
last 100 episodes: ``recent_success_rate``) of 0.5, success at the budget, env steps,
steps/s, mean mask age. A seed that does not reach 0.5 gets an **estimate**: the env steps
``gt_local`` needed to reach 0.5 (mean over its seeds) divided by that seed's steps/s,
marked as such in every table.

``--table staleness``: equal env steps (``--steps`` per run, no time cap); exact masks at
0 / 30 / 120 ms (staleness alone), the noisy oracle's default errors at 0 ms (errors alone)
and at 120 ms (both), ``gt_local`` as the reference; ``mask_sync = "latest"``. Each run is
then evaluated with ``gcrl eval`` in distribution (training objects) and out of
distribution (banana, alarm clock, cup), one object on the table, with the masks and
timing it trained with. Per arm: success mean +- s.e. over seeds, and the mean mask age.

Output (``--out``): ``report.json`` (every figure, per seed, with the date, the git commit,
the machine's CPU count and the load average at the start and end of each run),
``README.md`` (the tables), ``success_vs_minutes.png`` and ``success_vs_steps.png`` (one
line per arm, its seeds thin), and ``runs/<run>/metrics.csv`` (+ config, evaluations)
behind every number. Run directories stay in ``--work-dir``.

Usage:
  python -m benchmarks.experiments.time_to_success --minutes 15 --seeds 0 1 --out results/time_to_success
  python -m benchmarks.experiments.time_to_success --table staleness --steps 150000 --seeds 0 1 2 --out results/staleness
  python -m benchmarks.experiments.time_to_success ... --report-only     # the report again, from the work dir
  python -m benchmarks.experiments.time_to_success --arms gt_local sweep_shift sweep_gamma_0.95 --minutes 3
      # the sweep of PPO's levers: gt_local with one setting changed per arm (SWEEP_LEVERS)
  python -m benchmarks.experiments.time_to_success --arms gt_local latest_pose --variant tuned='learner.gamma=0.95'
      # each arm beside itself with the variant's settings, seeds interleaved
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.record import ROOT, command_line

os.environ.setdefault("MUJOCO_GL", "egl")

from deploy.experiment import EvalSpec, Runner, RunSpec, Spec, run_status
from deploy.report import load_run, mean_se, pick_eval
from protocol.metrics_csv import read_metrics

THRESHOLD = 0.5
SUCCESS = "recent_success_rate"  # both pads, last 100 episodes: what the learner logs and the report plots
BASE_CONFIG = ROOT / "deploy/configs/cpu_learn.toml"
LOAD_RECORD = "harness_run.json"
G_DINO_MS = 120.0  # G.DINO-T unbatched on a GPU: about 8 images/s (Liu et al. 2023, GroundingDINO)


def detector(latency_ms: float, exact: bool = True) -> list[str]:
    """Noisy-oracle settings: its latency per backend call, and every error off when ``exact``.

    At 120 ms and exact these are deploy/configs/slow_detector.toml's (where the figure's
    source is named); the arms keep cpu_learn.toml as their one base so gt_local shares it.
    """
    # max_wait_ms 5: the batching the measured runs had (the default then; it is 20 with gather since).
    sets = ["detector.backend='noisy_oracle'", f"detector.latency_ms={latency_ms:g}", "detector.latency_per_image_ms=0",
            "detector.max_wait_ms=5"]
    if exact:
        sets += ["detector.miss_prob=0", "detector.confusion_prob_per_distractor=0", "detector.jitter_frac=0"]
    return sets


@dataclass
class Arm:
    what: str
    overrides: list[str]
    stack: str = "gcrl"  # or "sb3": baselines/sb3_ppo.py


TIME_ARMS = {
    "sb3_sync": Arm("stable-baselines3 PPO, SubprocVecEnv x 8, every step waits for its mask (the paper's stack)",
                    ["actors.mask_sync='block'", *detector(G_DINO_MS)], stack="sb3"),
    "block": Arm("gcrl, mask_sync block (an actor's envs ask together, then wait)",
                 ["actors.mask_sync='block'", *detector(G_DINO_MS)]),
    "latest": Arm("gcrl, mask_sync latest (newest mask, never waits)",
                  ["actors.mask_sync='latest'", *detector(G_DINO_MS)]),
    "latest_tracking": Arm("gcrl, latest + optical-flow tracking between replies (mask_tracking lk)",
                           ["actors.mask_sync='latest'", "actors.mask_tracking='lk'", *detector(G_DINO_MS)]),
    "latest_pose": Arm("gcrl, latest + the box moved with the camera's pose between replies (mask_tracking pose)",
                       ["actors.mask_sync='latest'", "actors.mask_tracking='pose'", *detector(G_DINO_MS)]),
    "bounded": Arm("gcrl, mask_sync bounded, max_mask_age 4",
                   ["actors.mask_sync='bounded'", "actors.max_mask_age=4", *detector(G_DINO_MS)]),
    "gt_local": Arm("gcrl, ground truth in the actors, no detector (the ceiling)", ["actors.mask_sync='gt_local'"]),
    # Not run unless named with --arms: the detector arm's path without its delay, the question
    # between gt_local and latest_pose (issue 34: which of the two differences learns sooner).
    "latest_pose_0ms": Arm("gcrl, latest_pose with exact masks at 0 ms (the service's path, no delay)",
                           ["actors.mask_sync='latest'", "actors.mask_tracking='pose'", *detector(0)]),
    # Which part of the detector arm's mask learns sooner (issue 34): gt_local given, in the env,
    # the late pose-carried box alone (17 steps: a mean age near the 120 ms arm's 23), or noise alone.
    "gt_late_pose": Arm("gcrl, ground truth in the actors, shown as a 17-step-late detector's box carried with the pose",
                        ["actors.mask_sync='gt_local'", "env.gt_mask_delay_steps=17"]),
    # The same late box held in its own frame's pixels (no carry): lateness without the plane's shape.
    "gt_late_held": Arm("gcrl, ground truth in the actors, shown as a 17-step-late detector's box held where it was seen",
                        ["actors.mask_sync='gt_local'", "env.gt_mask_delay_steps=17", "env.gt_mask_late_tracking='off'"]),
    "gt_jitter": Arm("gcrl, ground truth in the actors, each box edge moved by noise of 0.1 its side every step",
                     ["actors.mask_sync='gt_local'", "env.gt_box_jitter_frac=0.1"]),
    # Every geom drawn, as before frames left out the geoms out of view (the same pixels): the
    # two default arms' minutes with and without it, at one commit.
    "gt_local_unculled": Arm("gt_local with every geom drawn (env.cull_out_of_view false)",
                             ["actors.mask_sync='gt_local'", "env.cull_out_of_view=false"]),
    "latest_pose_unculled": Arm("latest_pose with every geom drawn (env.cull_out_of_view false)",
                                ["actors.mask_sync='latest'", "actors.mask_tracking='pose'", *detector(G_DINO_MS),
                                 "env.cull_out_of_view=false"]),
}
NAMED_ONLY = {"latest_pose_0ms", "gt_late_pose", "gt_late_held", "gt_jitter", "gt_local_unculled", "latest_pose_unculled"}
# The sweep of PPO's levers (issue 34): gt_local with one setting changed each; run with
# --arms gt_local sweep_... (not run unless named).
SWEEP_LEVERS = {
    "sweep_std_1": ("initial action std 1 (log_std_init 0, cpu_learn.toml's own)",
                    ["learner.log_std_init=0"]),
    "sweep_std_0.6": ("initial action std 0.6 (log_std_init -0.5)", ["learner.log_std_init=-0.5"]),
    "sweep_std_0.37": ("initial action std 0.37 (log_std_init -1)", ["learner.log_std_init=-1.0"]),
    "sweep_no_entropy": ("no entropy bonus (entropy_coef 0)", ["learner.entropy_coef=0"]),
    "sweep_shift": ("random shift of camera and mask together, 3 px (DrQ)", ["learner.random_shift_px=3"]),
    "sweep_rollout_2048": ("2048 steps an update (half), same minibatch and epochs",
                           ["learner.steps_per_update=2048"]),
    "sweep_gamma_0.95": ("gamma 0.95", ["learner.gamma=0.95"]),
    "sweep_hidden_128": ("heads of 128 units (faster forward and update)", ["learner.hidden=128"]),
    "sweep_lr_6e-4": ("learning rate 6e-4", ["learner.learning_rate=6e-4"]),
    "sweep_epochs_8": ("8 epochs an update", ["learner.epochs=8"]),
}
TIME_ARMS.update({name: Arm(f"gt_local, {what}", [*TIME_ARMS["gt_local"].overrides, *sets])
                  for name, (what, sets) in SWEEP_LEVERS.items()})
STALENESS_ARMS = {
    "exact_0ms": Arm("exact masks, 0 ms", ["actors.mask_sync='latest'", *detector(0)]),
    "exact_30ms": Arm("exact masks, 30 ms", ["actors.mask_sync='latest'", *detector(30)]),
    "exact_120ms": Arm("exact masks, 120 ms", ["actors.mask_sync='latest'", *detector(G_DINO_MS)]),
    "noisy_0ms": Arm("noisy oracle (default errors), 0 ms", ["actors.mask_sync='latest'", *detector(0, exact=False)]),
    "noisy_120ms": Arm("noisy oracle (default errors), 120 ms",
                       ["actors.mask_sync='latest'", *detector(G_DINO_MS, exact=False)]),
    "gt_local": TIME_ARMS["gt_local"],
    # Not run unless named with --arms:
    "bounded_120ms": Arm("exact masks, 120 ms, bounded (max_mask_age 4)",
                         ["actors.mask_sync='bounded'", "actors.max_mask_age=4", *detector(G_DINO_MS)]),
    "tracking_120ms": Arm("exact masks, 120 ms, latest + tracking (lk)",
                          ["actors.mask_sync='latest'", "actors.mask_tracking='lk'", *detector(G_DINO_MS)]),
    "pose_120ms": Arm("exact masks, 120 ms, latest + the box moved by the camera's pose",
                      ["actors.mask_sync='latest'", "actors.mask_tracking='pose'", *detector(G_DINO_MS)]),
}
DEFAULT_ARMS = {"time": [name for name in TIME_ARMS if name not in SWEEP_LEVERS and name not in NAMED_ONLY],
                "staleness": ["exact_0ms", "exact_30ms", "exact_120ms", "noisy_0ms", "noisy_120ms", "gt_local"]}
COMMON = ["archive.enabled=false", "learner.checkpoint_interval_s=60"]


# --- the plan ------------------------------------------------------------------------------
@dataclass
class Plan:
    table: str
    arms: dict[str, Arm]
    seeds: list[int]
    work_dir: Path
    base_config: Path
    budget: dict[str, Any]
    extra: list[str] = field(default_factory=list)
    eval_episodes: int = 30

    def budget_sets(self) -> list[str]:
        if self.table == "time":
            # Time is the cap; the step budget only has to be out of reach.
            return [f"run.time_budget_s={self.budget['minutes'] * 60:g}", "run.total_steps=1000000000"]
        return [f"run.total_steps={self.budget['steps']}", "run.time_budget_s=0"]

    def spec(self) -> Spec:
        runs = []
        evals = [EvalSpec(objects="train", n_objects=1, episodes=self.eval_episodes),
                 EvalSpec(objects="ood", n_objects=1, episodes=self.eval_episodes)] if self.table == "staleness" else []
        for seed in self.seeds:  # seeds outermost: a measurement cut short still has every arm
            for name, arm in self.arms.items():
                run_name = f"{name}-s{seed}"
                run_dir = self.work_dir / run_name
                overrides = [*COMMON, *self.budget_sets(), *arm.overrides, *self.extra, f"run.seed={seed}",
                             f"run.id={json.dumps(f'{self.table}-{run_name}')}", f"run.dir={json.dumps(str(run_dir))}"]
                runs.append(RunSpec(run_name, name, seed, name, run_dir, overrides,
                                    evals if arm.stack == "gcrl" else []))
        return Spec(f"{self.table}_harness", self.base_config, self.work_dir, 1, runs)

    def identity(self) -> dict[str, Any]:
        return {"table": self.table, "budget": self.budget, "extra_overrides": self.extra,
                "eval_episodes": self.eval_episodes}


def check_work_dir(plan: Plan) -> None:
    """One work dir holds one measurement: a different budget would mix runs of both."""
    path = plan.work_dir / "harness.json"
    if path.is_file():
        before = json.loads(path.read_text())
        if before != plan.identity():
            raise SystemExit(f"{plan.work_dir} holds a measurement with other settings ({before}); "
                             f"give a fresh --work-dir, or the same settings to continue it")
    plan.work_dir.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(plan.identity(), indent=1))


class HarnessRunner(Runner):
    """The experiment runner, with SB3 runs and each run's start/end load average and time."""

    def __init__(self, spec: Spec, arms: dict[str, Arm]) -> None:
        super().__init__(spec)
        self.arms = arms

    def _job(self, run: RunSpec) -> None:
        if run_status(run) != "done" and not self.stopping.is_set():
            record = {"start_unix": time.time(), "load_start": list(os.getloadavg()),
                      "git_commit": git("rev-parse", "HEAD"),
                      "git_dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}
            (run.run_dir).mkdir(parents=True, exist_ok=True)
            (run.run_dir / LOAD_RECORD).write_text(json.dumps(record))
        if self.arms[run.mode].stack == "sb3":
            self._sb3_job(run)
        else:
            super()._job(run)

    def _write_mark(self, run: RunSpec, content: dict[str, Any]) -> None:  # type: ignore[override]
        # The runner writes the mark with train_seconds right after training: the run's end.
        record_path = run.run_dir / LOAD_RECORD
        if "train_seconds" in content and record_path.is_file():
            record = json.loads(record_path.read_text())
            if "end_unix" not in record or record["end_unix"] < record["start_unix"]:
                record.update(end_unix=time.time(), load_end=list(os.getloadavg()))
                record_path.write_text(json.dumps(record))
        Runner._write_mark(run, content)

    def _sb3_job(self, run: RunSpec) -> None:
        if run_status(run) == "done" or self.stopping.is_set():
            return
        self.say(f"{run.name}: starting training (stable-baselines3)")
        cmd = [sys.executable, "-m", "baselines.sb3_ppo", str(self.spec.base_config), "--fresh"]
        for override in run.overrides:
            cmd += ["--set", override]
        started = time.monotonic()
        code = self._call(cmd, run.run_dir / "launch.log")
        seconds = time.monotonic() - started
        previous = self._mark(run)
        self._write_mark(run, {**previous, "finished": code == 0,
                               "train_seconds": previous.get("train_seconds", 0.0) + seconds})
        if code != 0 and not self.stopping.is_set():
            self.failures.append(f"{run.name}: SB3 exited {code} (see {run.run_dir / 'launch.log'})")
            self.say(self.failures[-1])
        elif code == 0:
            self.say(f"{run.name}: trained in {seconds:.0f} s")


# --- figures from metrics.csv ------------------------------------------------------------------
def finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value)


def first_crossing(rows: list[dict[str, float]], threshold: float = THRESHOLD, key: str = SUCCESS
                   ) -> dict[str, float] | None:
    """The first logged row whose ``key`` reaches ``threshold``: {wall_s, env_steps}, or None."""
    for row in rows:
        if finite(row.get(key)) and row[key] >= threshold:
            return {"wall_s": row["wall_s"], "env_steps": row["env_steps"]}
    return None


def value_at(rows: list[dict[str, float]], x_key: str, x: float, key: str = SUCCESS) -> float:
    """``key`` as last logged at or before ``x`` (of ``x_key``); NaN before the first value."""
    value = math.nan
    for row in rows:
        if finite(row.get(x_key)) and row[x_key] <= x + 1e-9 and finite(row.get(key)):
            value = row[key]
    return value


def run_figures(rows: list[dict[str, float]], budget_s: float | None) -> dict[str, Any]:
    """What one run's metrics.csv says: steps, time, rate, time to 0.5, success at the budget, mask age."""
    if not rows:
        return {"rows": 0}
    last = rows[-1]
    crossing = first_crossing(rows)
    ages = [r["mask_age_mean"] for r in rows if finite(r.get("mask_age_mean"))]
    maxima = [r["mask_age_max"] for r in rows if finite(r.get("mask_age_max"))]
    finals = [r[SUCCESS] for r in rows if finite(r.get(SUCCESS))]
    return {
        "rows": len(rows),
        "env_steps": last["env_steps"],
        "wall_s": last["wall_s"],
        "steps_per_s": last["env_steps"] / last["wall_s"] if last["wall_s"] > 0 else math.nan,
        "minutes_to_half": crossing["wall_s"] / 60 if crossing else None,
        "steps_to_half": crossing["env_steps"] if crossing else None,
        "success_at_budget": value_at(rows, "wall_s", budget_s) if budget_s else (finals[-1] if finals else math.nan),
        "final_success": finals[-1] if finals else math.nan,
        "final_touched": value_at(rows, "env_steps", last["env_steps"], "recent_touched_rate"),
        "mask_age_mean": float(np.mean(ages)) if ages else math.nan,
        "mask_age_max": float(np.max(maxima)) if maxima else math.nan,
    }


def estimate_minutes(figures: dict[str, Any], reference_steps: float | None) -> dict[str, Any]:
    """Time to 0.5: measured if reached; else, for a run that stopped short of the steps gt_local
    needed (``reference_steps``), those steps at this run's steps/s; else none (it had them)."""
    if figures.get("minutes_to_half") is not None:
        return {"minutes": figures["minutes_to_half"], "how": "measured"}
    if reference_steps is None or not finite(figures.get("steps_per_s")) or figures["steps_per_s"] <= 0:
        return {"minutes": None, "how": "not reached; no estimate (gt_local did not reach 0.5 to scale from)"}
    if figures["env_steps"] >= reference_steps:
        # It had the steps gt_local needed and did not get there: it learns less per step, and
        # scaling gt_local's steps by its rate would claim what the run itself refutes.
        return {"minutes": None, "how": f"not reached in {figures['env_steps']:.0f} steps, though gt_local "
                f"reached 0.5 in {reference_steps:.0f}: no estimate (it learns less per step)"}
    return {"minutes": reference_steps / figures["steps_per_s"] / 60,
            "how": f"estimate: {reference_steps:.0f} steps (gt_local's to 0.5) / {figures['steps_per_s']:.1f} steps/s"}


def summarise(plan: Plan, out: Path) -> dict[str, Any]:
    """Read every run of the plan, write report.json, README.md, the plots and the metrics copies."""
    budget_s = plan.budget["minutes"] * 60 if plan.table == "time" else None
    runs: dict[str, dict[int, dict[str, Any]]] = {name: {} for name in plan.arms}
    (out / "runs").mkdir(parents=True, exist_ok=True)
    for run in plan.spec().runs:
        rows = read_metrics(run.run_dir / "metrics.csv")
        if not rows:
            continue
        entry: dict[str, Any] = {"run": run.name, "run_dir": str(run.run_dir), "metrics": f"runs/{run.name}/metrics.csv",
                                 **run_figures(rows, budget_s)}
        record = run.run_dir / LOAD_RECORD
        if record.is_file():
            entry["machine"] = json.loads(record.read_text())
        mark = run.run_dir / "experiment_run.json"
        mark_data = json.loads(mark.read_text()) if mark.is_file() else {}
        entry["finished"] = bool(mark_data.get("finished"))
        # The whole process's time, start-up and shutdown included (wall_s is the training clock).
        entry["run_seconds"] = mark_data.get("train_seconds")
        copy = out / "runs" / run.name
        copy.mkdir(parents=True, exist_ok=True)
        for name in ("metrics.csv", "config.toml", "experiment_run.json", LOAD_RECORD, "sb3_run.json"):
            if (run.run_dir / name).is_file():
                shutil.copyfile(run.run_dir / name, copy / name)
        if plan.table == "staleness":
            entry["evals"] = eval_figures(run.run_dir, copy)
        entry["_rows"] = rows
        runs[run.mode][run.seed] = entry

    reference = [e["steps_to_half"] for e in runs.get("gt_local", {}).values() if e.get("steps_to_half") is not None]
    reference_steps = float(np.mean(reference)) if reference else None
    arms: dict[str, Any] = {}
    for name, seeds in runs.items():
        for entry in seeds.values():
            entry["time_to_half"] = estimate_minutes(entry, reference_steps)
        arms[name] = aggregate_arm(plan, name, seeds)
    for arm in arms.values():
        ratio_columns(arm, arms, runs)
    curves = {name: {seed: e.pop("_rows") for seed, e in seeds.items()} for name, seeds in runs.items()}
    plot(curves, plan, out)
    trained_at = sorted({e.get("machine", {}).get("git_commit", "not recorded")
                         for seeds in runs.values() for e in seeds.values()})
    report = {
        "table": plan.table, "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "trained_at_commits": trained_at,
        "git_commit": git("rev-parse", "HEAD"), "git_dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "load_average_now": list(os.getloadavg())},
        "command": command_line(module=__spec__.name), "base_config": str(plan.base_config), "budget": plan.budget,
        "extra_overrides": plan.extra, "threshold": THRESHOLD, "success_column": SUCCESS,
        "gt_local_steps_to_half": reference_steps,
        "arms": {name: {"what": plan.arms[name].what, "stack": plan.arms[name].stack,
                        "overrides": plan.arms[name].overrides, **arms[name],
                        "seeds": {str(s): e for s, e in sorted(runs[name].items())}} for name in plan.arms},
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    (out / "README.md").write_text(readme(report))
    return report


def eval_figures(run_dir: Path, copy: Path) -> dict[str, Any]:
    """In / out of distribution evaluation success of one run (copied beside its metrics)."""
    run = load_run(run_dir)
    figures = {}
    for objects in ("train", "ood"):
        found = pick_eval(run, objects, None, None)
        if found is None:
            continue
        figures[objects] = {"success": found["success"]["rate"], "touched": found["touched"]["rate"],
                            "episodes": found.get("episodes"), "mask_source": found.get("mask_source"),
                            "mask_timing": {k: found[k] for k in ("mask_sync", "mask_timing") if k in found}}
    for result in run_dir.glob("eval/*/result.json"):
        target = copy / "eval" / result.parent.name
        target.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(result, target / "result.json")
    return figures


def aggregate_arm(plan: Plan, name: str, seeds: dict[int, dict[str, Any]]) -> dict[str, Any]:
    entries = list(seeds.values())

    def stat(key: str) -> dict[str, float]:
        mean, se, n = mean_se([e.get(key) for e in entries if e.get(key) is not None])
        return {"mean": mean, "se": se, "n": n}

    arm: dict[str, Any] = {"seeds_run": len(entries), "seeds_planned": len(plan.seeds)}
    for key in ("env_steps", "wall_s", "steps_per_s", "success_at_budget", "final_success", "final_touched",
                "mask_age_mean", "mask_age_max"):
        arm[key] = stat(key)
    steps = [e["steps_to_half"] for e in entries if e.get("steps_to_half") is not None]
    arm["steps_to_half"] = {"mean": float(np.mean(steps)) if steps else None,
                            "se": mean_se(steps)[1] if steps else None, "seeds_reached": len(steps)}
    times = [e["time_to_half"] for e in entries]
    known = [t["minutes"] for t in times if t["minutes"] is not None]
    measured = sum(t["how"] == "measured" for t in times)
    arm["minutes_to_half"] = {
        "mean": float(np.mean(known)) if known else None,
        "se": mean_se(known)[1] if known else None,
        "seeds_measured": measured, "seeds_estimated": len(known) - measured, "seeds_unknown": len(times) - len(known),
        "how": ("measured" if known and measured == len(times) else
                "estimate" if known and measured == 0 and len(known) == len(times) else
                "mixed: measured and estimated seeds" if known and len(known) == len(times) else
                "incomplete" if known else "unknown"),
    }
    if plan.table == "staleness":
        for objects in ("train", "ood"):
            for criterion in ("success", "touched"):
                mean, se, n = mean_se([e.get("evals", {}).get(objects, {}).get(criterion) for e in entries])
                arm[f"eval_{objects}_{criterion}"] = {"mean": mean, "se": se, "n": n}
    return arm


def ratio_columns(arm: dict[str, Any], arms: dict[str, Any], runs: dict[str, dict[int, dict[str, Any]]]) -> None:
    """SB3's time / this arm's and this arm's / gt_local's (mean minutes); gt_local at this arm's steps."""
    mine = arm["minutes_to_half"]["mean"]
    for other, key in (("sb3_sync", "sb3_time_over_this"), ("gt_local", "this_time_over_gt_local")):
        theirs = arms.get(other, {}).get("minutes_to_half", {}).get("mean")
        if mine and theirs:
            arm[key] = theirs / mine if other == "sb3_sync" else mine / theirs
    gt_rows = [e["_rows"] for e in runs.get("gt_local", {}).values()]
    steps = arm["env_steps"]["mean"]
    if gt_rows and finite(steps):
        values = [value_at(rows, "env_steps", steps) for rows in gt_rows]
        values = [v for v in values if finite(v)]
        if values:
            arm["gt_local_success_at_these_steps"] = float(np.mean(values))


def git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


# --- the report's text and plots ------------------------------------------------------------------
def fmt(value: Any, digits: int = 2) -> str:
    return f"{value:.{digits}f}" if finite(value) else "-"


def pm(stat: dict[str, float], digits: int = 2) -> str:
    if not finite(stat.get("mean")):
        return "-"
    return f"{stat['mean']:.{digits}f}" + (f" ± {stat['se']:.{digits}f}" if finite(stat.get("se")) else "")


def time_cell(arm: dict[str, Any]) -> str:
    t = arm["minutes_to_half"]
    if not arm["seeds_run"]:
        return "no run logged an update"
    if t["mean"] is None:
        return "not reached (no estimate)"
    text = f"{t['mean']:.1f}"
    if t["how"] == "measured":
        return text
    return f"**{text} (estimate{'' if t['how'] == 'estimate' else ', ' + t['how']})**"


def steps_cell(arm: dict[str, Any]) -> str:
    reached = arm.get("steps_to_half", {})
    if not reached.get("seeds_reached"):
        return "not reached"
    se = reached["se"]
    return (f"{reached['mean']:.0f}" + (f" ± {se:.0f}" if finite(se) else "") +
            f" ({reached['seeds_reached']} of {arm['seeds_run']})")


def readme(report: dict[str, Any]) -> str:
    arms = report["arms"]
    lines = [f"# Learning through a slow detector: {'time to success' if report['table'] == 'time' else 'what staleness costs'}",
             "", f"Made by `{report['command']}` on {report['date']} at commit `{report['git_commit'][:10]}`"
             f"{' (with uncommitted changes)' if report['git_dirty'] else ''}, {report['machine']['cpu_count']} CPUs; "
             f"runs trained at commit(s) {', '.join(f'`{c[:10]}`' if c != 'not recorded' else c for c in report.get('trained_at_commits', []))} "
             "(each run's own record, `harness_run.json`; 'not recorded' before the harness kept it); "
             f"base config `{Path(report['base_config']).name}`" +
             (f", extra overrides `{' '.join(report['extra_overrides'])}`" if report["extra_overrides"] else "") + ".",
             "Every number is read from the `metrics.csv` files in `runs/` (one per run); `report.json` has them all, "
             "per seed, with each run's load average at its start and end.", ""]
    if report["table"] == "time":
        minutes = report["budget"]["minutes"]
        step_cap = next((int(float(o.split("=", 1)[1])) for o in report["extra_overrides"]
                         if o.startswith("run.total_steps=")), None)
        budget_text = f"{minutes:g} minutes of wall-clock time" + (f" or {step_cap} env steps, whichever comes first"
                                                                   if step_cap else "")
        at_end = f"{step_cap} steps or {minutes:g} min" if step_cap else f"{minutes:g} min"
        lines += [f"Each run: {budget_text}. Success: both pads, last 100 training episodes "
                  f"(`{SUCCESS}`). Time to {THRESHOLD}: minutes of the run's clock at the first update whose success "
                  f"reached {THRESHOLD}. The clock is each stack's training clock (gcrl: the learner's, from when it is "
                  "ready to train; SB3: from when its env processes are spawned); the whole run, start-up included, "
                  "is in the per-seed table.", "",
                  "| arm | minutes to 0.5 | env steps to 0.5 | SB3 time / arm's | arm's / gt_local's | success at "
                  f"{at_end} | env steps | steps/s | mean mask age (steps) | gt_local's success at the arm's steps | seeds |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for name, arm in arms.items():
            lines.append(f"| {name} | {time_cell(arm)} | {steps_cell(arm)} | {fmt(arm.get('sb3_time_over_this'), 1)} | "
                         f"{fmt(arm.get('this_time_over_gt_local'), 2)} | {pm(arm['success_at_budget'])} | "
                         f"{pm(arm['env_steps'], 0)} | {pm(arm['steps_per_s'], 1)} | {pm(arm['mask_age_mean'], 1)} | "
                         f"{fmt(arm.get('gt_local_success_at_these_steps'))} | {arm['seeds_run']} of {arm['seeds_planned']} |")
        reference = report["gt_local_steps_to_half"]
        lines += ["", "**Estimates** (bold): a seed that did not reach 0.5 within its budget is given "
                  f"(env steps gt_local needed to reach 0.5, mean over its seeds: "
                  f"{f'{reference:.0f}' if reference else 'n/a'}) / (that seed's steps/s over its run), only when it stopped short of those steps. It assumes the "
                  "arm learns per step as gt_local does, which staleness may not allow (compare its success with "
                  "gt_local's at its steps): a seed that had those steps and did not reach 0.5 gets no estimate. The staleness table "
                  "(`--table staleness`) and `success_vs_steps.png` show whether it does. Ratios use the means as shown.",
                  "", "Per seed:", "",
                  "| arm | seed | minutes to 0.5 | how | env steps to 0.5 | success at budget | env steps | steps/s | "
                  "mask age mean / max | training clock / whole run (min) | load avg start -> end |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for name, arm in arms.items():
            for seed, e in arm["seeds"].items():
                t = e["time_to_half"]
                load = e.get("machine", {})
                load_text = (f"{load['load_start'][0]:.1f} -> {load['load_end'][0]:.1f}"
                             if "load_start" in load and "load_end" in load else "-")
                reached = e.get("steps_to_half")
                lines.append(f"| {name} | {seed} | {fmt(t['minutes'], 1)} | {t['how']} | "
                             f"{f'{reached:.0f}' if reached is not None else '-'} | {fmt(e['success_at_budget'])} | "
                             f"{e['env_steps']:.0f} | {fmt(e['steps_per_s'], 1)} | {fmt(e['mask_age_mean'], 1)} / "
                             f"{fmt(e['mask_age_max'], 0)} | {e['wall_s'] / 60:.1f} / "
                             f"{fmt((e.get('run_seconds') or math.nan) / 60, 1)} | {load_text} |")
    else:
        lines += [f"Each run: {report['budget']['steps']} env steps (no time cap). Evaluations: `gcrl eval`, one object "
                  "on the table, with the masks and mask timing the run trained with; success = both pads, touched = "
                  "one pad; mean ± standard error over seeds.", "",
                  "| arm | in distribution: success | touched | out of distribution: success | touched | "
                  "training success (last 100) | mean mask age (steps) | env steps | steps/s | seeds |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for name, arm in arms.items():
            lines.append(f"| {name} ({arm['what']}) | {pm(arm['eval_train_success'])} | {pm(arm['eval_train_touched'])} | "
                         f"{pm(arm['eval_ood_success'])} | {pm(arm['eval_ood_touched'])} | {pm(arm['final_success'])} | "
                         f"{pm(arm['mask_age_mean'], 1)} | {pm(arm['env_steps'], 0)} | {pm(arm['steps_per_s'], 1)} | "
                         f"{arm['seeds_run']} of {arm['seeds_planned']} |")
    lines += ["", "Arms:", ""] + [f"- `{name}`: {arm['what']} (`{' '.join(arm['overrides'])}`)" for name, arm in arms.items()]
    lines += ["", "![success against wall-clock minutes](success_vs_minutes.png)", "",
              "![success against env steps](success_vs_steps.png)", ""]
    return "\n".join(lines)


def plot(curves: dict[str, dict[int, list[dict[str, float]]]], plan: Plan, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    for x_key, scale, label, name in (("wall_s", 1 / 60, "wall-clock minutes", "success_vs_minutes.png"),
                                      ("env_steps", 1.0, "env steps trained", "success_vs_steps.png")):
        figure, ax = plt.subplots(figsize=(9, 5.5))
        for i, (arm, seeds) in enumerate(curves.items()):
            colour = f"C{i}"
            series = []
            for rows in seeds.values():
                points = [(r[x_key] * scale, r[SUCCESS]) for r in rows if finite(r.get(SUCCESS)) and finite(r.get(x_key))]
                if points:
                    x, y = np.array(points).T
                    series.append((x, y))
                    ax.plot(x, y, color=colour, alpha=0.35, linewidth=0.8)
            if not series:
                continue
            grid = np.linspace(max(x.min() for x, _ in series), min(x.max() for x, _ in series), 200)
            if len(series) > 1 and grid[-1] > grid[0]:
                ax.plot(grid, np.mean([np.interp(grid, x, y) for x, y in series], axis=0), color=colour,
                        linewidth=2.2, label=f"{arm} (mean of {len(series)} seeds)")
            else:
                ax.plot(*series[0], color=colour, linewidth=2.2, label=f"{arm} ({len(series)} seed)")
        ax.axhline(THRESHOLD, color="grey", linestyle="--", linewidth=0.8)
        ax.set_xlabel(label)
        ax.set_ylabel("success rate, both pads (last 100 episodes)")
        if x_key == "env_steps":
            ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.set_title(f"cpu_learn, {'equal time' if plan.table == 'time' else 'equal steps'}: seeds thin, mean thick")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="upper left")
        figure.tight_layout()
        figure.savefig(out / name, dpi=100)
        plt.close(figure)


# --- the command -------------------------------------------------------------------------------------
def make_plan(args: argparse.Namespace) -> Plan:
    registry = TIME_ARMS if args.table == "time" else STALENESS_ARMS
    names = args.arms or DEFAULT_ARMS[args.table]
    unknown = [n for n in names if n not in registry]
    if unknown:
        raise SystemExit(f"unknown arm(s) {unknown} for --table {args.table}; choose from {', '.join(registry)}")
    arms = {n: registry[n] for n in names}
    for variant in args.variants:
        label, _, overrides = variant.partition("=")
        if not label or not overrides.strip():
            raise SystemExit(f"--variant {variant!r}: give NAME='KEY=VALUE KEY=VALUE ...'")
        for name in names:
            base = registry[name]
            arms[f"{name}+{label}"] = Arm(f"{base.what}; {label}: {overrides.strip()}",
                                          [*base.overrides, *overrides.split()], base.stack)
    budget = {"minutes": args.minutes} if args.table == "time" else {"steps": args.steps}
    work_dir = Path(args.work_dir or f"experiments/{'time_to_success' if args.table == 'time' else 'staleness'}")
    return Plan(args.table, arms, list(args.seeds), work_dir, Path(args.base_config),
                budget, list(args.overrides), args.eval_episodes)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--table", choices=["time", "staleness"], default="time",
                        help="time: equal wall-clock minutes per run; staleness: equal env steps, then evaluations")
    parser.add_argument("--minutes", type=float, default=15.0, help="wall-clock minutes per run (--table time)")
    parser.add_argument("--steps", type=int, default=150_000, help="env steps per run (--table staleness)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--arms", nargs="+", default=None, help="arms to run (default: the table's; see the doc)")
    parser.add_argument("--out", default=None, help="report directory (default results/time_to_success or "
                        "results/staleness)")
    parser.add_argument("--work-dir", default=None, help="run directories (default experiments/<table name>)")
    parser.add_argument("--base-config", default=str(BASE_CONFIG))
    parser.add_argument("--eval-episodes", type=int, default=30, help="episodes per evaluation (--table staleness)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="one more override for every arm, applied last (e.g. env.image_size=40)")
    parser.add_argument("--variant", dest="variants", action="append", default=[], metavar="NAME='KEY=VALUE ...'",
                        help="beside every arm, the same arm with these overrides too, named <arm>+NAME (a setting "
                        "run beside the default, seeds interleaved); repeatable")
    parser.add_argument("--report-only", action="store_true", help="train nothing; report what the work dir holds")
    parser.add_argument("--dry-run", action="store_true", help="print the runs and their overrides; run nothing")
    parser.add_argument("--json", dest="json_path", default=None, help="also write report.json here")
    args = parser.parse_args(argv)
    plan = make_plan(args)
    out = Path(args.out or f"results/{'time_to_success' if plan.table == 'time' else 'staleness'}")
    spec = plan.spec()
    if args.dry_run:
        for run in spec.runs:
            print(f"{run.name} [{run_status(run)}] ({plan.arms[run.mode].stack}): {' '.join(run.overrides)}")
        return 0
    code = 0
    if not args.report_only:
        check_work_dir(plan)
        per_run = plan.budget.get("minutes", 0) * 60
        print(f"{len(spec.runs)} runs ({len(plan.arms)} arms x {len(plan.seeds)} seeds) into {plan.work_dir}"
              + (f", about {len(spec.runs) * (per_run + 45) / 60:.0f} minutes" if per_run else ""), flush=True)
        code = HarnessRunner(spec, plan.arms).run_all(1)
    report = summarise(plan, out)
    print((out / "README.md").read_text())
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(report, indent=1, default=float))
    print(f"wrote {out}/report.json, README.md, success_vs_minutes.png, success_vs_steps.png, runs/*/metrics.csv")
    return code


if __name__ == "__main__":
    sys.exit(main())

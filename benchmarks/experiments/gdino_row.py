"""The paper's G.DINO row on the three-object task: training through a detector that is slow and wrong.

The paper's policies trained and evaluated with G.DINO masks reach 0.21 in distribution and
0.28 / 0.22 / 0.24 out of distribution (1 / 2 / 3 objects); its ground-truth-trained
policies, evaluated with G.DINO, 0.90; 0.82 / 0.79 / 0.67. Here every arm trains
``cpu_learn.toml``'s task with three objects on the table (five training objects,
48 px, end-effector control), one run per arm and seed, seeds outermost (seed 0 of
every arm, then seed 1, ...), all from one commit, the MCAP archive off:

- ``gt_local``: ground-truth masks in the actors, no detector;
- ``pose``: the calibrated G.DINO error model (``deploy/configs/gdino_errors.toml``'s
  ``[detector]``) at 120 ms a backend call, ``mask_sync = "latest"``, the box moved with the
  camera's pose between replies (``mask_tracking = "pose"``);
- ``fused``: the same with ``mask_tracking = "fused"`` (``actors/masks/fusion.py``);
- ``sb3_sync``: the paper's loop on the same detector: stable-baselines3 PPO over 8
  ``SubprocVecEnv`` envs, every step waiting for its mask; it gets a wall-clock budget
  (``--sb3-minutes``), since at its rate the step budget would take hours.

The gcrl arms get the same env-step budget (``--steps``). Each gcrl policy is then
evaluated (``gcrl eval``, ``--eval-episodes`` stochastic episodes, 2 actors) in
distribution with 3 objects and out of distribution with 1, 2 and 3, three ways: with
ground-truth masks; with the calibrated detector's masks as they come (the paper's
Table 2 protocol); and with the same masks fused. Every detector evaluation has the same
mask timing: ``mask_sync = "block"`` (each step waits for this frame's mask; latency 0).

Output (``--out``): ``report.json`` (every figure per seed, each run's load average at
its start and end, its policy lag, the date and commit), ``README.md`` (the tables beside
the paper's), ``success_vs_steps.png`` and ``success_vs_minutes.png``, and
``runs/<run>/`` (config, metrics.csv, every evaluation's result.json) behind each number.
``tests/test_committed_reports.py`` rebuilds the README from those files.

    python -m benchmarks.experiments.gdino_row --steps 250000 --seeds 0 1 2 --out results/gdino_row
    python -m benchmarks.experiments.gdino_row ... --report-only     # the report again, from the work dir
    python -m benchmarks.experiments.gdino_row --rebuild results/gdino_row   # the report from its committed raw files
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.record import ROOT, command_line

os.environ.setdefault("MUJOCO_GL", "egl")

from benchmarks.experiments.detector_error_model import detector_sets
from benchmarks.experiments.time_to_success import (
    LOAD_RECORD,
    Arm,
    HarnessRunner,
    finite,
    git,
    plot,
    run_figures,
    value_at,
)
from deploy.experiment import EvalSpec, RunSpec, Spec, run_status
from deploy.report import mean_se as report_mean_se
from protocol.metrics_csv import read_metrics

BASE_CONFIG = ROOT / "deploy/configs/cpu_learn.toml"
ERROR_MODEL = ROOT / "deploy/configs/gdino_errors.toml"
G_DINO_MS = 120.0  # G.DINO-T unbatched on a GPU: about 8 images/s (deploy/configs/slow_detector.toml names the source)
COMMON = ["env.n_objects=3", "archive.enabled=false", "learner.checkpoint_interval_s=60"]
CHECKPOINTS = (50_000, 100_000, 150_000, 200_000, 250_000)  # env steps at which every arm's training success is compared
EVAL_SETTINGS = (("train", 3), ("ood", 1), ("ood", 2), ("ood", 3))
EVAL_WAYS = ("gt", "raw", "fused")  # ground truth; the calibrated detector as it comes; the same fused
PAPER = {  # the paper's success rates (any pad on the goal), in distribution with 3 objects; out with 1 / 2 / 3
    "GT-trained, GT masks": {"train-n3": 0.89, "ood-n3": 0.90},
    "GT-trained, G.DINO masks": {"train-n3": 0.90, "ood-n1": 0.82, "ood-n2": 0.79, "ood-n3": 0.67},
    "G.DINO-trained, G.DINO masks": {"train-n3": 0.21, "ood-n1": 0.28, "ood-n2": 0.22, "ood-n3": 0.24},
}


def error_model() -> list[str]:
    """The calibrated G.DINO error model as overrides: gdino_errors.toml's [detector] values, read there."""
    return detector_sets(ERROR_MODEL)


def arms() -> dict[str, Arm]:
    slow_and_wrong = [*error_model(), f"detector.latency_ms={G_DINO_MS:g}", "detector.latency_per_image_ms=0"]
    return {
        "gt_local": Arm("ground-truth masks in the actors, no detector", ["actors.mask_sync='gt_local'"]),
        "pose": Arm("calibrated G.DINO errors, 120 ms, latest, box moved with the camera's pose",
                    ["actors.mask_sync='latest'", "actors.mask_tracking='pose'", *slow_and_wrong]),
        "fused": Arm("calibrated G.DINO errors, 120 ms, latest, replies fused into one estimate per episode",
                     ["actors.mask_sync='latest'", "actors.mask_tracking='fused'", *slow_and_wrong]),
        "sb3_sync": Arm("stable-baselines3 PPO, SubprocVecEnv x 8, every step waits for its mask (the paper's loop), "
                        "calibrated G.DINO errors, 120 ms", ["actors.mask_sync='block'", *slow_and_wrong], stack="sb3"),
    }


def evals(episodes: int) -> list[EvalSpec]:
    out = []
    for objects, n in EVAL_SETTINGS:
        out.append(EvalSpec(objects=objects, n_objects=n, mask_source="gt", episodes=episodes))
        out.append(EvalSpec(objects=objects, n_objects=n, mask_source="detector", episodes=episodes,
                            set=[*error_model(), "actors.mask_tracking='off'"], label="raw"))
        out.append(EvalSpec(objects=objects, n_objects=n, mask_source="detector", episodes=episodes,
                            set=[*error_model(), "actors.mask_tracking='fused'"], label="fused"))
    return out


def eval_tag(objects: str, n: int, way: str, episodes: int) -> str:
    source = "gt" if way == "gt" else "detector"
    return f"{objects}-n{n}-{source}-sto-{episodes}" + ("" if way == "gt" else f"-{way}")


def make_spec(steps: int, sb3_minutes: float, seeds: list[int], work_dir: Path, episodes: int,
              chosen: dict[str, Arm]) -> Spec:
    runs = []
    for seed in seeds:  # seeds outermost: a measurement cut short still has every arm
        for name, arm in chosen.items():
            if arm.stack == "sb3":
                budget = [f"run.time_budget_s={sb3_minutes * 60:g}", "run.total_steps=1000000000"]
            else:  # the step budget, and a time cap far past it so a stuck run cannot hold the rest
                budget = [f"run.total_steps={steps}", "run.time_budget_s=1500"]
            run_dir = work_dir / f"{name}-s{seed}"
            overrides = [*COMMON, *budget, *arm.overrides, f"run.seed={seed}",
                         f"run.id={json.dumps(f'gdino-{name}-s{seed}')}", f"run.dir={json.dumps(str(run_dir))}"]
            runs.append(RunSpec(f"{name}-s{seed}", name, seed, name, run_dir, overrides,
                                evals(episodes) if arm.stack == "gcrl" else []))
    return Spec("gdino_row", BASE_CONFIG, work_dir, 1, runs)


# --- the report: everything from the copied raw files -------------------------------------------
def copy_raw(spec: Spec, out: Path) -> None:
    """Copy each run's config, metrics, load record and evaluation results under ``out/runs``."""
    for run in spec.runs:
        if not (run.run_dir / "metrics.csv").is_file():
            continue
        copy = out / "runs" / run.name
        copy.mkdir(parents=True, exist_ok=True)
        for name in ("metrics.csv", "config.toml", "experiment_run.json", LOAD_RECORD, "sb3_run.json"):
            if (run.run_dir / name).is_file():
                shutil.copyfile(run.run_dir / name, copy / name)
        for result in run.run_dir.glob("eval/*/result.json"):
            data = json.loads(result.read_text())
            data.pop("episode_list", None)  # per-episode detail stays in the work dir
            (copy / "eval" / result.parent.name).mkdir(parents=True, exist_ok=True)
            (copy / "eval" / result.parent.name / "result.json").write_text(json.dumps(data, indent=1))


def run_entry(run_dir: Path, stack: str, episodes: int) -> dict[str, Any] | None:
    rows = read_metrics(run_dir / "metrics.csv")
    if not rows:
        return None
    last = rows[-1]
    lags = [r["lag_mean"] for r in rows if finite(r.get("lag_mean"))]
    entry: dict[str, Any] = {
        **run_figures(rows, None),
        "success_at": {str(s): value_at(rows, "env_steps", s) if last["env_steps"] >= s else math.nan
                       for s in CHECKPOINTS},
        "policy_lag_mean": float(np.mean(lags)) if lags else math.nan,
    }
    if stack == "sb3" and len(rows) >= 2:
        # Start-up (spawning 8 envs, the first rollout's wait for masks) apart from the steady rate after it.
        first = rows[0]
        entry["steady_steps_per_s"] = (last["env_steps"] - first["env_steps"]) / max(1e-9, last["wall_s"] - first["wall_s"])
        entry["first_update_s"] = first["wall_s"]
    record = run_dir / LOAD_RECORD
    if record.is_file():
        entry["load"] = json.loads(record.read_text())
    entry["evals"] = {}
    for objects, n in EVAL_SETTINGS:
        for way in EVAL_WAYS:
            result = run_dir / "eval" / eval_tag(objects, n, way, episodes) / "result.json"
            if result.is_file():
                data = json.loads(result.read_text())
                entry["evals"][f"{objects}-n{n}-{way}"] = {
                    "touched": data["touched"]["rate"], "success": data["success"]["rate"],
                    "episodes": data["episodes"], "mask_timing": data.get("mask_timing", {}),
                    "detector": {k: v for k, v in (data.get("detector") or {}).items()
                                 if k in ("on_goal", "on_distractor", "missing")}}
    return entry


def mean_se(values: list[float]) -> dict[str, float]:
    mean, se, n = report_mean_se(values)
    return {"mean": mean, "se": se, "n": n}


def summarise(raw: Path, meta: dict[str, Any]) -> dict[str, Any]:
    """Every figure of the report, from ``raw/runs/*`` alone (what is committed)."""
    chosen = arms()
    per_arm: dict[str, dict[str, Any]] = {}
    for name, arm in chosen.items():
        seeds = {}
        for run_dir in sorted((raw / "runs").glob(f"{name}-s*")):
            entry = run_entry(run_dir, arm.stack, meta["eval_episodes"])
            if entry is not None:
                seeds[run_dir.name.rsplit("-s", 1)[1]] = entry
        if not seeds:
            continue
        values = list(seeds.values())
        summary = {key: mean_se([e[key] for e in values]) for key in
                   ("steps_per_s", "final_success", "final_touched", "policy_lag_mean", "mask_age_mean")}
        summary["success_at"] = {s: mean_se([e["success_at"][s] for e in values]) for s in map(str, CHECKPOINTS)}
        reached = [e for e in values if e["steps_to_half"] is not None]
        summary["reached_half"] = f"{len(reached)} of {len(values)}"
        summary["steps_to_half"] = mean_se([e["steps_to_half"] for e in reached])
        summary["minutes_to_half"] = mean_se([e["minutes_to_half"] for e in reached])
        summary["load_start"] = mean_se([e["load"]["load_start"][0] for e in values if "load" in e])
        if arm.stack == "sb3":
            summary["steady_steps_per_s"] = mean_se([e.get("steady_steps_per_s", math.nan) for e in values])
            summary["first_update_s"] = mean_se([e.get("first_update_s", math.nan) for e in values])
        summary["evals"] = {key: {c: mean_se([e["evals"][key][c] for e in values if key in e["evals"]])
                                  for c in ("touched", "success")}
                            for key in sorted({k for e in values for k in e["evals"]})}
        per_arm[name] = {"what": arm.what, "stack": arm.stack, "overrides": arm.overrides, **summary, "seeds": seeds}
    return {**meta, "paper": PAPER, "checkpoints": list(CHECKPOINTS), "arms": per_arm}


def fmt(stat: dict[str, float], digits: int = 2) -> str:
    if not stat or not finite(stat.get("mean")):
        return "-"
    se = f" ± {stat['se']:.{digits}f}" if finite(stat.get("se")) else ""
    return f"{stat['mean']:.{digits}f}{se}"


def goals(report: dict[str, Any]) -> list[str]:
    """The experiment's goals, each checked against the figures: what was met and what was not."""
    arms_ = report["arms"]
    gt, fused, sb3 = arms_.get("gt_local"), arms_.get("fused"), arms_.get("sb3_sync")
    out = ["### Against the goals", ""]
    if gt and fused:
        gaps = {s: fused["success_at"][s]["mean"] - gt["success_at"][s]["mean"] for s in map(str, report["checkpoints"])
                if finite(fused["success_at"][s]["mean"]) and finite(gt["success_at"][s]["mean"])}
        if gaps:
            worst = min(gaps, key=lambda s: gaps[s])
            out.append("- Fused training success minus gt_local's at equal steps: "
                       + ", ".join(f"{int(s) // 1000}k {gap:+.2f}" for s, gap in gaps.items())
                       + f" (goal: within 0.05; worst {gaps[worst]:+.2f} at {int(worst) // 1000}k: "
                       + ("met" if gaps[worst] >= -0.05 else "NOT met") + ").")
        ratio = fused["minutes_to_half"]["mean"] / gt["minutes_to_half"]["mean"] if (
            finite(fused["minutes_to_half"]["mean"]) and finite(gt["minutes_to_half"]["mean"])) else math.nan
        if finite(ratio):
            out.append(f"- Minutes to 0.5, fused over gt_local: {ratio:.2f}x (goal <= 1.5x: "
                       + ("met" if ratio <= 1.5 else "NOT met") + f"; seeds that reached it: fused {fused['reached_half']}, "
                       f"gt_local {gt['reached_half']}).")
        for key, goal, what in (("train-n3-fused", 0.85, "in distribution"), ("ood-n1-fused", 0.80, "OOD 1 object"),
                                ("ood-n2-fused", 0.80, "OOD 2 objects"), ("ood-n3-fused", 0.80, "OOD 3 objects")):
            cell = fused["evals"].get(key)
            if cell and finite(cell["touched"]["mean"]):
                out.append(f"- Fused-trained, evaluated through the fused detector, {what}: {cell['touched']['mean']:.2f} "
                           f"(goal >= {goal:.2f}: {'met' if cell['touched']['mean'] >= goal else 'NOT met'}).")
    if gt:
        paper = report["paper"]["GT-trained, G.DINO masks"]
        for key, value in paper.items():
            cell = gt["evals"].get(f"{key}-fused")
            if cell and finite(cell["touched"]["mean"]):
                out.append(f"- GT-trained through the fused detector, {key}: {cell['touched']['mean']:.2f} against the "
                           f"paper's GT-trained with G.DINO {value:.2f} ({'above' if cell['touched']['mean'] > value else 'NOT above'}).")
    if fused and sb3 and gt and finite(gt["steps_to_half"]["mean"]) and finite(sb3["steady_steps_per_s"]["mean"]) \
            and finite(fused["minutes_to_half"]["mean"]):
        sb3_minutes = gt["steps_to_half"]["mean"] / sb3["steady_steps_per_s"]["mean"] / 60
        speedup = sb3_minutes / fused["minutes_to_half"]["mean"]
        out.append(f"- Time to 0.5, the SB3 arm's estimate over fused's measured: {speedup:.1f}x (goal >= 5x: "
                   + ("met" if speedup >= 5 else "NOT met") + "; the SB3 figure is an estimate from its steady rate).")
    return out


def readme(report: dict[str, Any]) -> str:
    arms_ = report["arms"]
    lines = [
        "# The G.DINO row: three objects, a detector that is slow and wrong",
        "",
        f"Made by `{report['command']}` at commit `{report['git_commit'][:7]}`"
        f"{' (dirty)' if report.get('git_dirty') else ''}, {report['date']}, on {report['machine']['cpu_count']} "
        f"cores ({report['machine'].get('cpu_model', '?')}). Every arm from that commit, seeds interleaved "
        f"(seed 0 of every arm, then seed 1, ...). Rebuilt from `runs/` by "
        "`python -m benchmarks.experiments.gdino_row --rebuild results/gdino_row` (and by the tests).",
        "",
        f"Task: `cpu_learn.toml` with `env.n_objects=3` (five training objects, three on the table; 48 px, "
        f"end-effector control). gcrl arms: {report['steps']} env steps each; the SB3 arm "
        f"{report['sb3_minutes']:g} minutes. Detector: the noisy oracle with the calibrated G.DINO error model "
        f"(`deploy/configs/gdino_errors.toml`), {G_DINO_MS:g} ms a backend call.",
        "",
        "## Training",
        "",
        "Success: both pads on the goal, last 100 episodes (`recent_success_rate`), mean ± s.e. over seeds.",
        "",
        "| arm | seeds | " + " | ".join(f"success at {s // 1000}k" for s in report["checkpoints"])
        + " | final | touched, final | steps to 0.5 | minutes to 0.5 | steps/s | policy lag | mask age | "
          "load at start |",
        "|---|---|" + "---|" * (len(report["checkpoints"]) + 8),
    ]
    for name, arm in arms_.items():
        lines.append(
            f"| `{name}` | {len(arm['seeds'])} | "
            + " | ".join(fmt(arm["success_at"][str(s)]) for s in report["checkpoints"])
            + f" | {fmt(arm['final_success'])} | {fmt(arm['final_touched'])} | "
              f"{fmt(arm['steps_to_half'], 0)} ({arm['reached_half']}) | {fmt(arm['minutes_to_half'], 1)} | "
              f"{fmt(arm['steps_per_s'], 0)} | {fmt(arm['policy_lag_mean'])} | {fmt(arm['mask_age_mean'], 1)} | "
              f"{fmt(arm['load_start'], 1)} |")
    sb3 = arms_.get("sb3_sync")
    if sb3:
        lines += ["", f"The SB3 arm's steady rate, after its first update: {fmt(sb3['steady_steps_per_s'], 1)} "
                      f"steps/s; its first update came at {fmt(sb3['first_update_s'], 0)} s (start-up and the first "
                      "rollout). Its steps/s column above includes that start-up."]
        ref = arms_.get("gt_local", {}).get("steps_to_half", {})
        if finite(ref.get("mean")) and finite(sb3["steady_steps_per_s"].get("mean")):
            minutes = ref["mean"] / sb3["steady_steps_per_s"]["mean"] / 60
            lines.append(f"At that rate it would need {minutes:.0f} minutes for the {ref['mean']:.0f} steps "
                         "`gt_local` needed to reach 0.5 (an estimate: it learns no faster per step than gt_local).")
    lines += ["", *goals(report)]
    lines += ["", "## Evaluation (the paper's Tables 1 and 2)", "",
              f"Success with any pad on the goal (the paper's criterion; both pads in brackets), "
              f"{report['eval_episodes']} stochastic episodes per policy and setting, mean ± s.e. over seeds. "
              "Detector rows: the calibrated error model, `mask_sync = block` (each step waits for this frame's "
              "mask, latency 0), for every policy alike; *raw* acts on each reply as it comes (the paper's "
              "protocol), *fused* through `mask_tracking = fused`.", "",
              "| policy | masks | in distribution, 3 objects | OOD, 1 object | OOD, 2 objects | OOD, 3 objects |",
              "|---|---|---|---|---|---|"]
    way_names = {"gt": "ground truth", "raw": "detector, raw", "fused": "detector, fused"}
    for name, arm in arms_.items():
        for way in EVAL_WAYS:
            cells = []
            for objects, n in EVAL_SETTINGS:
                cell = arm["evals"].get(f"{objects}-n{n}-{way}")
                cells.append("-" if not cell else f"{fmt(cell['touched'])} ({fmt(cell['success'])})")
            if any(c != "-" for c in cells):
                lines.append(f"| `{name}` | {way_names[way]} | " + " | ".join(cells) + " |")
    for row, cells in report["paper"].items():
        lines.append(f"| paper: {row} | | " + " | ".join(
            f"{cells[f'{o}-n{n}']:.2f}" if f"{o}-n{n}" in cells else "-" for o, n in EVAL_SETTINGS) + " |")
    lines += ["", "![success against env steps](success_vs_steps.png)", "",
              "![success against minutes](success_vs_minutes.png)", ""]
    return "\n".join(lines)


def write_report(raw: Path, meta: dict[str, Any]) -> dict[str, Any]:
    report = summarise(raw, meta)
    (raw / "report.json").write_text(json.dumps(report, indent=1, default=float))
    (raw / "README.md").write_text(readme(report))
    curves = {name: {int(s): read_metrics(raw / "runs" / f"{name}-s{s}" / "metrics.csv") for s in arm["seeds"]}
              for name, arm in report["arms"].items()}

    class Titled:  # what plot() reads of a plan
        table = "gdino"

    plot(curves, Titled(), raw)  # type: ignore[arg-type]
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--steps", type=int, default=250_000, help="env steps per gcrl run (default 250000)")
    parser.add_argument("--sb3-minutes", type=float, default=5.0, help="wall-clock minutes per SB3 run (default 5)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--arms", nargs="+", default=None, help=f"arms to run (default all: {', '.join(arms())})")
    parser.add_argument("--eval-episodes", type=int, default=24, help="episodes per evaluation (default 24)")
    parser.add_argument("--out", default="results/gdino_row", help="report directory")
    parser.add_argument("--work-dir", default="experiments/gdino_row", help="run directories")
    parser.add_argument("--report-only", action="store_true", help="train nothing; report what the work dir holds")
    parser.add_argument("--rebuild", metavar="DIR", help="rebuild DIR's report from its committed runs/ alone")
    parser.add_argument("--dry-run", action="store_true", help="print the runs and their overrides; run nothing")
    args = parser.parse_args(argv)
    if args.rebuild:
        raw = Path(args.rebuild)
        meta = {k: v for k, v in json.loads((raw / "report.json").read_text()).items() if k not in ("arms", "paper",
                                                                                                   "checkpoints")}
        write_report(raw, meta)
        print((raw / "README.md").read_text())
        return 0
    chosen = {k: v for k, v in arms().items() if args.arms is None or k in args.arms}
    spec = make_spec(args.steps, args.sb3_minutes, args.seeds, Path(args.work_dir), args.eval_episodes, chosen)
    if args.dry_run:
        for run in spec.runs:
            print(f"{run.name} [{run_status(run)}]: {' '.join(run.overrides)}")
        return 0
    code = 0
    if not args.report_only:
        Path(args.work_dir).mkdir(parents=True, exist_ok=True)
        print(f"{len(spec.runs)} runs into {args.work_dir}", flush=True)
        started = time.time()
        code = HarnessRunner(spec, chosen).run_all(1)
        print(f"all runs and evaluations in {(time.time() - started) / 60:.1f} minutes", flush=True)
    out = Path(args.out)
    copy_raw(spec, out)
    from protocol.devices import cpu_info

    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"), "git_commit": git("rev-parse", "HEAD"),
            "git_dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
            "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                        "cpu_model": cpu_info()[0], "load_average_now": list(os.getloadavg())},
            "command": command_line(argv, __spec__.name),
            "steps": args.steps, "sb3_minutes": args.sb3_minutes, "eval_episodes": args.eval_episodes,
            "seeds": args.seeds}
    write_report(out, meta)
    print((out / "README.md").read_text())
    return code


if __name__ == "__main__":
    sys.exit(main())

"""benchmarks/experiments/time_to_success.py: its arithmetic on rows with known answers, and the harness end to end.

The end-to-end tests train real runs (gcrl launch, and the SB3 stack with its detector
service) on a tiny task whose budget is a number of steps, never a clock, then check that
every figure of the report is the one its copied metrics.csv (or result.json) holds.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.experiments.time_to_success import (
    estimate_minutes,
    first_crossing,
    run_figures,
    value_at,
)

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("MUJOCO_GL", "egl")


def rows(*points):
    """(env_steps, wall_s, success, mask_age_mean) -> metrics rows."""
    return [{"env_steps": s, "wall_s": w, "recent_success_rate": p, "mask_age_mean": a, "mask_age_max": 2 * a}
            for s, w, p, a in points]


def test_time_to_half_is_the_first_update_at_or_past_half():
    log = rows((4096, 30, 0.1, 1), (8192, 60, 0.49, 1), (12288, 90, 0.5, 3), (16384, 120, 0.2, 3))
    assert first_crossing(log) == {"wall_s": 90, "env_steps": 12288}
    figures = run_figures(log, budget_s=100)
    assert figures["minutes_to_half"] == pytest.approx(1.5) and figures["steps_to_half"] == 12288
    assert figures["success_at_budget"] == 0.5  # the last value logged by 100 s, not the final 0.2
    assert figures["final_success"] == 0.2
    assert figures["steps_per_s"] == pytest.approx(16384 / 120)
    assert figures["mask_age_mean"] == pytest.approx(2.0) and figures["mask_age_max"] == 6
    assert first_crossing(rows((10, 1, float("nan"), 0), (20, 2, 0.3, 0))) is None
    assert math.isnan(value_at(log, "wall_s", 10))


def test_a_run_that_never_reaches_half_is_estimated_from_gt_locals_steps():
    slow = run_figures(rows((512, 100, 0.0, 0), (1024, 200, 0.1, 0)), budget_s=200)
    assert slow["minutes_to_half"] is None
    estimate = estimate_minutes(slow, reference_steps=120_000)
    assert estimate["minutes"] == pytest.approx(120_000 / (1024 / 200) / 60)
    assert estimate["how"].startswith("estimate")
    assert "no estimate" in estimate_minutes(slow, None)["how"]
    had_the_steps = run_figures(rows((100_000, 100, 0.1, 0), (130_000, 200, 0.2, 0)), budget_s=200)
    refuted = estimate_minutes(had_the_steps, reference_steps=120_000)
    assert refuted["minutes"] is None and "learns less per step" in refuted["how"]
    reached = run_figures(rows((512, 60, 0.6, 0)), budget_s=200)
    assert estimate_minutes(reached, 120_000) == {"minutes": 1.0, "how": "measured"}


TINY = ["env.image_size=36", "learner.steps_per_update=256", "learner.minibatch_size=128", "learner.epochs=1",
        "env.max_steps=20", "actors.chunk_steps=16", "actors.count=1", "actors.envs_per_actor=2",
        "detector.latency_ms=0", "run.total_steps=512", "run.log_level='WARNING'"]


def harness(tmp_path: Path, *args: str) -> tuple[Path, Path]:
    work, out = tmp_path / "work", tmp_path / "out"
    cmd = [sys.executable, "-m", "benchmarks.experiments.time_to_success", "--seeds", "0", "--work-dir", str(work),
           "--out", str(out), *args]
    for override in TINY:
        cmd += ["--set", override]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return work, out


def last_row(path: Path) -> dict[str, float]:
    with path.open() as f:
        return {k: float(v) if v else math.nan for k, v in list(csv.DictReader(f))[-1].items()}


@pytest.mark.slow
def test_time_table_end_to_end_reports_what_the_metrics_files_say(tmp_path):
    # The time cap (10 min) is out of reach; the 512-step budget ends each run.
    work, out = harness(tmp_path, "--minutes", "10", "--arms", "gt_local", "sb3_sync")
    report = json.loads((out / "report.json").read_text())
    assert report["table"] == "time" and report["machine"]["cpu_count"] == os.cpu_count()
    assert len(report["git_commit"]) == 40 and report["date"]
    assert report["trained_at_commits"] == [report["git_commit"]]
    for name in ("README.md", "success_vs_minutes.png", "success_vs_steps.png"):
        assert (out / name).stat().st_size > 0
    readme = (out / "README.md").read_text()
    for arm in ("gt_local", "sb3_sync"):
        seed = report["arms"][arm]["seeds"]["0"]
        copy = out / seed["metrics"]
        assert copy.read_bytes() == (work / f"{arm}-s0" / "metrics.csv").read_bytes()
        row = last_row(copy)
        assert seed["env_steps"] == row["env_steps"] >= 512
        assert seed["wall_s"] == row["wall_s"]
        assert seed["steps_per_s"] == pytest.approx(row["env_steps"] / row["wall_s"])
        assert seed["success_at_budget"] == pytest.approx(row["recent_success_rate"], nan_ok=True)
        assert seed["machine"]["load_start"] and seed["machine"]["load_end"]
        assert seed["machine"]["git_commit"] == report["git_commit"]  # trained at the commit it reports
        assert seed["machine"]["end_unix"] >= seed["machine"]["start_unix"]
        assert report["arms"][arm]["env_steps"]["mean"] == row["env_steps"]
        assert f"| {arm} |" in readme
    # The SB3 stack waited for every mask: age 0 unless a request failed, and it says so.
    sb3 = last_row(out / "runs/sb3_sync-s0/metrics.csv")
    assert sb3["mask_errors"] == 0 and sb3["mask_age_max"] == 0
    assert "mask_age_mean" in report["arms"]["sb3_sync"]


@pytest.mark.slow
def test_staleness_table_end_to_end_reads_its_evaluations(tmp_path):
    work, out = harness(tmp_path, "--table", "staleness", "--steps", "256", "--arms", "exact_0ms",
                        "--eval-episodes", "4")
    report = json.loads((out / "report.json").read_text())
    arm = report["arms"]["exact_0ms"]
    evals = arm["seeds"]["0"]["evals"]
    for objects in ("train", "ood"):
        results = list((work / "exact_0ms-s0" / "eval").glob(f"{objects}-*/result.json"))
        assert len(results) == 1
        result = json.loads(results[0].read_text())
        assert evals[objects]["success"] == result["success"]["rate"]
        assert evals[objects]["touched"] == result["touched"]["rate"]
        assert arm[f"eval_{objects}_success"]["mean"] == result["success"]["rate"]
        assert (out / "runs/exact_0ms-s0/eval" / results[0].parent.name / "result.json").is_file()
    assert arm["seeds"]["0"]["env_steps"] >= 256
    assert "| exact_0ms (" in (out / "README.md").read_text()


def test_a_variant_runs_beside_every_arm_with_its_settings_added(tmp_path):
    from argparse import Namespace

    from benchmarks.experiments.time_to_success import TIME_ARMS, make_plan

    args = Namespace(table="time", arms=["gt_local", "latest_pose"], variants=["tuned=learner.gamma=0.95 learner.hidden=64"],
                     minutes=3.0, steps=0, work_dir=str(tmp_path), seeds=[0, 1], base_config="deploy/configs/cpu_learn.toml",
                     overrides=[], eval_episodes=1)
    plan = make_plan(args)
    assert list(plan.arms) == ["gt_local", "latest_pose", "gt_local+tuned", "latest_pose+tuned"]
    assert plan.arms["latest_pose+tuned"].overrides == [*TIME_ARMS["latest_pose"].overrides,
                                                        "learner.gamma=0.95", "learner.hidden=64"]
    # Seeds outermost: every arm of seed 0 before any of seed 1.
    assert [run.seed for run in plan.spec().runs] == [0] * 4 + [1] * 4
    with pytest.raises(SystemExit, match="NAME="):
        make_plan(Namespace(**{**vars(args), "variants": ["tuned"]}))

"""Evaluation, experiment grid and report: statistics on synthetic runs whose answers are
known, and the real commands (processes, Zenoh on loopback, MuJoCo) on a tiny grid."""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from deploy.evaluate import EvalError, evaluate
from deploy.report import (
    aggregate_curves,
    make_report,
    mean_se,
    read_metrics,
    summarize,
    wilson_interval,
)
from protocol.config import OOD_OBJECTS
from protocol.messages import EpisodeSummary

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("MUJOCO_GL", "egl")


# --- statistics -------------------------------------------------------------------------
@pytest.mark.parametrize("k, n, low, high", [
    # Newcombe (1998), Statistics in Medicine 17:857, Table I, method 3 (Wilson score)
    (81, 263, 0.2553, 0.3662), (15, 148, 0.0624, 0.1605), (0, 20, 0.0, 0.1611), (1, 29, 0.0061, 0.1718),
])
def test_wilson_interval_matches_published_values(k, n, low, high):
    got = wilson_interval(k, n)
    assert got == pytest.approx((low, high), abs=5e-5)


def test_wilson_interval_edges():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    low, high = wilson_interval(10, 10)
    assert high == pytest.approx(1.0) and low == pytest.approx(0.7225, abs=1e-4)  # never the degenerate [1, 1] of the Wald interval


def episode(goal, success, touched, on_goal=0, distractor=0, missing=0, ret=1.0, length=10):
    return EpisodeSummary(actor_id=0, env_id=0, episode=0, seed=1, goal=goal, prompt=goal, objects=[goal],
                          n_objects=1, episode_return=ret, length=length, success=success, touched=touched,
                          terminated=success, policy_version_first=0, policy_version_last=0,
                          detector_on_goal=on_goal, detector_on_distractor=distractor, detector_missing=missing,
                          eval=True)


def test_summary_counts_both_criteria_per_goal_and_detector_outcomes():
    episodes = [episode("apple", True, True, on_goal=10, ret=5.0, length=20),
                episode("apple", False, True, on_goal=8, distractor=2),
                episode("apple", False, False, on_goal=1, distractor=9),   # detector misled it
                episode("cup", False, False, on_goal=6, missing=4),        # detector right, policy failed
                episode("cup", False, False)]                              # never judged: counts as wrong
    s = summarize(episodes)
    assert s["episodes"] == 5
    assert s["success"]["rate"] == pytest.approx(0.2) and s["touched"]["rate"] == pytest.approx(0.4)
    assert (s["touched"]["ci_low"], s["touched"]["ci_high"]) == pytest.approx(wilson_interval(2, 5))
    assert s["per_goal"]["apple"]["touched"]["rate"] == pytest.approx(2 / 3)
    assert s["per_goal"]["cup"]["episodes"] == 2 and s["per_goal"]["cup"]["success"]["rate"] == 0.0
    assert s["episode_return"] == pytest.approx(9.0 / 5) and s["episode_length"] == pytest.approx(60 / 5)
    d = s["detector"]
    assert d["replies_judged"] == 40
    assert (d["on_goal"], d["on_distractor"], d["missing"]) == pytest.approx((25 / 40, 11 / 40, 4 / 40))
    assert (d["failures"], d["failures_detector_on_goal"], d["failures_detector_wrong"]) == (3, 1, 2)


# --- report on synthetic runs -----------------------------------------------------------
def write_run(root: Path, name: str, goal_mode: str, seed: int, steps: list[int], returns: list[float],
              evals: list[dict], mask_sync: str = "gt_local", backend: str = "oracle") -> Path:
    run = root / name
    (run / "eval").mkdir(parents=True)
    (run / "config.toml").write_text(
        f'[run]\nseed = {seed}\n[env]\ngoal_mode = "{goal_mode}"\n[actors]\nmask_sync = "{mask_sync}"\n'
        f'[detector]\nbackend = "{backend}"\n')
    lines = ["env_steps,recent_episode_return,recent_episode_length,recent_touched_rate"]
    lines += [f"{s},{r},{100 - r},{r / 100}" for s, r in zip(steps, returns)]
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    for i, e in enumerate(evals):
        (run / "eval" / f"e{i}").mkdir()
        result = {"objects": e["objects"], "n_objects": e["n"], "mask_source": e["mask"],
                  "deterministic": e.get("det", False),
                  "episodes": 20, "touched": {"rate": e["touched"]}, "success": {"rate": e["success"]},
                  "seconds": 30.0,
                  "detector_backend": backend if e["mask"] == "detector" else "",
                  "detector": {"replies_judged": e.get("replies", 0), "on_goal": 0.5, "on_distractor": 0.25,
                               "missing": 0.25, "failures_detector_on_goal": 1, "failures_detector_wrong": 2}}
        (run / "eval" / f"e{i}" / "result.json").write_text(json.dumps(result))
    return run


def test_mean_and_standard_error():
    assert mean_se([1.0, 2.0, 3.0]) == pytest.approx((2.0, 1 / math.sqrt(3), 3))
    mean, se, n = mean_se([0.5])
    assert (mean, n) == (0.5, 1) and math.isnan(se)


def test_curves_are_averaged_on_a_common_grid():
    import numpy as np

    a = (np.array([0.0, 1000, 2000, 3000]), np.array([0.0, 10, 20, 30]))
    b = (np.array([0.0, 2000, 4000]), np.array([2.0, 22, 42]))  # no 1000 or 3000: interpolated
    agg = aggregate_curves([a, b])
    assert agg["steps"].tolist() == [0, 1000, 2000, 3000]  # only steps both seeds reached
    assert agg["mean"].tolist() == pytest.approx([1.0, 11.0, 21.0, 31.0])
    assert agg["se"].tolist() == pytest.approx([1.0] * 4)  # two values 2 apart: std sqrt(2), se 1


def test_resumed_metrics_keep_the_later_rows(tmp_path):
    csv = tmp_path / "metrics.csv"
    csv.write_text("env_steps,x\n100,1\n200,2\n300,3\n200,20\n300,30\n400,40\n")
    assert [(r["env_steps"], r["x"]) for r in read_metrics(csv)] == [(100, 1), (200, 20), (300, 30), (400, 40)]


def test_report_tables_and_curves_from_synthetic_runs(tmp_path):
    steps = [2048, 4096, 6144]
    t1 = lambda i, o, m: [{"objects": "train", "n": 3, "mask": m, "touched": i, "success": i / 2},  # noqa: E731
                          {"objects": "ood", "n": 3, "mask": m, "touched": o, "success": o / 2}]
    t2 = lambda base: [{"objects": "train", "n": 3, "mask": "detector", "touched": base, "success": 0.0,  # noqa: E731
                        "replies": 100}] + [{"objects": "ood", "n": n, "mask": "detector", "touched": base - 0.1 * n,
                                            "success": 0.0, "replies": 100} for n in (1, 2, 3)]
    for seed, offset in enumerate([-0.1, 0.0, 0.1]):
        write_run(tmp_path / "runs", f"onehot-s{seed}", "onehot", seed, steps, [10 + 10 * offset] * 3,
                  t1(0.2 + offset, 0.1, "none"))
        write_run(tmp_path / "runs", f"gt-s{seed}", "mask", seed, steps, [20 + 10 * offset, 30, 40],
                  t1(0.6 + offset, 0.5 + offset, "gt") + t2(0.7 + offset))
    # the detector-trained group: two seeds, Table 1's evaluations serve Table 2 too, and a
    # deterministic evaluation of the same setting is passed over for the stochastic one
    ood = [{"objects": "ood", "n": n, "mask": "detector", "touched": 0.6 - 0.1 * n, "success": 0.0, "replies": 100}
           for n in (1, 2)]
    extra = [{"objects": "train", "n": 3, "mask": "detector", "touched": 0.99, "success": 0.0, "det": True}]
    for seed in (0, 1):
        write_run(tmp_path / "runs", f"det-s{seed}", "mask", seed, steps, [5.0 * seed] * 3,
                  t1(0.3 + 0.2 * seed, 0.2, "detector") + ood + extra, mask_sync="latest", backend="noisy_oracle")
    summary = make_report([tmp_path / "runs"], tmp_path / "out")
    readme = (tmp_path / "out" / "README.md").read_text()
    se3 = 0.1 / math.sqrt(3)  # values m-0.1, m, m+0.1
    assert f"| one-hot vector | 0.20 ± {se3:.2f} (best 0.30, 3 seeds) | 0.10 ± {se3 / 2:.2f} (best 0.15, 3 seeds) " \
           "| 0.13 | 0.10 ± 0.00 (best 0.10, 3 seeds) | 0.05 ± 0.00 (best 0.05, 3 seeds) | 0.20 |" in readme
    assert f"| GT mask | 0.60 ± {se3:.2f} (best 0.70, 3 seeds) |" in readme and "| 0.89 |" in readme
    assert "| detector mask | 0.40 ± 0.10 (best 0.50, 2 seeds) |" in readme
    assert (f"| GT masks | 0.70 ± {se3:.2f} (best 0.80, 3 seeds); paper 0.90 | 0.60 ± {se3:.2f} (best 0.70, 3 seeds);"
            f" paper 0.82 | 0.50 ± {se3:.2f} (best 0.60, 3 seeds); paper 0.79 | 0.40 ± {se3:.2f} "
            "(best 0.50, 3 seeds); paper 0.67 |") in readme
    assert ("| detector masks | 0.40 ± 0.10 (best 0.50, 2 seeds); paper 0.21 | 0.50 ± 0.00 (best 0.50, 2 seeds); "
            "paper 0.28 | 0.40 ± 0.00 (best 0.40, 2 seeds); paper 0.22 | 0.20 ± 0.00 (best 0.20, 2 seeds); "
            "paper 0.24 |") in readme
    assert "noisy oracle" in readme and "standing in for G.DINO" in readme
    # 3 one-hot runs x 2 evaluations, 3 GT-mask runs x 6, 2 detector runs x 5; 30 s each
    assert "0.0 minutes of training and 17.0 minutes of evaluation" in readme
    assert "| gt_mask | OOD, 3 objects | 300 | 0.50 | 0.25 | 0.25 | 3 / 6 |" in readme
    rows = {r["kind"]: r for r in summary["table1"]}
    assert rows["gt_mask"]["in"]["mean"] == pytest.approx(0.6) and rows["gt_mask"]["in"]["se"] == pytest.approx(se3)
    curve = summary["curves"]["return/gt_mask"]
    assert curve["steps"] == steps
    assert curve["mean"] == pytest.approx([20, 30, 40]) and curve["se"] == pytest.approx([se3 * 10, 0, 0])
    assert summary["curves"]["length/detector_mask"]["mean"] == pytest.approx([97.5] * 3)
    for png in ("curves.png", "return.png", "length.png", "success.png"):
        assert (tmp_path / "out" / png).stat().st_size > 10_000


def test_a_grid_without_detector_evaluations_has_no_table_2(tmp_path):
    steps = [2048, 4096]
    for name, goal_mode in (("onehot-s0", "onehot"), ("gt-s0", "mask")):
        mask = "gt" if goal_mode == "mask" else "none"
        write_run(tmp_path / "runs", name, goal_mode, 0, steps, [1.0, 2.0],
                  [{"objects": "train", "n": 3, "mask": mask, "touched": 0.5, "success": 0.25}])
    make_report([tmp_path / "runs"], tmp_path / "out")
    readme = (tmp_path / "out" / "README.md").read_text()
    assert "## Table 1" in readme and "| GT mask | 0.50 (best 0.50, 1 seed) |" in readme
    assert "Table 2" not in readme and "Detector box outcomes" not in readme


def test_report_with_raw_files_can_be_made_again_from_them(tmp_path):
    t1 = [{"objects": "train", "n": 3, "mask": "gt", "touched": 0.5, "success": 0.25},
          {"objects": "ood", "n": 3, "mask": "gt", "touched": 0.4, "success": 0.2}]
    for seed in (0, 1):
        write_run(tmp_path / "runs", f"gt-s{seed}", "mask", seed, [2048, 4096], [1.0 + seed, 2.0], t1)
        (tmp_path / "runs" / f"gt-s{seed}" / "checkpoint.pt").write_bytes(b"large")
    first = make_report([tmp_path / "runs"], tmp_path / "out", with_raw=True)
    raw = tmp_path / "out" / "runs"
    assert sorted(p.name for p in raw.iterdir()) == ["gt-s0", "gt-s1"]
    assert (raw / "gt-s0" / "metrics.csv").read_text() == (tmp_path / "runs" / "gt-s0" / "metrics.csv").read_text()
    assert len(list(raw.glob("*/eval/*/result.json"))) == 4
    assert not list(raw.glob("*/checkpoint.pt")), "only the small raw files travel"
    again = make_report([raw], tmp_path / "again")
    assert again["table1"] == first["table1"] and again["curves"] == first["curves"]
    make_report([raw], tmp_path / "out", with_raw=True)  # from the copy into itself: nothing to copy

    (tmp_path / "other" / "gt-s0").mkdir(parents=True)
    (tmp_path / "other" / "gt-s0" / "config.toml").write_text("")
    with pytest.raises(ValueError, match="more than one directory"):
        make_report([tmp_path / "runs", tmp_path / "other"], tmp_path / "clash", with_raw=True)


# --- the real thing: a tiny grid, resumed, and evaluations of its checkpoints -----------
TINY = """
[run]
total_steps = 64
[env]
objects = "train"
n_objects = 2
image_size = 48
control = "ee_delta"
max_steps = 15
[actors]
count = 1
envs_per_actor = 1
chunk_steps = 32
mask_sync = "gt_local"
[learner]
steps_per_update = 64
minibatch_size = 32
epochs = 1
hidden = 32
[archive]
enabled = false
"""


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    root = tmp_path_factory.mktemp("grid")
    (root / "tiny.toml").write_text(TINY)
    name = f"t{uuid.uuid4().hex[:6]}"
    spec = root / "spec.toml"
    spec.write_text(f"""
[experiment]
name = "{name}"
base_config = "tiny.toml"
output_dir = "{root / 'out'}"
seeds = [0]
[modes.onehot]
set = ["env.goal_mode='onehot'"]
[modes.gt_mask]
set = ["env.goal_mode='mask'"]
[[eval]]
objects = "train"
n_objects = 2
mask_source = "trained"
episodes = 2
actors = 1
""")
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "deploy.cli", "experiment", str(spec)], cwd=ROOT,
                          capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stdout + done.stderr
    return {"spec": spec, "out": root / "out", "name": name, "first_s": time.monotonic() - started, "stdout": done.stdout}


def test_experiment_runs_grid_evaluates_and_reports(grid):
    out = grid["out"]
    for run in ("onehot-s0", "gt_mask-s0"):
        mark = json.loads((out / run / "experiment_run.json").read_text())
        assert mark["finished"] and mark["mode"] == run.split("-s")[0]
        assert (out / run / "checkpoints" / "latest.pt").is_file()
    result = json.loads((out / "gt_mask-s0" / "eval" / "train-n2-gt-sto-2" / "result.json").read_text())
    assert result["episodes"] == 2 and result["mask_source"] == "gt"
    assert (out / "onehot-s0" / "eval" / "train-n2-none-sto-2" / "result.json").is_file()
    readme = (out / "report" / "README.md").read_text()
    assert "| one-hot vector |" in readme and "| GT mask |" in readme


def test_experiment_skips_finished_runs_and_resumes_interrupted_ones(grid):
    out = grid["out"]
    onehot_metrics = (out / "onehot-s0" / "metrics.csv").stat().st_mtime
    mark = out / "gt_mask-s0" / "experiment_run.json"
    mark.write_text(json.dumps({**json.loads(mark.read_text()), "finished": False}))  # as if interrupted
    plan = subprocess.run([sys.executable, "-m", "deploy.cli", "experiment", str(grid["spec"]), "--dry-run"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert "onehot-s0 [done]" in plan.stdout and "gt_mask-s0 [resume]" in plan.stdout and "--resume" in plan.stdout
    (grid["spec"].parent / "tiny.toml").write_text("not = [valid toml")  # the grid keeps its own copy
    assert f"launch {out / 'base_config.toml'}" in plan.stdout
    again = subprocess.run([sys.executable, "-m", "deploy.cli", "experiment", str(grid["spec"])], cwd=ROOT,
                           capture_output=True, text=True, timeout=240)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "onehot-s0" not in again.stdout  # finished run and its evaluation: untouched
    assert (out / "onehot-s0" / "metrics.csv").stat().st_mtime == onehot_metrics
    assert "gt_mask-s0: resuming training" in again.stdout
    assert "resumed from" in (out / "gt_mask-s0" / "logs" / "learner.log").read_text()
    assert json.loads((out / "gt_mask-s0" / "processes.json").read_text())["launch"] == 1
    assert "(incarnation 1000)" in (out / "gt_mask-s0" / "logs" / "actor0.log").read_text()  # new episodes
    assert "gt_mask-s0: eval train-n2-gt-sto-2" in again.stdout  # a newer checkpoint: evaluated again
    assert json.loads(mark.read_text())["finished"]


def test_a_background_grid_stops_on_sigint_and_resumes_later(grid, tmp_path):
    """A shell starts background jobs with SIGINT ignored; `kill -INT` must still stop the grid."""
    spec = tmp_path / "spec.toml"
    (tmp_path / "tiny.toml").write_text(TINY)  # the grid's own copy is spoilt by the resume test
    spec.write_text(grid["spec"].read_text().replace(str(grid["out"]), str(tmp_path / "out")))
    runner = subprocess.Popen([sys.executable, "-m", "deploy.cli", "experiment", str(spec)], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    assert runner.stdout is not None
    first = runner.stdout.readline()
    assert "onehot-s0: starting training" in first, first
    time.sleep(3)
    runner.send_signal(signal.SIGINT)
    # The launcher's stop may escalate for each role: its wait (actors 10 s, learner 20 s,
    # detector 10 s), then SIGTERM and SIGKILL 5 s apart: 70 s at worst before a loaded
    # machine's start-ups are counted, so 90 s was within reach of a correct stop.
    output = first + runner.communicate(timeout=180)[0]
    assert runner.returncode == 130, output
    assert "interrupted" in output and "gt_mask-s0" not in output
    mark = json.loads((tmp_path / "out" / "onehot-s0" / "experiment_run.json").read_text())
    assert mark["finished"] is False
    plan = subprocess.run([sys.executable, "-m", "deploy.cli", "experiment", str(spec), "--dry-run"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert "onehot-s0 [new]" in plan.stdout or "onehot-s0 [resume]" in plan.stdout, plan.stdout


def test_eval_is_reproducible_and_leaves_nothing_behind(grid, tmp_path):
    run = grid["out"] / "gt_mask-s0"
    results = [evaluate(str(run), objects="ood", n_objects=2, mask_source="detector", episodes=4,
                        deterministic=True, actors=2, out_dir=str(tmp_path / f"e{i}")) for i in range(2)]
    assert not multiprocessing.active_children()
    a, b = results
    assert a["episodes"] == 4 and a["eval_run_id"] != b["eval_run_id"]
    assert a["eval_run_id"].startswith(f"{grid['name']}-gt_mask-s0-eval-")
    assert a["episode_list"] == b["episode_list"] and a["detector"] == b["detector"]
    assert {e["goal"] for e in a["episode_list"]} <= set(OOD_OBJECTS)
    assert {e["actor"] for e in a["episode_list"]} == {0, 1}
    assert a["detector_backend"] == "noisy_oracle" and any("stands in for G.DINO" in n for n in a["notes"])
    assert a["detector"]["replies_judged"] > 0
    # a GT-trained policy on detector masks: this frame's mask each step, as every policy compared gets
    timing = a["mask_timing"]
    assert (timing["mask_sync"], timing["mask_tracking"], timing["detector_latency_ms"]) == ("block", "off", 0.0)
    assert timing["mean_mask_age"] == 0.0
    # evaluation seeds are not the training ones
    train_seeds = {e["seed"] for e in read_episode_seeds(run)}
    assert train_seeds and not train_seeds & {e["seed"] for e in a["episode_list"]}
    assert (tmp_path / "e0" / "result.json").is_file()


def read_episode_seeds(run: Path) -> list[dict]:
    """Episode seeds the training actors used, from the actor's seeding rule (stream 'train')."""
    from actors.process import env_seed

    return [{"seed": (env_seed(0, 0, 0, "train") + i) % 2**31} for i in range(50)]


def test_eval_times_out_with_a_clear_message_and_stops_everything(grid, tmp_path):
    # A million 15-step episodes can never be played in 8 s on any machine, so the timeout
    # must fire however fast the reports come (before the fix it was looked at only after
    # 0.5 s without a report, and a steady stream of tiny episodes kept it from ever firing:
    # this evaluation then ran on until the test's own timeout).
    with pytest.raises(EvalError, match=r"timed out after 8 s with \d+/1000000 episodes"):
        evaluate(str(grid["out"] / "onehot-s0"), episodes=1_000_000, actors=1, out_dir=str(tmp_path / "e"),
                 timeout_s=8.0)
    assert not multiprocessing.active_children()


def test_eval_cli_prints_json(grid):
    done = subprocess.run([sys.executable, "-m", "deploy.cli", "eval", str(grid["out"] / "onehot-s0"), "--episodes",
                           "2", "--actors", "1", "--objects", "ood", "--json", "--out", str(grid["out"] / "cli")],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["objects"] == "ood" and result["n_objects"] == 2 and result["mask_source"] == "none"
    assert 0 <= result["touched"]["ci_low"] <= result["touched"]["rate"] <= result["touched"]["ci_high"] <= 1

"""Every committed report under results/ is rebuilt from its committed raw files, and its tables match.

A report's numbers are only as good as the files behind them: each test here copies a
report's raw files (metrics.csv, evaluation result.json, the report's own settings) to a
scratch directory, runs the script that made the report in its rebuild mode, and checks
that every table row comes out as committed. (The CPU grid and goal-image reports have
their own tests: tests/test_eval_report.py.)
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

from protocol.metrics_csv import read_metrics

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"


def table_rows(readme: Path) -> list[str]:
    return [line for line in readme.read_text().splitlines() if line.startswith("|")]


def run_script(*args: str) -> None:
    env = {**os.environ, "MUJOCO_GL": "egl", "MPLBACKEND": "Agg"}
    done = subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]


def harness_args(report: dict) -> list[str]:
    """The committed command's table, budget, seeds and arms (the report says how it was made)."""
    words = shlex.split(report["command"])
    keep, i = [], next(i for i, word in enumerate(words) if word.startswith("--"))  # past the script's name
    while i < len(words):
        if words[i] in ("--out", "--work-dir", "--json"):  # a rebuild writes nothing into results/
            i += 2
            continue
        if words[i] != "--report-only":
            keep.append(words[i])
        i += 1
    return keep


@pytest.mark.parametrize("name", ["time_to_success", "staleness", "ppo_levers", "ppo_levers_2", "two_minute_grasp", "two_minute_grasp_2", "two_minute_grasp_3", "three_objects", "three_objects_lr", "lr_final_8min", "levers_3", "two_minute_grasp_4", "three_objects_4", "two_minute_grasp_5", "main_job_lr", "lr_1e-3", "gt_box_fit", "detector_path_0ms", "detector_path_0ms_more", "late_gt_masks", "late_gt_masks_more", "late_gt_masks_9", "culling_minutes", "late_box_held", "two_minute_grasp_6", "three_objects_5", "two_minute_grasp_7", "three_objects_6"])
def test_time_to_success_tables_rebuild_from_their_runs(tmp_path: Path, name: str) -> None:
    committed = RESULTS / name
    report = json.loads((committed / "report.json").read_text())
    shutil.copytree(committed / "runs", tmp_path / "runs")
    run_script("-m", "benchmarks.experiments.time_to_success", *harness_args(report), "--work-dir", str(tmp_path / "runs"),
               "--out", str(tmp_path / "out"), "--report-only")
    assert table_rows(tmp_path / "out" / "README.md") == table_rows(committed / "README.md")


def test_detector_error_model_table_rebuilds_from_its_evaluations(tmp_path: Path) -> None:
    committed = RESULTS / "detector_error_model"
    out = tmp_path / "out"
    shutil.copytree(committed, out)
    (out / "README.md").unlink()
    run_script("-m", "benchmarks.experiments.detector_error_model", "--rebuild", str(out))
    assert table_rows(out / "README.md") == table_rows(committed / "README.md")


def test_the_error_models_held_out_check_rebuilds_from_the_gdino_rows_evaluations(tmp_path: Path) -> None:
    committed = RESULTS / "detector_error_model"
    if not (committed / "held_out.md").is_file():
        pytest.skip("the held-out check is not committed")
    out = tmp_path / "out"
    out.mkdir()
    shutil.copyfile(committed / "report.json", out / "report.json")
    run_script("-m", "benchmarks.experiments.detector_error_model", "--held-out", "results/gdino_row", "--out", str(out))
    assert table_rows(out / "held_out.md") == table_rows(committed / "held_out.md")
    def fit(path: Path) -> list[str]:
        return [line for line in path.read_text().splitlines() if line.startswith("Fit error")]

    assert fit(out / "held_out.md") == fit(committed / "held_out.md") and fit(out / "held_out.md")


def test_gdino_row_rebuilds_from_its_runs(tmp_path: Path) -> None:
    committed = RESULTS / "gdino_row"
    if not (committed / "report.json").is_file():
        pytest.skip("results/gdino_row is not committed")
    out = tmp_path / "out"
    shutil.copytree(committed, out)
    for made in ("README.md", "success_vs_steps.png", "success_vs_minutes.png"):
        (out / made).unlink()
    run_script("-m", "benchmarks.experiments.gdino_row", "--rebuild", str(out))
    assert table_rows(out / "README.md") == table_rows(committed / "README.md")
    assert (out / "success_vs_steps.png").is_file() and (out / "success_vs_minutes.png").is_file()


def test_joint_velocity_table_holds_what_its_runs_say() -> None:
    # A hand-written table: each of its figures recomputed from the run's metrics.csv and evaluations.
    committed = RESULTS / "joint_velocity"
    rows = {row.split("|")[1]: row for row in table_rows(committed / "README.md")}
    for run, key in (("touch_reward_0.1", "`touch_reward = 0.1`"), ("touch_reward_1", "`touch_reward = 1`")):
        row = next(text for label, text in rows.items() if label.strip().startswith(key))
        metrics = read_metrics(committed / run / "metrics.csv")
        steps = metrics[-1]["env_steps"]
        assert f"{steps / 1000:.0f}k" in row
        first_half = next(r for r in metrics if r["recent_success_rate"] >= 0.5)
        assert f"{first_half['env_steps'] / 1000:.0f}k ({first_half['wall_s']:.0f} s)" in row
        assert f"{metrics[-1]['recent_success_rate']:.2f}" in row
        evals = {}
        for result in (committed / run / "eval").glob("*/result.json"):
            data = json.loads(result.read_text())
            evals[data["objects"]] = (data["success"]["rate"], data["touched"]["rate"])
        cells = re.findall(r"\*{0,2}(\d\.\d\d)\*{0,2} / (\d\.\d\d)", row)
        assert [(float(a), float(b)) for a, b in cells] == [
            (round(evals[o][0], 2), round(evals[o][1], 2)) for o in ("train", "ood")]


def test_the_cpu_grid_count_of_evaluations_is_what_its_runs_hold() -> None:
    held = len(list((RESULTS / "cpu_grid" / "runs").glob("*/eval/*/result.json")))
    assert f"12 runs, {held} evaluations" in (RESULTS / "README.md").read_text()


def test_the_cut_link_soak_report_rebuilds_from_its_json(tmp_path: Path) -> None:
    committed = RESULTS / "cut_link_soak"
    run_script("-m", "benchmarks.reliability.cut_link_soak", "--rebuild", str(committed / "cut_link_soak.json"),
               "--out-md", str(tmp_path / "README.md"))
    assert (tmp_path / "README.md").read_text() == (committed / "README.md").read_text()


@pytest.mark.parametrize("folder", ["soak", "soak/learning_policy_2026-12-23"])
def test_the_soak_reports_rebuild_from_their_json(tmp_path: Path, folder: str) -> None:
    committed = RESULTS / folder
    run_script("-m", "benchmarks.reliability.soak", "--rebuild", str(committed / "soak.json"),
               "--out-md", str(tmp_path / "README.md"))
    assert (tmp_path / "README.md").read_text() == (committed / "README.md").read_text()


def test_the_main_jobs_figures_are_what_its_files_hold() -> None:
    committed = RESULTS / "main_job_2026-12-24"
    text = (committed / "README.md").read_text()
    rows = read_metrics(committed / "metrics.csv")
    first = next(row for row in rows if row["recent_success_rate"] >= 0.5)
    assert f"at {first['wall_s']:.0f} s of the learner's" in text and f"({first['env_steps'] / 1000:.0f}k env steps" in text
    assert f"{rows[-1]['recent_success_rate']:.2f} at the 360 s budget" in text
    finish = json.loads((committed / "finish.json").read_text())["evaluations"]
    for split, words in (("train", "in distribution"), ("ood", "out of distribution")):
        low, high = finish[split]["success_ci"]
        assert f"{words} {finish[split]['success']:.2f} ({'95% CI ' if split == 'train' else ''}{low:.2f}-{high:.2f})" in text


def test_sections_15_and_16s_policy_lags_are_what_the_runs_logged() -> None:
    text = " ".join((RESULTS / "README.md").read_text().split())
    for folder in ("two_minute_grasp_5", "main_job_lr", "lr_1e-3", "gt_box_fit", "detector_path_0ms",
                   "detector_path_0ms_more", "late_gt_masks", "late_gt_masks_more", "late_gt_masks_9",
                   "culling_minutes", "late_box_held", "two_minute_grasp_6", "three_objects_5",
                   "two_minute_grasp_7", "three_objects_6"):
        per_arm: dict[str, list[float]] = {}
        for metrics in sorted((RESULTS / folder / "runs").glob("*/metrics.csv")):
            lags = [row["lag_mean"] for row in read_metrics(metrics) if row["lag_mean"] == row["lag_mean"]]
            per_arm.setdefault(metrics.parent.name.rsplit("-s", 1)[0], []).append(sum(lags) / len(lags))
        assert per_arm, folder
        said = text.split("Policy lag", 1)[1].split(f"`{folder}/` ", 1)[1].split("; `")[0].split(". ")[0]
        for arm, means in per_arm.items():
            assert f"{arm} {sum(means) / len(means):.2f}" in said, (folder, arm, said)


# The replicates at cpu_learn.toml's default that results/README section 16 pools: folder -> {arm there: arm}.
DEFAULT_REPLICATES = {
    "two_minute_grasp_4": {"latest_pose+c16e8": "latest_pose"},
    "two_minute_grasp_5": {"gt_local": "gt_local", "latest_pose": "latest_pose"},
    "main_job_lr": {"latest_pose": "latest_pose"},
    "lr_1e-3": {"gt_local": "gt_local", "latest_pose": "latest_pose"},
    "gt_box_fit": {"gt_local": "gt_local", "latest_pose": "latest_pose"},
    "detector_path_0ms": {"gt_local": "gt_local", "latest_pose": "latest_pose"},
    "detector_path_0ms_more": {"latest_pose": "latest_pose"},
    "late_gt_masks": {"gt_local": "gt_local", "latest_pose": "latest_pose"},
    "late_gt_masks_more": {"gt_local": "gt_local", "latest_pose": "latest_pose"},
    "late_gt_masks_9": {"gt_local": "gt_local"},
}


def section_16_text() -> str:
    """results/README.md's section 16 (and on), its whitespace made single spaces."""
    return " ".join((RESULTS / "README.md").read_text().split("## 16.", 1)[1].split())


def test_section_16s_pooled_seeds_are_what_the_reports_hold() -> None:
    text = section_16_text()
    minutes: dict[str, list[float]] = {}
    missed: dict[str, int] = {}
    for folder, arms in DEFAULT_REPLICATES.items():
        report = json.loads((RESULTS / folder / "report.json").read_text())
        for there, arm in arms.items():
            for seed in report["arms"][there]["seeds"].values():
                # A seed not at 0.5 by the budget counts as the budget: the mean is then a lower bound.
                minutes.setdefault(arm, []).append(seed["minutes_to_half"] or report["budget"]["minutes"])
                missed[arm] = missed.get(arm, 0) + (seed["minutes_to_half"] is None)
    for arm, values in minutes.items():
        within = sum(value <= 2.0 for value in values)
        said = f"`{arm}` has run {len(values)} seeds: mean {sum(values) / len(values):.2f} minutes, {within} within 2"
        if missed[arm]:
            said += f", {missed[arm]} not at 0.5 by 4 minutes (counted as 4)"
        assert said in text, said


def test_section_16s_box_fit_figures_are_what_the_benchmark_wrote() -> None:
    text = section_16_text()
    figures = json.loads((RESULTS / "benchmarks" / "gt_box_fit.json").read_text())["figures"]
    share = {fit: figures[f"noise_1/{fit}"] for fit in ("corners", "outline")}
    assert (f"within 5 cm of the goal, the corners' mask covers {share['corners']['0.00-0.05 m']['mask_share']:.2f} of "
            f"the 48 px image, the outline's {share['outline']['0.00-0.05 m']['mask_share']:.2f}") in text
    assert (f"from 5 to 10 cm, {share['corners']['0.05-0.10 m']['mask_share']:.2f} against "
            f"{share['outline']['0.05-0.10 m']['mask_share']:.2f}") in text
    one = figures["boxes_us/1_objects"]
    assert f"({one['outline']:.0f} against {one['corners']:.0f} us)" in text


def success_at(metrics: Path, env_steps: int) -> float:
    """The run's success (last 100 episodes) at its first update with at least ``env_steps``."""
    return next(row["recent_success_rate"] for row in read_metrics(metrics) if row["env_steps"] >= env_steps)


def late_mask_seeds(folders: tuple[str, ...]) -> dict[str, list[dict]]:
    """arm -> its seeds' figures over ``folders`` in order, each with the path of its metrics.csv."""
    seeds: dict[str, list[dict]] = {}
    for folder in folders:
        report = json.loads((RESULTS / folder / "report.json").read_text())
        for arm, figures in report["arms"].items():
            for seed in figures["seeds"].values():
                metrics = RESULTS / folder / "runs" / Path(seed["metrics"]).parent.name / "metrics.csv"
                seeds.setdefault(arm, []).append(dict(seed, metrics=metrics))
    return seeds


def test_section_17s_tables_are_what_the_late_mask_runs_hold() -> None:
    text = " ".join((RESULTS / "README.md").read_text().split("## 17.", 1)[1].split())
    for arm, runs in late_mask_seeds(("late_gt_masks", "late_gt_masks_more")).items():
        steps = [run["steps_to_half"] for run in runs]
        reached = [s for s in steps if s is not None]
        per_seed = " / ".join("-" if s is None else f"{s / 1000:.0f}" for s in steps)
        mean = f"{sum(reached) / len(reached) / 1000:.0f}k" + ("" if len(reached) == len(steps) else f" ({len(reached)} of {len(steps)})")
        at = [sum(success_at(run["metrics"], k) for run in runs) / len(runs) for k in (100_000, 140_000)]
        budget = sum(run["success_at_budget"] for run in runs) / len(runs)
        rate = sum(run["steps_per_s"] for run in runs) / len(runs)
        row = f"| `{arm}` | {per_seed} | {mean} | {at[0]:.2f} / {at[1]:.2f} | {budget:.2f} | {rate:.0f} |"
        assert row in text, row
    for arm, runs in late_mask_seeds(("late_gt_masks", "late_gt_masks_more", "late_gt_masks_9")).items():
        if arm not in ("gt_local", "gt_late_pose"):
            continue
        steps = sorted(run["steps_to_half"] for run in runs)
        per_seed = " / ".join(f"{run['steps_to_half'] / 1000:.0f}" for run in runs)
        median = steps[len(steps) // 2]
        at = [sum(success_at(run["metrics"], k) for run in runs) / len(runs) for k in (100_000, 140_000)]
        row = (f"| `{arm}` | {per_seed} | {sum(steps) / len(steps) / 1000:.0f}k; {median / 1000:.0f}k | "
               f"{at[0]:.2f} / {at[1]:.2f} |")
        assert row in text, row


@pytest.mark.parametrize("section, folder", [("18", "culling_minutes"), ("21", "two_minute_grasp_6"), ("21", "three_objects_5"),
                                             ("24", "two_minute_grasp_7"), ("24", "three_objects_6")])
def test_a_minutes_tables_rows_are_what_its_runs_hold(section: str, folder: str) -> None:
    text = " ".join((RESULTS / "README.md").read_text().split(f"## {section}.", 1)[1].split())
    report = json.loads((RESULTS / folder / "report.json").read_text())
    for arm, figures in report["arms"].items():
        seeds = [figures["seeds"][k] for k in sorted(figures["seeds"], key=int)]

        def mean(key: str, seeds: list[dict] = seeds) -> float:
            return sum(seed[key] for seed in seeds) / len(seeds)

        reached = [seed for seed in seeds if seed["steps_to_half"] is not None]
        # A seed not at 0.5 by the budget shows as "-"; the means are then of the seeds that were.
        part = "" if len(reached) == len(seeds) else f" ({len(reached)} of {len(seeds)})"
        minutes = " / ".join("-" if seed["minutes_to_half"] is None else f"{seed['minutes_to_half']:.2f}" for seed in seeds)
        steps = " / ".join("-" if seed["steps_to_half"] is None else f"{seed['steps_to_half'] / 1000:.0f}" for seed in seeds)
        row = (f"| `{arm}` | {minutes} | {mean('minutes_to_half', reached):.2f}{part} | {steps} | "
               f"{mean('steps_to_half', reached) / 1000:.0f}k{part} | {mean('steps_per_s'):.0f} | {mean('success_at_budget'):.2f} |")
        assert row in text, row


def test_section_19s_table_is_what_the_held_box_runs_hold() -> None:
    text = " ".join((RESULTS / "README.md").read_text().split("## 19.", 1)[1].split())
    for arm, runs in late_mask_seeds(("late_box_held",)).items():
        steps = [run["steps_to_half"] for run in runs]
        reached = [s for s in steps if s is not None]
        per_seed = " / ".join("-" if s is None else f"{s / 1000:.0f}" for s in steps)
        mean = f"{sum(reached) / len(reached) / 1000:.0f}k" + ("" if len(reached) == len(steps) else f" ({len(reached)} of {len(steps)})")
        minutes = " / ".join("-" if run["minutes_to_half"] is None else f"{run['minutes_to_half']:.2f}" for run in runs)
        at = [sum(success_at(run["metrics"], k) for run in runs) / len(runs) for k in (100_000, 140_000)]
        budget = sum(run["success_at_budget"] for run in runs) / len(runs)
        rate = sum(run["steps_per_s"] for run in runs) / len(runs)
        row = f"| `{arm}` | {per_seed} | {mean} | {minutes} | {at[0]:.2f} / {at[1]:.2f} | {budget:.2f} | {rate:.0f} |"
        assert row in text, row


def test_section_20s_collect_only_table_is_what_its_files_hold() -> None:
    text = " ".join((RESULTS / "README.md").read_text().split("## 20.", 1)[1].split())
    for name in ("system_throughput_cpu_learn", "system_throughput_cpu_learn_2", "system_throughput_cpu_learn_5rounds"):
        record = json.loads((RESULTS / "benchmarks" / f"{name}.json").read_text())
        figures, commit = record["figures"], record["provenance"]["commit"][:7]
        cells = []
        for n in (2, 4):
            rounds = [figures[f"collect_only_over_bare_{n}_round{r}"] for r in range(figures["rounds"])]
            cells.append(f"{figures[f'collect_only_over_bare_{n}']:.2f} ({min(rounds):.2f}-{max(rounds):.2f})")
        learner = " / ".join(f"{figures[f'collect_only_role_cpu_us_per_step_learner_{n}']:.0f}" for n in (2, 4))
        row = f"| {figures['rounds']} | {cells[0]} | {cells[1]} | {learner} |"
        assert f"`{name}.json` ({commit}" in text and row in text, (name, row)


def collect_interleaved_rows(name: str, counts: tuple[int, ...]) -> list[str]:
    """Section 22's rows of one ``collect_interleaved`` file: each arm at each of ``counts`` actors."""
    record = json.loads((RESULTS / "benchmarks" / f"{name}.json").read_text())
    figures, commit = record["figures"], record["provenance"]["commit"][:7]
    # Each file's own settings are Zenoh over TCP, beside shared memory (--against), until
    # cpu_learn.toml turned shared memory on: then the file sets TCP beside it.
    shared_first = figures.get("against_setting") == "zenoh.shared_memory=false"
    arms = (("", "shared memory"), ("against_", "TCP")) if shared_first else (("", "TCP"), ("against_", "shared memory"))
    rows = []
    for n in counts:
        for prefix, arm in arms:
            if f"{prefix}cpu_ratio_{n}" not in figures:
                continue

            def at(key: str, prefix: str = prefix, n: int = n) -> float:
                return figures[f"{prefix}{key}_{n}"]

            rows.append(f"| `{name}.json` ({commit}) | {arm} | {n} | {at('cpu_ratio'):.3f} | {at('wall_ratio'):.3f} | "
                        f"{at('system_cpu_us_per_step'):.0f} / {at('bare_cpu_us_per_step'):.0f} | "
                        f"{at('actors_cpu_us_per_step_main_rest'):.0f} | {at('role_cpu_us_per_step_learner'):.0f} | "
                        f"{at('actors_cpu_us_per_step_send'):.0f} + {at('actors_cpu_us_per_step_other_threads'):.0f} |")
    return rows


# The 2-actor runs of collect_interleaved_shm_2 ran beside a profile: section 22 leaves them out.
SECTION_22_FILES = (("collect_interleaved_before", (2, 4)), ("collect_interleaved", (2, 4)),
                    ("collect_interleaved_shm", (2, 4)), ("collect_interleaved_shm_2", (4,)),
                    ("collect_interleaved_shm_3", (2, 4)), ("collect_interleaved_shm_default", (2, 4)))


def test_section_22s_interleaved_collect_only_table_is_what_its_files_hold() -> None:
    text = " ".join((RESULTS / "README.md").read_text().split("## 22.", 1)[1].split("\n## ", 1)[0].split())
    rows = [row for name, counts in SECTION_22_FILES for row in collect_interleaved_rows(name, counts)]
    assert len(rows) == 18
    for row in rows:
        assert row in text, row


def test_section_22s_env_step_figures_are_what_the_env_benchmark_wrote() -> None:
    text = " ".join((RESULTS / "README.md").read_text().split("## 22.", 1)[1].split())
    figures = json.loads((RESULTS / "benchmarks" / "env_speed_envs4_2.json").read_text())["figures"]
    bare = [figures[f"envs4_{mode}_env_cost_over_bare_cpu"] for mode in ("ee_delta", "joint_velocity")]
    culled = [figures[f"envs4_{mode}_env_cost_over_culled_bare_cpu"] for mode in ("ee_delta", "joint_velocity")]
    assert f"{bare[0]:.2f}x its floor with end-effector control and {bare[1]:.2f}x with joint velocities" in text
    assert f"Against the culled bare render it is {culled[0]:.2f}x and {culled[1]:.2f}x" in text


def test_section_23s_ppo_ceiling_table_and_ratios_are_what_the_files_hold() -> None:
    text = " ".join((RESULTS / "README.md").read_text().split("## 23.", 1)[1].split("\n## ", 1)[0].split())
    figures = json.loads((RESULTS / "benchmarks" / "ppo_ceiling.json").read_text())["figures"]
    for side, label in (("ours", "ours (`learner.ppo.ppo_update`)"), ("sb3", "SB3 (`PPO.train`)")):

        def part(name: str, rate: bool = True, side: str = side) -> str:
            cell = f"{figures[f'{side}_{name}_cpu_s']:.3f} s ({figures[f'{side}_{name}_share']:.0%})"
            return cell + (f", {figures[f'{side}_{name}_gflops']:.0f} GFLOP/s" if rate else "")

        row = (f"| {label} | {figures[f'{side}_update_cpu_s']:.3f} | {part('convolutions')} | {part('linear')} | "
               f"{part('rest', rate=False)} |")
        assert row in text, row
    assert f"so {figures['ratio_ours_over_sb3_cpu_median']:.2f}x in this run" in text
    assert f"One large product runs at {figures['large_product_gflops']:.0f} GFLOP/s" in text
    assert (f"With all of the rest free, ours would be {figures['ceiling_ratio_rest_free']:.2f}x**; with half of "
            f"it, {figures['ratio_if_rest_halved']:.2f}x") in text
    runs = [json.loads((RESULTS / "benchmarks" / f"ppo_update_avx2_{i}.json").read_text()) for i in (2, 3, 4)]
    ratios = [f"{run['figures']['ratio_ours_over_sb3_median']:.2f}x" for run in runs]
    assert f"{ratios[0]} (`ppo_update_avx2_2.json`, at `{runs[0]['provenance']['commit'][:7]}`), then {ratios[1]} and {ratios[2]}" in text
    medians = {side: ", ".join(f"{statistics.median(run['figures']['runs_s'][side]):.2f}" for run in runs)
               for side in ("sb3", "ours")}
    sb3, ours = (m.rsplit(", ", 1) for m in (medians["sb3"], medians["ours"]))
    assert f"medians were {sb3[0]} and {sb3[1]} s, against ours' {ours[0]} and {ours[1]} s" in text


def test_section_23s_further_ceiling_runs_are_what_their_files_hold() -> None:
    text = " ".join((RESULTS / "README.md").read_text().split("## 23.", 1)[1].split("\n## ", 1)[0].split())
    records = [json.loads((RESULTS / "benchmarks" / f"ppo_ceiling_{i}.json").read_text()) for i in (2, 3)]
    first, second = (record["figures"] for record in records)
    rates = [f[f"ours_{part}_gflops"] for f in (first, second) for part in ("convolutions", "linear")]
    assert (f"at `{records[0]['provenance']['commit'][:7]}`, where the large product's rate is the fastest of one "
            f"measured before each pair of runs): ours {first['ratio_ours_over_sb3_cpu_median']:.2f}x and "
            f"{second['ratio_ours_over_sb3_cpu_median']:.2f}x SB3, with the rest free "
            f"{first['ceiling_ratio_rest_free']:.2f}x and {second['ceiling_ratio_rest_free']:.2f}x; our products at "
            f"{min(rates):.0f}-{max(rates):.0f} GFLOP/s against one large product's "
            f"{first['large_product_gflops']:.0f} and {second['large_product_gflops']:.0f}.") in text
    ceilings = [json.loads((RESULTS / "benchmarks" / name).read_text())["figures"]["ceiling_ratio_rest_free"]
                for name in ("ppo_ceiling.json", "ppo_ceiling_2.json", "ppo_ceiling_3.json")]
    assert f"the three ceiling runs give {min(ceilings):.2f}-{max(ceilings):.2f}x" in text


def test_the_readmes_headline_minutes_with_shared_memory_are_what_the_runs_hold() -> None:
    text = " ".join((ROOT / "README.md").read_text().split())

    def mean_minutes(folder: str, arm: str) -> float:
        seeds = json.loads((RESULTS / folder / "report.json").read_text())["arms"][arm]["seeds"].values()
        return sum(seed["minutes_to_half"] for seed in seeds) / len(seeds)

    within = sum(seed["minutes_to_half"] <= 2.0
                 for arm in ("gt_local", "latest_pose")
                 for seed in json.loads((RESULTS / "two_minute_grasp_7" / "report.json").read_text())["arms"][arm]["seeds"].values())
    assert (f"{mean_minutes('two_minute_grasp_7', 'gt_local'):.2f} and {mean_minutes('two_minute_grasp_7', 'latest_pose'):.2f} "
            f"minutes, {['none', 'one', 'two', 'three', 'four', 'five', 'six', 'seven', 'eight'][within]} of eight runs within 2 "
            f"(`results/two_minute_grasp_7/`), and three objects in {mean_minutes('three_objects_6', 'latest_pose'):.2f}") in text


def test_section_25s_env_step_table_is_what_the_env_benchmark_wrote() -> None:
    text = " ".join((RESULTS / "README.md").read_text().split("## 25.", 1)[1].split("\n## ", 1)[0].split())
    ratios: dict[str, list[float]] = {"ee_delta": [], "joint_velocity": []}
    for name in ("env_speed_envs8_avx2", "env_speed_envs8_avx2_2", "env_speed_envs8_avx2_3"):
        figures = json.loads((RESULTS / "benchmarks" / f"{name}.json").read_text())["figures"]
        cells = []
        for mode in ratios:
            floor = min(figures[f"envs8_{mode}_cpu_ms_bare_by_env"], figures[f"envs8_{mode}_cpu_ms_bare_in_runs"])
            ratio = figures[f"envs8_{mode}_env_cost_over_bare_cpu"]
            ratios[mode].append(ratio)
            cells.append(f"{figures[f'envs8_{mode}_cpu_ms_two_runs']:.3f} / {floor:.3f} | {ratio:.3f}")
        row = f"| `{name}.json` | {cells[0]} | {cells[1]} |"
        assert row in text, row
    ee, joint = (statistics.median(values) for values in ratios.values())
    assert f"medians {ee:.3f}x with end-effector control and {joint:.3f}x with joint velocities" in text

"""``gcrl report RUNS... [--out DIR]``: the paper's figure and tables from run directories.

(It also holds the statistics of a single evaluation that ``gcrl eval`` prints: Wilson
intervals and the per-goal / detector-outcome summary of a list of episodes.)

RUNS are run directories, or directories holding them (an experiment's output dir).
Runs are grouped by the experiment's mode (``experiment_run.json``) or, for runs started
by hand, by goal conditioning read from their config; seeds are the runs of a group.

- ``curves.png`` (and ``return.png``, ``length.png``, ``success.png``): mean and standard
  error over seeds of the episode return, episode length and success rate (last 100
  episodes, as the learner logs them) against environment steps. Seeds are put on one
  step grid (the union of their logged steps, inside the range every seed reached) by
  linear interpolation.
- ``README.md``: Table 1 (goal conditioning x in / out of distribution) and Table 2
  (trained with GT or detector masks, evaluated with detector masks: in distribution, and
  out of distribution with 1, 2, 3 objects), ours as mean +- standard error over seeds of
  each seed's evaluation success rate, with the paper's numbers beside them; and the
  detector's box outcomes for the detector-mask evaluations. ``report.json`` has it all.
- ``--with-raw``: each run's small raw files (config, ``metrics.csv``, the runner's marks,
  every evaluation's ``result.json`` and settings) go to ``OUT/runs/<run>/``, so a report
  that is committed carries what it was made from, and ``gcrl report OUT/runs`` makes it
  again. Checkpoints, logs and MCAP archives stay behind.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from protocol.config import GOAL_CONDITIONS, trained_masks
from protocol.metric_names import Episodes
from protocol.metric_names import Learner as L
from protocol.metrics_csv import read_metrics

# The paper's grasp success (single-pad contact), ../shared/reference/facts.md section 1.
PAPER_TABLE1 = {"onehot": (0.13, 0.20), "image": (0.62, 0.28), "gt_mask": (0.89, 0.90)}
PAPER_TABLE2 = {"gt_mask": (0.90, 0.82, 0.79, 0.67), "detector_mask": (0.21, 0.28, 0.22, 0.24)}
ROW_NAMES = {"onehot": "one-hot vector", "image": "goal image", "gt_mask": "GT mask",
             "detector_mask": "detector mask"}
CURVES = [("return", "episode return", [Episodes.RECENT_RETURN, Episodes.RETURN]),
          ("length", "episode length (steps)", [Episodes.RECENT_LENGTH, Episodes.LENGTH]),
          ("success", "success rate, single pad (both pads dashed)", [Episodes.RECENT_TOUCHED_RATE, Episodes.TOUCHED_RATE])]
BOTH_PADS = [Episodes.RECENT_SUCCESS_RATE, Episodes.SUCCESS_RATE]  # the success panel's dashed line


# What a run directory holds that the report is made from (small text files).
RAW_FILES = ("config.toml", "metrics.csv", "experiment_run.json", "harness_run.json")
RAW_EVAL_FILES = ("result.json", "eval_config.json")


# --- reading runs -----------------------------------------------------------------------
def find_runs(paths: list[str | Path]) -> list[Path]:
    runs: list[Path] = []
    for path in map(Path, paths):
        if not path.is_dir():
            raise FileNotFoundError(f"{path} is not a directory (give run directories or an experiment's output dir)")
        if (path / "metrics.csv").is_file() or (path / "config.toml").is_file():
            runs.append(path)
        else:
            runs.extend(sorted(p for p in path.iterdir() if p.is_dir() and (p / "config.toml").is_file()))
    if not runs:
        raise FileNotFoundError(f"no run directories (with config.toml) under {', '.join(map(str, paths))}")
    return runs


def goal_kind(config: dict[str, Any], where: str = "") -> str:
    """onehot, image, gt_mask or detector_mask, from a run's saved config (resolved as the run
    resolved it, so a setting it left out has the default the run had)."""
    from protocol.config import SystemConfig
    from protocol.config_loading import ConfigError, resolve_config

    try:
        return resolve_config(SystemConfig, settings=config).goal_condition
    except ConfigError as exc:
        raise ConfigError(f"{where or 'a run'}'s config: {exc}") from None


def load_run(path: Path) -> dict[str, Any]:
    from protocol.config_loading import read_toml

    config = read_toml(path / "config.toml") if (path / "config.toml").is_file() else {}
    mark = json.loads((path / "experiment_run.json").read_text()) if (path / "experiment_run.json").is_file() else {}
    kind = goal_kind(config, str(path / "config.toml"))
    evals = []
    for result in sorted(path.glob("eval/*/result.json")):
        evaluation = json.loads(result.read_text())
        settings = result.parent / "eval_config.json"  # for the detector's error settings in the caption
        evaluation["detector_config"] = json.loads(settings.read_text()).get("detector", {}) if settings.is_file() else {}
        evals.append(evaluation)
    return {"path": path, "kind": kind, "group": mark.get("group", kind), "seed": config.get("run", {}).get("seed", 0),
            "metrics": read_metrics(path / "metrics.csv"), "evals": evals, "mark": mark}


# --- statistics of one evaluation (what gcrl eval prints) -------------------------------
def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (0, 1 when there are no trials)."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denominator = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def rate(successes: int, n: int) -> dict[str, float]:
    low, high = wilson_interval(successes, n)
    return {"rate": successes / n if n else float("nan"), "ci_low": low, "ci_high": high, "n": n}


def summarize(episodes: list[Any]) -> dict[str, Any]:
    """Both success criteria (overall and per goal), return, length, detector outcomes."""
    def block(group: list[Any]) -> dict[str, Any]:
        n = len(group)
        return {
            "episodes": n,
            "success": rate(sum(e.success for e in group), n),
            "touched": rate(sum(e.touched for e in group), n),
            "episode_return": sum(e.episode_return for e in group) / n if n else float("nan"),
            "episode_length": sum(e.length for e in group) / n if n else float("nan"),
        }

    result = block(episodes)
    result["per_goal"] = {g: block([e for e in episodes if e.goal == g]) for g in sorted({e.goal for e in episodes})}
    on_goal = sum(e.detector_on_goal for e in episodes)
    on_distractor = sum(e.detector_on_distractor for e in episodes)
    missing = sum(e.detector_missing for e in episodes)
    judged = on_goal + on_distractor + missing
    failures = [e for e in episodes if not e.touched]

    def mostly_on_goal(e: Any) -> bool:
        seen = e.detector_on_goal + e.detector_on_distractor + e.detector_missing
        return seen > 0 and e.detector_on_goal / seen >= 0.5

    result["detector"] = {
        "replies_judged": judged,
        "on_goal": on_goal / judged if judged else float("nan"),
        "on_distractor": on_distractor / judged if judged else float("nan"),
        "missing": missing / judged if judged else float("nan"),
        "failures": len(failures),
        "failures_detector_on_goal": sum(mostly_on_goal(e) for e in failures),
        "failures_detector_wrong": sum(not mostly_on_goal(e) for e in failures),
        "mask_timeouts": sum(e.mask_timeouts for e in episodes),
    }
    return result


def timing_settings(evaluation: dict[str, Any]) -> str:
    """An evaluation's mask timing in words, e.g. 'latest, 120 ms a call'."""
    timing = evaluation.get("mask_timing")
    if not timing:  # a result from before timings were recorded
        sync = evaluation.get("mask_sync", "")
        return f"{sync} (timing not recorded)" if sync else "-"
    sync = timing["mask_sync"]
    text = sync + (f" (at most {timing['max_mask_age']} steps old)" if sync == "bounded" else "")
    if sync in ("latest", "bounded") and "detector_latency_ms" in timing:
        per_image = timing.get("detector_latency_per_image_ms", 0.0)
        text += f", {timing['detector_latency_ms']:g} ms a call" + (f" + {per_image:g} ms an image" if per_image else "")
    if timing.get("mask_tracking", "off") != "off":
        text += f", tracked ({timing['mask_tracking']})"
    return text


def timing_text(evaluation: dict[str, Any]) -> str:
    """The settings and the mask age measured, e.g. 'latest, 120 ms a call, mean age 19.6 steps'."""
    timing = evaluation.get("mask_timing")
    age = f", mean age {timing['mean_mask_age']:.1f} steps" if timing else ""
    return timing_settings(evaluation) + age


# --- statistics over seeds -------------------------------------------------------------
def mean_se(values: list[float]) -> tuple[float, float, int]:
    """Mean and standard error (sample std / sqrt n; NaN for one value) of finite values."""
    v = np.array([x for x in values if x is not None and math.isfinite(x)], float)
    if len(v) == 0:
        return float("nan"), float("nan"), 0
    se = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else float("nan")
    return float(v.mean()), se, len(v)


def series(rows: list[dict[str, float]], keys: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(env_steps, value) of the first key the rows carry, NaN rows dropped."""
    for key in keys:
        points = [(r[L.ENV_STEPS], r[key]) for r in rows
                  if math.isfinite(r.get(key, math.nan)) and math.isfinite(r.get(L.ENV_STEPS, math.nan))]
        if points:
            return np.array([p[0] for p in points]), np.array([p[1] for p in points])
    return np.zeros(0), np.zeros(0)


def aggregate_curves(curves: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, np.ndarray]:
    """Mean and standard error over seeds on a common step grid -> {steps, mean, se, n}."""
    curves = [(x, y) for x, y in curves if len(x)]
    if not curves:
        return {"steps": np.zeros(0), "mean": np.zeros(0), "se": np.zeros(0), "n": np.zeros(0)}
    low, high = max(x.min() for x, _ in curves), min(x.max() for x, _ in curves)
    grid = np.unique(np.concatenate([x for x, _ in curves]))
    grid = grid[(grid >= low) & (grid <= high)]
    values = np.stack([np.interp(grid, x, y) for x, y in curves])
    n = len(curves)
    se = values.std(axis=0, ddof=1) / math.sqrt(n) if n > 1 else np.full(len(grid), np.nan)
    return {"steps": grid, "mean": values.mean(axis=0), "se": se, "n": np.full(len(grid), n)}


def pick_eval(run: dict[str, Any], objects: str, mask_source: str | None, n_objects: int | None) -> dict | None:
    """The run's evaluation with these settings (``None``: any; largest n_objects when n is None).

    Several matches: stochastic actions first (the paper's protocol), then most episodes.
    """
    found = [e for e in run["evals"] if e["objects"] == objects
             and (mask_source is None or e["mask_source"] == mask_source)
             and (n_objects is None or e["n_objects"] == n_objects)]
    if n_objects is None and found:
        top = max(e["n_objects"] for e in found)
        found = [e for e in found if e["n_objects"] == top]
    found.sort(key=lambda e: (not e["deterministic"], e["episodes"]), reverse=True)
    return found[0] if found else None


def cell(runs: list[dict[str, Any]], objects: str, mask_source: str | None, n_objects: int | None,
         criterion: str = "touched") -> dict[str, Any]:
    """One table cell: per-seed success rates -> mean, SE, best seed, episodes, the evals used."""
    evals = [(r, pick_eval(r, objects, mask_source, n_objects)) for r in runs]
    evals = [(r, e) for r, e in evals if e is not None]
    rates = [e[criterion]["rate"] for _, e in evals]
    mean, se, n = mean_se(rates)
    return {"mean": mean, "se": se, "seeds": n, "best": max(rates) if rates else float("nan"),
            "episodes": sum(e["episodes"] for _, e in evals), "evals": [e for _, e in evals],
            "n_objects": sorted({e["n_objects"] for _, e in evals})}


def fmt(c: dict[str, Any]) -> str:
    if c["seeds"] == 0:
        return "-"
    se = f" ± {c['se']:.2f}" if math.isfinite(c["se"]) else ""
    return f"{c['mean']:.2f}{se} (best {c['best']:.2f}, {c['seeds']} seed{'s' if c['seeds'] > 1 else ''})"


# --- tables -----------------------------------------------------------------------------
def groups_of(runs: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    order = list(GOAL_CONDITIONS)
    groups: dict[str, list[dict[str, Any]]] = {}
    for run in sorted(runs, key=lambda r: (order.index(r["kind"]) if r["kind"] in order else 9, r["group"], r["seed"])):
        groups.setdefault(run["group"], []).append(run)
    return groups


def table1(groups: dict[str, list[dict[str, Any]]]) -> tuple[str, list[dict[str, Any]]]:
    lines = ["| Goal conditioning | In distribution: ours | both pads | paper | Out of distribution: ours "
             "| both pads | paper |", "|---|---|---|---|---|---|---|"]
    rows = []
    for group, runs in groups.items():
        kind = runs[0]["kind"]
        trained = trained_masks(kind)
        cells = [cell(runs, "train", trained, None), cell(runs, "train", trained, None, "success"),
                 cell(runs, "ood", trained, None), cell(runs, "ood", trained, None, "success")]
        paper = PAPER_TABLE1.get(kind, (None, None))
        name = ROW_NAMES.get(kind, kind) + ("" if group == kind else f" ({group})")
        lines.append(f"| {name} | {fmt(cells[0])} | {fmt(cells[1])} | {_paper(paper[0])} | {fmt(cells[2])} "
                     f"| {fmt(cells[3])} | {_paper(paper[1])} |")
        rows.append({"group": group, "kind": kind, "in": cells[0], "in_both_pads": cells[1],
                     "ood": cells[2], "ood_both_pads": cells[3], "paper": paper})
    return "\n".join(lines), rows


def table2(groups: dict[str, list[dict[str, Any]]]) -> tuple[str, list[dict[str, Any]]]:
    lines = ["| Policy trained with | In distribution | OOD, 1 object | OOD, 2 objects | OOD, 3 objects "
             "| mask timing |", "|---|---|---|---|---|---|"]
    rows = []
    for group, runs in groups.items():
        kind = runs[0]["kind"]
        if kind not in PAPER_TABLE2:
            continue
        cells = [cell(runs, "train", "detector", None)] + [cell(runs, "ood", "detector", n) for n in (1, 2, 3)]
        paper = PAPER_TABLE2[kind]
        name = {"gt_mask": "GT masks", "detector_mask": "detector masks"}[kind] + (
            "" if group == kind else f" ({group})")
        timings = sorted({timing_settings(e) for c in cells for e in c["evals"]})  # of every evaluation behind it
        ages = [e["mask_timing"]["mean_mask_age"] for c in cells for e in c["evals"] if e.get("mask_timing")]
        timing = "; ".join(timings) + (f", mean age {sum(ages) / len(ages):.1f} steps" if ages else "")
        lines.append(f"| {name} | " + " | ".join(f"{fmt(c)}; paper {p:.2f}" for c, p in zip(cells, paper))
                     + f" | {timing or '-'} |")
        rows.append({"group": group, "kind": kind, "cells": cells, "paper": paper, "mask_timing": timings})
    settings = {t for row in rows for t in row["mask_timing"]}
    if len(settings) > 1:
        lines += ["", f"**Not comparable**: the rows were evaluated with different mask timings ({'; '.join(sorted(settings))}); "
                  "evaluate every policy with the same `gcrl eval --mask-sync` (and `--detector-latency-ms`)."]
    return "\n".join(lines), rows


def detector_table(rows2: list[dict[str, Any]]) -> str:
    lines = ["| Policy trained with | evaluation | replies | box on goal | on a distractor | missing "
             "| failures: detector on goal / wrong |", "|---|---|---|---|---|---|---|"]
    labels = ["in distribution", "OOD, 1 object", "OOD, 2 objects", "OOD, 3 objects"]
    for row in rows2:
        for label, c in zip(labels, row["cells"]):
            det = [e["detector"] for e in c["evals"]]
            replies = sum(d["replies_judged"] for d in det)
            if not replies:
                continue

            def share(key: str, det: list = det, replies: int = replies) -> float:
                return sum(d[key] * d["replies_judged"] for d in det) / replies

            lines.append(f"| {row['group']} | {label} | {replies} | {share('on_goal'):.2f} | "
                         f"{share('on_distractor'):.2f} | {share('missing'):.2f} | "
                         f"{sum(d['failures_detector_on_goal'] for d in det)} / "
                         f"{sum(d['failures_detector_wrong'] for d in det)} |")
    return "\n".join(lines)


def _paper(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


# --- plots ------------------------------------------------------------------------------
def plot_curves(groups: dict[str, list[dict[str, Any]]], out: Path) -> dict[str, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter

    figures: dict[str, Any] = {}
    combined, axes = plt.subplots(1, 3, figsize=(16, 4.5))
    for (name, label, keys), ax_all in zip(CURVES, axes):
        single, ax = plt.subplots(figsize=(6.5, 4.5))
        for group, runs in groups.items():
            agg = aggregate_curves([series(r["metrics"], keys) for r in runs])
            figures[f"{name}/{group}"] = {k: v.tolist() for k, v in agg.items()}
            if not len(agg["steps"]):
                continue
            for target in (ax, ax_all):
                line, = target.plot(agg["steps"], agg["mean"], label=f"{group} (n={int(agg['n'][0])})")
                if np.isfinite(agg["se"]).any():
                    target.fill_between(agg["steps"], agg["mean"] - agg["se"], agg["mean"] + agg["se"],
                                        color=line.get_color(), alpha=0.25)
                if name == "success":
                    both = aggregate_curves([series(r["metrics"], BOTH_PADS)
                                             for r in runs])
                    target.plot(both["steps"], both["mean"], color=line.get_color(), linestyle="--")
        for target in (ax, ax_all):
            target.set_xlabel("environment steps")
            target.xaxis.set_major_formatter(EngFormatter(sep=""))
            target.set_ylabel(label)
            target.grid(alpha=0.3)
            if target.get_legend_handles_labels()[0]:
                target.legend(fontsize=8)
        ax.set_title(f"{label}: mean ± s.e. over seeds")
        single.tight_layout()
        single.savefig(out / f"{name}.png", dpi=100)
        plt.close(single)
    combined.suptitle("mean ± standard error over seeds (last 100 episodes at each update)")
    combined.tight_layout()
    combined.savefig(out / "curves.png", dpi=100)
    plt.close(combined)
    return figures


# --- the report ---------------------------------------------------------------------------
def copy_raw_files(run_dirs: list[Path], out: Path) -> list[Path]:
    """Copy each run's RAW_FILES and evaluations' RAW_EVAL_FILES to ``out/<run name>/``."""
    names = [p.name for p in run_dirs]
    clashes = sorted({n for n in names if names.count(n) > 1})
    if clashes:
        raise ValueError(f"runs named {clashes} come from more than one directory; --with-raw keeps runs by "
                         "name, so report those directories separately")
    copied = []
    for run_dir in run_dirs:
        if (out / run_dir.name).resolve() == run_dir.resolve():
            continue  # reporting from the raw copy itself
        sources = [run_dir / name for name in RAW_FILES]
        sources += [e / name for e in sorted(run_dir.glob("eval/*")) for name in RAW_EVAL_FILES]
        for source in sources:
            if source.is_file():
                target = out / run_dir.name / source.relative_to(run_dir)
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(source, target)
                copied.append(target)
    return copied


def make_report(paths: list[str | Path], out: str | Path, with_raw: bool = False) -> dict[str, Any]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run_dirs = find_runs(paths)
    if with_raw:
        copy_raw_files(run_dirs, out / "runs")
    runs = [load_run(p) for p in run_dirs]
    groups = groups_of(runs)
    curves = plot_curves(groups, out)
    t1, rows1 = table1(groups)
    t2, rows2 = table2(groups)
    backends, stand_in = detector_text(runs)
    # A grid with no detector-mask evaluation (a Table 1 study) leaves Table 2 out, not empty.
    detector_sections = [
        "## Table 2: evaluated with detector masks", "", stand_in, "", t2, "",
        "## Detector box outcomes in the Table 2 evaluations (IoU 0.5 against ground truth)", "",
        detector_table(rows2), ""] if any(c["seeds"] for row in rows2 for c in row["cells"]) else []
    text = "\n".join([
        "# Report", "",
        f"{len(runs)} runs in {len(groups)} groups. Success rates: mean ± standard error over seeds of each "
        "seed's evaluation (best seed in brackets; the paper's tables report its best seed's policy). "
        "'ours' uses the paper's evaluation criterion, one pad touching the goal; 'both pads' is the "
        "training criterion. 95% Wilson intervals per evaluation are in each run's eval/*/result.json.", "",
        "![curves](curves.png)", "",
        "## Table 1: goal conditioning, in and out of distribution", "",
        "Evaluated with the masks the policy trained with; in distribution on the training objects, out of "
        "distribution on banana, alarm clock and cup, with the most objects evaluated on the table.", "", t1, "",
        *detector_sections, "## Runs", "", *run_listing(runs), ""])
    (out / "README.md").write_text(text)
    summary = {"runs": [str(r["path"]) for r in runs], "table1": _plain(rows1), "table2": _plain(rows2),
               "curves": curves, "detector_backends": backends}
    (out / "report.json").write_text(json.dumps(summary, indent=1))
    return summary


def detector_text(runs: list[dict[str, Any]]) -> tuple[list[str], str]:
    """(the detector backends of the runs' detector-mask evaluations, the report's line on them)."""
    backends = sorted({e["detector_backend"] for r in runs for e in r["evals"]
                       if e["mask_source"] == "detector" and e["detector_backend"]})
    noise = sorted({(d.get("miss_prob"), d.get("confusion_prob_per_distractor"), d.get("jitter_frac"))
                    for r in runs for e in r["evals"] for d in [e.get("detector_config", {})]
                    if e["detector_backend"] == "noisy_oracle" and d})
    noise_text = "; ".join(f"miss {m}, confusion {c} per visible distractor, jitter {j} of the box size"
                           for m, c, j in noise)
    stand_in = ("Detector masks come from the **noisy oracle** (ground-truth boxes with misses, confusion with "
                f"distractors and jitter{': ' + noise_text if noise_text else ''}), standing in for G.DINO, "
                "which cannot run on this machine; the paper's detector rows used G.DINO."
                ) if "noisy_oracle" in backends else (
                f"Detector masks from {', '.join(backends) or 'no detector'}.")
    return backends, stand_in


def run_listing(runs: list[dict[str, Any]]) -> list[str]:
    """The report's table of runs (steps, training success, seconds) and the time in all."""
    listing = ["| run | group | seed | env steps trained | training success (last 100 episodes) | train s "
               "| evaluations | eval s |", "|---|---|---|---|---|---|---|---|"]
    train_total = eval_total = 0.0
    for r in runs:
        last = r["metrics"][-1] if r["metrics"] else {}
        train_s = float(r["mark"].get("train_seconds", math.nan))
        eval_s = sum(float(e.get("seconds", math.nan)) for e in r["evals"])
        train_total += train_s if math.isfinite(train_s) else 0.0
        eval_total += eval_s if math.isfinite(eval_s) else 0.0
        listing.append(f"| {r['path']} | {r['group']} | {r['seed']} | {last.get(L.ENV_STEPS, 0):.0f} | "
                       f"{last.get(Episodes.RECENT_SUCCESS_RATE, math.nan):.2f} | {train_s:.0f} | {len(r['evals'])} | "
                       f"{eval_s:.0f} |")
    listing += ["", f"In all: {train_total / 60:.1f} minutes of training and {eval_total / 60:.1f} minutes of "
                "evaluation (the runner's own start-up and waits come on top)."]
    return listing


def _plain(x: Any) -> Any:
    """Rows as JSON holds them: paths as text, evaluations left out."""
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items() if k != "evals"}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("runs", nargs="+", help="run directories, or directories holding them")
    parser.add_argument("--out", default="report", help="output directory (default ./report)")
    parser.add_argument("--with-raw", action="store_true",
                        help="also copy each run's config, metrics.csv and evaluation results to OUT/runs/<run>/")


def run(args: argparse.Namespace) -> int:
    make_report(args.runs, args.out, with_raw=args.with_raw)
    print(f"report: {Path(args.out) / 'README.md'} (plots curves.png, return.png, length.png, success.png)")
    return 0

"""A ground-truth-trained policy evaluated through the noisy oracle, beside the paper's Table 2.

The paper's "train with GT, evaluate with G.DINO" row (0.90 in distribution; 0.82, 0.79,
0.67 with one, two, three objects out of distribution) is the trend a detector error model
must give the same kind of policy here. This runs ``gcrl eval`` on one checkpoint, with
synchronous detector masks (``--mask-sync block``, as the paper's loop), once with ground
truth and once per error model, in distribution (one training object) and out of
distribution (banana, alarm clock, cup; one, two and three on the table), and writes every
evaluation's ``result.json`` and a table beside the paper's figures. Success is the
paper's criterion (one pad on the goal); both pads is shown too.

An error model is a set of ``detector.*`` settings of the noisy oracle
(``detector_service/backends/noisy_oracle.py``). The calibrated one is
``deploy/configs/gdino_errors.toml``'s; it is a model of G.DINO's failures fitted to the
paper's numbers, not a measurement of G.DINO (which cannot run on this machine).

    python -m benchmarks.experiments.detector_error_model RUN_DIR --episodes 60 --out results/detector_error_model
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import tomllib

from benchmarks.record import ROOT, write_json

PAPER = {"train-n1": 0.90, "ood-n1": 0.82, "ood-n2": 0.79, "ood-n3": 0.67}
SETTINGS = [("train", 1), ("ood", 1), ("ood", 2), ("ood", 3)]
CALIBRATED = ROOT / "deploy/configs/gdino_errors.toml"


def detector_sets(toml_path: Path) -> list[str]:
    """The ``[detector]`` table of a config file as ``--set`` arguments."""
    table = tomllib.loads(toml_path.read_text()).get("detector", {})
    return [f"detector.{key}={json.dumps(value)}" for key, value in table.items()]


def evaluate(run: Path, objects: str, n: int, source: str, sets: list[str], episodes: int, out: Path) -> dict:
    command = [sys.executable, "-m", "deploy.cli", "eval", str(run), "--objects", objects, "--n-objects", str(n),
               "--mask-source", source, "--mask-sync", "block", "--episodes", str(episodes), "--out", str(out)]
    for item in sets:
        command += ["--set", item]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"gcrl eval failed ({done.returncode}): {' '.join(command)}\n{done.stderr[-2000:]}")
    return json.loads((out / "result.json").read_text())


def figures_of(result: dict) -> dict[str, Any]:
    figures = {"success": result["touched"]["rate"], "both_pads": result["success"]["rate"],
               "episodes": result["success"]["n"]}
    detector = result.get("detector") or {}
    for key in ("on_goal", "on_distractor", "missing"):
        if key in detector:
            figures[f"boxes_{key}"] = detector[key]
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", nargs="?", help="run directory of a policy trained with ground-truth masks")
    parser.add_argument("--episodes", type=int, default=60)
    parser.add_argument("--model", action="append", default=[], metavar="NAME=TOML",
                        help=f"an error model: a config file's [detector] table (default: calibrated={CALIBRATED})")
    parser.add_argument("--out", default="results/detector_error_model")
    parser.add_argument("--skip-ground-truth", action="store_true", help="evaluate the error models only")
    parser.add_argument("--held-out", metavar="GDINO_ROW", help="the check on held-out policies: the calibrated "
                        "model's evaluations of GDINO_ROW's (results/gdino_row) ground-truth-trained policies, other "
                        "seeds and settings than the one it was fitted on; writes OUT/held_out.md and held_out.json")
    parser.add_argument("--rebuild", metavar="DIR", help="rebuild DIR's README from its report.json's settings and "
                        "its evals/*/*/result.json alone; evaluate nothing")
    args = parser.parse_args()
    if args.rebuild:
        return rebuild(Path(args.rebuild))
    if args.held_out:
        return held_out(Path(args.held_out), Path(args.out))
    if not args.run:
        parser.error("give the RUN directory to evaluate, or --rebuild DIR")
    models = dict(item.split("=", 1) for item in args.model) or {"calibrated": str(CALIBRATED)}
    out = Path(args.out)
    arms: dict[str, tuple[str, list[str]]] = {} if args.skip_ground_truth else {"ground_truth": ("gt", [])}
    for name, path in models.items():
        arms[name] = ("detector", detector_sets(Path(path)))
    table: dict[str, dict[str, dict[str, Any]]] = {}
    for arm, (source, sets) in arms.items():
        for objects, n in SETTINGS:
            key = f"{objects}-n{n}"
            result = evaluate(Path(args.run), objects, n, source, sets, args.episodes, out / "evals" / arm / key)
            table.setdefault(arm, {})[key] = figures_of(result)
            print(f"{arm:>14} {key}: success {table[arm][key]['success']:.2f} "
                  f"(both pads {table[arm][key]['both_pads']:.2f})", flush=True)
    first = json.loads((out / "evals" / next(iter(arms)) / "train-n1" / "result.json").read_text())
    policy = {key: first.get(key) for key in ("train_run_id", "env_steps_trained", "policy_version",
                                              "trained_mask_source", "goal_mode")}
    figures = {"run": str(args.run), "policy": policy, "episodes": args.episodes,
               "models": {n: arms[n][1] for n in models}, "paper_train_gt_eval_gdino": PAPER, "table": table}
    write_json(out / "report.json", "detector_error_model", figures)
    (out / "README.md").write_text(readme(figures, args.run))
    print((out / "README.md").read_text())
    return 0


def fit_error(cells: dict[str, float]) -> float:
    """Mean absolute difference from the paper's row over the cells given."""
    return sum(abs(cells[k] - PAPER[k]) for k in cells) / len(cells)


def held_out(gdino_row: Path, out: Path) -> int:
    """The fitted model on policies it was not fitted on, beside its fit on the one it was."""
    fitted = json.loads((out / "report.json").read_text())["figures"]["table"]["calibrated"]
    fitted_cells = {k: fitted[k]["success"] for k in PAPER}
    policies: dict[str, dict[str, float]] = {}
    for run in sorted((gdino_row / "runs").glob("gt_local-s*")):
        cells = {}
        for result in run.glob("eval/*-detector-*-raw/result.json"):
            data = json.loads(result.read_text())
            cells[f"{data['objects']}-n{data['n_objects']}"] = data["touched"]["rate"]
        if cells:
            policies[run.name] = cells
    keys = sorted({k for cells in policies.values() for k in cells})
    mean = {k: sum(c[k] for c in policies.values() if k in c) / sum(1 for c in policies.values() if k in c)
            for k in keys}
    comparable = {k: v for k, v in mean.items() if k in PAPER}
    report = {"source": str(gdino_row), "fitted_on": fitted_cells, "fit_error_fitted": fit_error(fitted_cells),
              "held_out": policies, "held_out_mean": mean,
              "fit_error_held_out": fit_error(comparable) if comparable else None, "paper": PAPER}
    (out / "held_out.json").write_text(json.dumps(report, indent=1))
    columns = ["train-n1", "train-n3", "ood-n1", "ood-n2", "ood-n3"]

    def row(name: str, cells: dict[str, float]) -> str:
        return f"| {name} | " + " | ".join(f"{cells[c]:.2f}" if c in cells else "-" for c in columns) + " |"

    lines = ["# The calibrated error model on held-out policies", "",
             f"Made by `python -m benchmarks.experiments.detector_error_model --held-out {gdino_row}`. The model "
             "(`deploy/configs/gdino_errors.toml`) was fitted on one ground-truth-trained policy (one object on the "
             "table in training, seed 0: `README.md` here). Held out: the ground-truth-trained policies of "
             f"`{gdino_row}` (three objects in training, seeds {', '.join(r.rsplit('-s', 1)[1] for r in policies)}), "
             "each evaluated with the same model and mask timing (a detector mask every step, `block`). Success: one "
             "pad on the goal (the paper's criterion). Their in-distribution evaluation has three objects on the "
             "table (`train-n3`), the fitted one's one (`train-n1`).", "",
             "| policy | in dist., 1 object | in dist., 3 objects | OOD, 1 object | OOD, 2 objects | OOD, 3 objects |",
             "|---|---|---|---|---|---|",
             row("fitted on: time-gt_local-s0", fitted_cells)]
    lines += [row(f"held out: {name}", cells) for name, cells in policies.items()]
    lines += [row("held out, mean", mean), row("paper: train GT, evaluate G.DINO", dict(PAPER)), "",
              f"Fit error (mean absolute difference from the paper's row over the cells both have): fitted policy "
              f"{report['fit_error_fitted']:.3f}; held-out mean "
              + (f"{report['fit_error_held_out']:.3f} over {', '.join(comparable)}." if comparable else "none."), ""]
    (out / "held_out.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


def rebuild(out: Path) -> int:
    """The table again from the committed evaluation results (every figure recomputed from them)."""
    report = json.loads((out / "report.json").read_text())
    figures = report["figures"]
    table: dict[str, dict[str, dict[str, Any]]] = {}
    for arm in figures["table"]:
        for objects, n in SETTINGS:
            result = out / "evals" / arm / f"{objects}-n{n}" / "result.json"
            table.setdefault(arm, {})[f"{objects}-n{n}"] = figures_of(json.loads(result.read_text()))
    (out / "README.md").write_text(readme({**figures, "table": table}, figures["run"]))
    print((out / "README.md").read_text())
    return 0


def readme(figures: dict[str, Any], run: str) -> str:
    policy = figures["policy"]
    lines = ["# A ground-truth-trained policy through the noisy oracle, beside the paper's Table 2", "",
             f"Made by `python -m benchmarks.experiments.detector_error_model RUN --episodes {figures['episodes']}` with RUN "
             f"= run `{policy['train_run_id']}` ({policy['env_steps_trained']} env steps, policy version "
             f"{policy['policy_version']}, trained with {policy['trained_mask_source']} masks). Success: one pad "
             "on the goal (the paper's criterion); both pads in brackets; a detector mask every step (block). "
             "Every evaluation's `result.json` is under `evals/`.", "",
             "| masks | in distribution | OOD, 1 object | OOD, 2 objects | OOD, 3 objects |", "|---|---|---|---|---|"]
    for arm, row in figures["table"].items():
        cells = [f"{row[k]['success']:.2f} ({row[k]['both_pads']:.2f})" for k in PAPER]
        lines.append(f"| {arm} | " + " | ".join(cells) + " |")
    lines.append("| paper: train GT, evaluate G.DINO | " + " | ".join(f"{v:.2f}" for v in PAPER.values()) + " |")
    for name, sets in figures["models"].items():
        lines += ["", f"`{name}`: " + ", ".join(f"`{s}`" for s in sets)]
    return "\n".join(lines) + "\n"

    return 0


if __name__ == "__main__":
    raise SystemExit(main())

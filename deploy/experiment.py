"""``gcrl experiment SPEC.toml``: a grid of runs (goal modes x seeds x settings), then their evaluations.

Every run is a normal run directory (``<output_dir>/<mode>-s<seed>[-<axis values>]``)
started with ``gcrl launch``; evaluations go through ``gcrl eval`` into the run's
``eval/<settings>/``. The grid is resumable: a run whose launch finished is skipped, one
that was interrupted (a checkpoint but no finish mark) is continued with ``--resume``, one
never started is started, and an evaluation whose ``result.json`` is newer than the run's
checkpoint is not redone.
Runs go one after another, or ``--parallel P`` at once. At the end ``gcrl report`` is made
into ``<output_dir>/report``. The first start copies the base config to
``<output_dir>/base_config.toml`` and every later launch uses that copy, so editing the
original never splits a grid into two experiments (delete the copy to pick up changes). A spec (see ``deploy/experiments/``)::

    [experiment]
    name = "cpu_grid"                      # run ids are <name>-<run name>
    base_config = "../configs/cpu_learn.toml"   # relative to the spec file
    output_dir = "experiments/cpu_grid"    # relative to where gcrl runs
    seeds = [0, 1, 2]
    set = ["run.total_steps=50000"]        # overrides for every run

    [modes.gt_mask]                        # one table per goal mode, its own overrides
    set = ["env.goal_mode='mask'", "actors.mask_sync='gt_local'"]
    seeds = [0]                            # optional: fewer seeds than the grid's (a variant shown once)

    [axes]                                 # optional: more settings crossed with the grid
    "learner.learning_rate" = [3e-4, 1e-4]

    [[eval]]                               # each evaluation the report needs
    objects = "ood"                        # train | ood
    n_objects = 3
    mask_source = "trained"                # trained | gt | detector
    episodes = 50
    modes = ["gt_mask"]                    # default: every mode
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import tomli_w

from protocol.config_loading import ConfigError, from_dict, read_toml
from protocol.progress import Bar
from protocol.role import interrupt_on_signals
from protocol.run_dir import earlier_run_files

MARK = "experiment_run.json"
SNAPSHOT = "base_config.toml"


@dataclass
class EvalSpec:
    """One ``[[eval]]`` table, built by the config loader (an unknown key or value is a ConfigError)."""

    objects: Literal["train", "ood"] = "train"
    n_objects: int = 5
    mask_source: Literal["trained", "gt", "detector"] = "trained"
    episodes: int = 100
    deterministic: bool = False
    actors: int = 2
    modes: list[str] = field(default_factory=list)
    set: list[str] = field(default_factory=list)
    label: str = ""  # ends the eval's directory name: two evaluations of one setting that differ in `set`


@dataclass
class RunSpec:
    name: str
    mode: str
    seed: int
    group: str
    run_dir: Path
    overrides: list[str]
    evals: list[EvalSpec]


@dataclass
class Spec:
    name: str
    base_config: Path
    output_dir: Path
    parallel: int
    runs: list[RunSpec]


def _eval_spec(path: Path, index: int, table: Any) -> EvalSpec:
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [[eval]] number {index + 1} must be a table, got {table!r}")
    try:
        return from_dict(EvalSpec, table, f"eval[{index}]")
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def load_spec(path: str | Path) -> Spec:
    """Read and check a spec; every mistake names the key and what is expected."""
    path = Path(path)
    data = read_toml(path)
    known = {"experiment", "modes", "axes", "eval"}
    if set(data) - known:
        raise ConfigError(f"{path}: unknown table(s) {sorted(set(data) - known)}; expected {sorted(known)}")
    exp = data.get("experiment")
    if not isinstance(exp, dict) or "name" not in exp:
        raise ConfigError(f"{path}: needs an [experiment] table with at least name, seeds and [modes.*]")
    unknown = set(exp) - {"name", "base_config", "output_dir", "seeds", "set", "parallel"}
    if unknown:
        raise ConfigError(f"{path}: unknown key(s) in [experiment]: {sorted(unknown)}")
    base = Path(exp.get("base_config", "../configs/smoke.toml"))
    base = base if base.is_absolute() else Path(os.path.normpath(path.parent / base))
    if not base.is_file():
        raise ConfigError(f"{path}: base_config {str(base)!r} does not exist")
    seeds = exp.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) for s in seeds):
        raise ConfigError(f"{path}: experiment.seeds must be a non-empty list of integers, got {seeds!r}")
    modes = data.get("modes")
    if not isinstance(modes, dict) or not modes:
        raise ConfigError(f"{path}: needs at least one [modes.<name>] table with its overrides in set = [...]")
    for mode, mode_data in modes.items():
        if not isinstance(mode_data, dict) or set(mode_data) - {"set", "seeds"}:
            raise ConfigError(f"{path}: [modes.{mode}] may hold only set = [...] and seeds = [...]")
        mode_seeds = mode_data.get("seeds", seeds)
        if not isinstance(mode_seeds, list) or not set(mode_seeds) <= set(seeds):
            raise ConfigError(f"{path}: modes.{mode}.seeds must be a list drawn from experiment.seeds {seeds}, "
                              f"got {mode_seeds!r}")
    axes = data.get("axes", {})
    evals = [_eval_spec(path, i, e) for i, e in enumerate(data.get("eval", []))]
    for e in evals:
        if set(e.modes) - set(modes):
            raise ConfigError(f"{path}: [[eval]] names unknown modes {sorted(set(e.modes) - set(modes))}")
    output = Path(exp.get("output_dir", f"experiments/{exp['name']}"))
    # The grid's first start copies its base config: later edits of that file (others keep
    # improving deploy/configs/) must not split one grid into two experiments.
    if (output / SNAPSHOT).is_file():
        base = output / SNAPSHOT
    runs = []
    axis_keys = list(axes)
    # Seeds outermost: a grid cut short still has every mode, with fewer seeds.
    for seed in seeds:
        for mode, mode_data in modes.items():
            if seed not in mode_data.get("seeds", seeds):
                continue
            for values in itertools.product(*[axes[k] for k in axis_keys]):
                axis_sets = [f"{k}={json.dumps(v)}" for k, v in zip(axis_keys, values)]
                suffix = "".join(f"-{k.split('.')[-1]}{v}" for k, v in zip(axis_keys, values))
                name = re.sub(r"[^A-Za-z0-9_.-]", "_", f"{mode}{suffix}-s{seed}")
                run_dir = output / name
                overrides = [*exp.get("set", []), *mode_data.get("set", []), *axis_sets,
                             f"run.seed={seed}", f"run.id={json.dumps(exp['name'] + '-' + name)}",
                             f"run.dir={json.dumps(str(run_dir))}"]
                runs.append(RunSpec(name, mode, seed, f"{mode}{suffix}", run_dir, overrides,
                                    [e for e in evals if not e.modes or mode in e.modes]))
    return Spec(exp["name"], base, output, int(exp.get("parallel", 1)), runs)


def run_status(run: RunSpec) -> str:
    """'done' (launch finished), 'resume' (a checkpoint, no finish mark) or 'new'."""
    mark = run.run_dir / MARK
    if mark.is_file() and json.loads(mark.read_text()).get("finished"):
        return "done"
    return "resume" if run_checkpoint(run) is not None else "new"


def run_checkpoint(run: RunSpec) -> Path | None:
    """The checkpoint a resumed launch would load (the learner's own rule), or None."""
    from learner.checkpoint import find_checkpoint

    try:
        return find_checkpoint(run.run_dir)
    except FileNotFoundError:
        return None


def eval_done(run: RunSpec, out: Path) -> bool:
    """An evaluation counts only if it is newer than the run's checkpoint (a longer run redoes it)."""
    result, checkpoint = out / "result.json", run_checkpoint(run)
    return result.is_file() and (checkpoint is None or result.stat().st_mtime >= checkpoint.stat().st_mtime)


def launch_command(spec: Spec, run: RunSpec, resume: bool) -> list[str]:
    cmd = [sys.executable, "-m", "deploy.cli", "launch", str(spec.base_config), "--no-live"]
    for o in run.overrides:
        cmd += ["--set", o]
    return cmd + (["--resume"] if resume else [])


def eval_plan(spec: Spec, run: RunSpec) -> list[tuple[Path, list[str]]]:
    """(eval dir, gcrl eval command) for each of the run's evaluations."""
    from deploy.evaluate import trained_mask_source
    from protocol.config import SystemConfig
    from protocol.config_loading import load_config

    trained = trained_mask_source(load_config(SystemConfig, spec.base_config, run.overrides))
    plan = []
    for e in run.evals:
        source = trained if e.mask_source == "trained" or trained == "none" else e.mask_source
        tag = f"{e.objects}-n{e.n_objects}-{source}-{'det' if e.deterministic else 'sto'}-{e.episodes}"
        tag += f"-{e.label}" if e.label else ""
        out = run.run_dir / "eval" / tag
        cmd = [sys.executable, "-m", "deploy.cli", "eval", str(run.run_dir), "--objects", e.objects,
               "--n-objects", str(e.n_objects), "--episodes", str(e.episodes), "--actors", str(e.actors),
               "--out", str(out), "--json"]
        if source in ("gt", "detector"):
            cmd += ["--mask-source", source]
        if e.deterministic:
            cmd.append("--deterministic")
        for o in e.set:
            cmd += ["--set", o]
        if all(p != out for p, _ in plan):
            plan.append((out, cmd))
    return plan


class Runner:
    """Runs jobs (train, then evaluate) in threads, each waiting on its subprocesses."""

    def __init__(self, spec: Spec) -> None:
        self.spec = spec
        self.children: set[subprocess.Popen] = set()
        self.lock = threading.Lock()
        self.stopping = threading.Event()
        self.failures: list[str] = []
        self.bar = Bar()  # of the runs and evaluations to do: run_all's (a Bar that does nothing until then)

    def say(self, text: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {text}", flush=True)

    def _call(self, cmd: list[str], log_path: Path) -> int:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(log_path, "a") as log:
            # A session of its own: Ctrl-C reaches the runner once, which forwards one SIGINT.
            child = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
            with self.lock:
                self.children.add(child)
            try:
                return child.wait()
            finally:
                with self.lock:
                    self.children.discard(child)

    def job(self, run: RunSpec) -> None:
        try:
            self._job(run)
        except Exception as exc:  # one broken run must not hide until the whole grid ends
            self.failures.append(f"{run.name}: {type(exc).__name__}: {exc}")
            self.say(self.failures[-1])

    def _job(self, run: RunSpec) -> None:
        status = run_status(run)
        if status != "done" and not self.stopping.is_set():
            self.say(f"{run.name}: {'resuming' if status == 'resume' else 'starting'} training")
            started = time.monotonic()
            # A launch stopped before its first checkpoint left metrics or archives: continue in
            # place (trains from version 0, the learner's rule) rather than be refused as a mix-up.
            resume = status == "resume" or bool(earlier_run_files(run.run_dir))
            code = self._call(launch_command(self.spec, run, resume), run.run_dir / "launch.log")
            seconds = time.monotonic() - started
            previous = self._mark(run)
            self._write_mark(run, {**previous, "finished": code == 0,
                                   "train_seconds": previous.get("train_seconds", 0.0) + seconds})
            if code != 0:
                if not self.stopping.is_set():
                    self.failures.append(f"{run.name}: launch exited {code} (see {run.run_dir / 'launch.log'})")
                    self.say(self.failures[-1])
                return
            self.say(f"{run.name}: trained in {seconds:.0f} s")
            self.bar.advance()
        for out, cmd in eval_plan(self.spec, run):
            if self.stopping.is_set():
                return
            if eval_done(run, out):
                continue
            started = time.monotonic()
            code = self._call(cmd, out.with_suffix(".log"))
            if code != 0 and not self.stopping.is_set():
                self.failures.append(f"{run.name}: eval {out.name} exited {code} (see {out.with_suffix('.log')})")
                self.say(self.failures[-1])
                continue
            if code != 0:
                return
            self.bar.advance()
            result = json.loads((out / "result.json").read_text())
            self.say(f"{run.name}: eval {out.name}: single pad {result['touched']['rate']:.2f}, both pads "
                     f"{result['success']['rate']:.2f} ({time.monotonic() - started:.0f} s)")

    @staticmethod
    def _mark(run: RunSpec) -> dict[str, Any]:
        path = run.run_dir / MARK
        return json.loads(path.read_text()) if path.is_file() else {}

    @staticmethod
    def _write_mark(run: RunSpec, content: dict[str, Any]) -> None:
        run.run_dir.mkdir(parents=True, exist_ok=True)
        content = {**content, "mode": run.mode, "seed": run.seed, "group": run.group, "overrides": run.overrides}
        (run.run_dir / MARK).write_text(json.dumps(content, indent=1))

    def work_left(self) -> int:
        """Trainings and evaluations still to do: what the progress bar counts."""
        return sum((run_status(run) != "done") + sum(not eval_done(run, out) for out, _ in eval_plan(self.spec, run))
                   for run in self.spec.runs)

    def run_all(self, parallel: int, bar: bool = False) -> int:
        """Every run, then its evaluations; ``bar``: a progress bar of them (with the time left
        at the pace of those done) on the terminal."""
        from protocol.progress import progress_bar

        with progress_bar(f"experiment {self.spec.name}: runs and evaluations", self.work_left(), bar) as self.bar:
            return self._run_all(parallel)

    def _run_all(self, parallel: int) -> int:
        snapshot = self.spec.output_dir / SNAPSHOT
        if not snapshot.is_file():
            snapshot.parent.mkdir(parents=True, exist_ok=True)
            # Resolved (any `extends` merged in): the copy stands alone in another directory.
            with open(snapshot, "wb") as f:
                tomli_w.dump(read_toml(self.spec.base_config), f)
            self.spec.base_config = snapshot
        signals = interrupt_on_signals()  # SIGTERM, and SIGINT even when a shell ignored it
        signals.__enter__()
        started = time.monotonic()
        for run in self.spec.runs:  # the grouping is known before training, for the report
            if run_status(run) != "done":
                self._write_mark(run, {**self._mark(run), "finished": False})
        pool = ThreadPoolExecutor(max_workers=max(1, parallel))
        try:
            futures = [pool.submit(self.job, run) for run in self.spec.runs]
            while not all(f.done() for f in futures):
                time.sleep(0.5)
            for f in futures:
                f.result()
        except KeyboardInterrupt:
            self.stopping.set()
            self.say("interrupted: stopping the runs (they continue with the same command)")
            self._interrupt_children()
            pool.shutdown(wait=True)
            return 130
        finally:
            pool.shutdown(wait=True)
            signals.__exit__(None, None, None)
        total = time.monotonic() - started
        self.say(f"grid finished in {total:.0f} s; {len(self.failures)} failure(s)")
        for failure in self.failures:
            self.say(f"  {failure}")
        self._write_summary(total)
        from deploy.report import make_report

        out = self.spec.output_dir / "report"
        make_report([r.run_dir for r in self.spec.runs if r.run_dir.is_dir()], out)
        self.say(f"report: {out / 'README.md'}")
        return 1 if self.failures else 0

    def _interrupt_children(self) -> None:
        with self.lock:
            children = list(self.children)
        for child in children:
            if child.poll() is None:
                os.killpg(child.pid, signal.SIGINT)
        deadline = time.monotonic() + 60.0
        for child in children:
            try:
                child.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(child.pid, signal.SIGKILL)
                child.wait()

    def _write_summary(self, seconds: float) -> None:
        rows = [{"run": r.name, "mode": r.mode, "seed": r.seed, **self._mark(r)} for r in self.spec.runs]
        self.spec.output_dir.mkdir(parents=True, exist_ok=True)
        (self.spec.output_dir / "experiment.json").write_text(
            json.dumps({"name": self.spec.name, "last_session_seconds": seconds, "runs": rows,
                        "failures": self.failures}, indent=1))


def dry_run(spec: Spec) -> None:
    print(f"experiment {spec.name}: {len(spec.runs)} runs under {spec.output_dir} (base {spec.base_config})")
    for run in spec.runs:
        status = run_status(run)
        print(f"- {run.name} [{status}]")
        if status != "done":
            print("    gcrl " + " ".join(launch_command(spec, run, status == "resume")[3:]))
        for out, cmd in eval_plan(spec, run):
            mark = "done" if eval_done(run, out) else "todo"
            print(f"    [{mark}] gcrl " + " ".join(cmd[3:]))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("spec", help="experiment spec (TOML), e.g. deploy/experiments/cpu_grid.toml")
    parser.add_argument("--parallel", type=int, default=None, help="runs at once (default: the spec's, else 1)")
    parser.add_argument("--dry-run", action="store_true", help="print the plan and what is done; run nothing")


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    spec = load_spec(args.spec)
    if args.dry_run:
        dry_run(spec)
        return 0
    from protocol.progress import bars_wanted

    return Runner(spec).run_all(args.parallel or spec.parallel, bar=bars_wanted())

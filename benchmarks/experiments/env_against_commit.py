"""One env step of this checkout beside the same env at another commit.

For changes to the env's own step: this checkout's ``actors`` and ``protocol`` and the same
packages exported from the commit each run in a worker process of their own (the same
interpreter and libraries), on the same seeds and actions, rounds interleaved. It first checks
that both give the same observations, rewards, flags and infos over a few episodes in several
settings, one of them with full actions held so that the env undoes steps that leave the work
box (bit for bit, or within ``--tolerance`` for a change that reorders floating-point sums), so
a speed-up changed nothing a user sees; then it times the 224 camera + GT mask step in
both control modes, and the same step without the camera, where the step's own code is most
of the cost and a change to it shows above the renderer's noise. The versions take turns every
20 steps.

    .venv/bin/python -m benchmarks.experiments.env_against_commit --commit fba6de6 [--rounds 7] [--tolerance 1e-9] [--json out.json]
"""

from __future__ import annotations

import argparse
import io
import os
import pickle
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.record import ROOT, write_json
from protocol.config import EnvConfig
from protocol.spaces import action_dim

CHECKED = [dict(control="ee_delta"), dict(control="joint_velocity"), dict(n_objects=3), dict(goal_mode="onehot"),
           dict(proprio_time=False, control="joint_velocity"), dict(camera=False, n_objects=1),
           dict(mask_source="external"), dict(detector_frame=True, n_objects=3), dict(goal_mode="image")]
CHECKED_HELD = [dict(control="joint_velocity")]  # full actions held: steps out of the work box, undone
TURN = 20  # env steps per turn of each version
TIMED = {"ee_delta": dict(control="ee_delta"), "joint_velocity": dict(control="joint_velocity"),
         "no_camera_ee_delta": dict(control="ee_delta", camera=False)}

# A worker: the env of the checkout on its PYTHONPATH, driven by pickled commands on stdin.
WORKER = """
import os, pickle, sys, time
os.environ.setdefault("MUJOCO_GL", "egl")
from actors.sim import ReachGraspEnv
envs = {}
inp, out = sys.stdin.buffer, sys.stdout.buffer
while True:
    try:
        command, settings, seed, actions, masks = pickle.load(inp)
    except EOFError:
        break
    key = repr(sorted(settings.items()))
    if key not in envs:
        envs[key] = ReachGraspEnv(**settings)
    env = envs[key]
    if command == "episode":  # every reset and step, for the identity check
        results = [env.reset(seed=seed)]
        for step, action in enumerate(actions):
            if step in masks:
                env.set_goal_mask(masks[step], 2)
            results.append(env.step(action))
            if results[-1][2] or results[-1][3]:
                break
        reply = results
    else:  # "time": CPU ms per step, from a reset (seed) or on from where the env was (seed None)
        if seed is not None:
            env.reset(seed=seed)
        start = time.process_time()
        for action in actions:
            if any(env.step(action)[2:4]):
                env.reset()
        reply = (time.process_time() - start) / len(actions) * 1e3
    pickle.dump(reply, out)
    out.flush()
"""


class Worker:
    """One version of the env in a process of its own."""

    def __init__(self, root: Path) -> None:
        env = dict(os.environ, PYTHONPATH=str(root), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
        self.process = subprocess.Popen([sys.executable, "-c", WORKER], cwd=root, env=env, stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE)

    def ask(self, command: str, settings: dict, seed: int, actions: np.ndarray, masks: dict | None = None):
        assert self.process.stdin is not None and self.process.stdout is not None
        pickle.dump((command, settings, seed, actions, masks or {}), self.process.stdin)
        self.process.stdin.flush()
        try:
            return pickle.load(self.process.stdout)
        except EOFError:
            raise SystemExit(f"the env worker in {self.process.args} stopped (its error is above)") from None

    def close(self) -> None:
        assert self.process.stdin is not None
        try:
            self.process.stdin.close()  # the worker's end of input: it returns
            self.process.wait(timeout=60)
        except (OSError, subprocess.TimeoutExpired):
            self.process.kill()
            self.process.wait()


def export(commit: str) -> Path:
    """The commit's ``actors`` and ``protocol`` in a temporary folder."""
    done = subprocess.run(["git", "archive", commit, "actors", "protocol"], cwd=ROOT, capture_output=True)
    if done.returncode != 0:
        raise SystemExit(f"cannot export actors/ and protocol/ at commit {commit!r}: "
                         f"{done.stderr.decode().strip()}; name a commit of this repository (git log --oneline)")
    archive = done.stdout
    folder = Path(tempfile.mkdtemp(prefix=f"env_at_{commit}_"))
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(folder, filter="data")
    return folder


def difference(a, b) -> float:
    """0.0 where ``a`` and ``b`` are the same, the largest absolute difference of their floats where
    only floats differ, inf where anything else does (a key, a shape, a flag, a name)."""
    if isinstance(a, dict):
        return max((difference(a[k], b[k]) for k in a), default=0.0) if a.keys() == b.keys() else np.inf
    if isinstance(a, (list, tuple)):
        if type(a) is not type(b) or len(a) != len(b):
            return np.inf
        return max((difference(x, y) for x, y in zip(a, b)), default=0.0)
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.dtype != b.dtype or a.shape != b.shape:
            return np.inf
        if a.dtype.kind != "f":
            return 0.0 if np.array_equal(a, b) else np.inf
        if not np.array_equal(np.isnan(a), np.isnan(b)):
            return np.inf
        return float(np.nanmax(np.abs(a - b), initial=0.0))
    if isinstance(a, float) and isinstance(b, float):
        return 0.0 if a == b or (a != a and b != b) else abs(a - b)
    return 0.0 if type(a) is type(b) and a == b else np.inf


def compare(old: Worker, new: Worker, settings: dict, steps: int, held: bool = False) -> tuple[float, str]:
    """-> (the largest difference over three episodes, where it first appeared: '' if nowhere).
    ``held``: each episode holds one full action, which drives the arm out of its work box (the
    env undoes those steps) and the gripper shut."""
    settings = {"image_size": 64, "goal_mode": "mask", "mask_source": "gt", **settings}
    rng, worst, first = np.random.default_rng(1), 0.0, ""
    width = action_dim(EnvConfig(**settings))
    for episode in range(3):
        actions = rng.uniform(-1, 1, (steps, width)).astype(np.float32)
        if held:
            actions[:] = rng.choice([-1.0, 1.0], width)
        masks = ({s: rng.integers(0, 2, (64, 64)) for s in range(0, steps, 5)}
                 if settings["mask_source"] == "external" else {})
        a, b = (w.ask("episode", settings, episode, actions, masks) for w in (old, new))
        if len(a) != len(b):  # one version's episode ended sooner
            first = first or f"episode {episode}, its length ({len(a) - 1} steps at the commit, {len(b) - 1} here)"
            worst = np.inf
        for step, (x, y) in enumerate(zip(a, b)):
            gap = difference(x, y)
            if gap > 0 and not first:
                first = f"episode {episode}, {'reset' if step == 0 else f'step {step}'}"
            worst = max(worst, gap)
    return worst, first


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--commit", required=True, help="the commit whose env to compare with")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--steps", type=int, default=300, help="env steps per measurement")
    parser.add_argument("--check-steps", type=int, default=100, help="steps per episode of the identity check")
    parser.add_argument("--tolerance", type=float, default=0.0,
                        help="the largest difference of any float a user sees that still counts as the same")
    parser.add_argument("--json", metavar="PATH")
    args = parser.parse_args()
    exported = export(args.commit)
    old, new = Worker(exported), Worker(ROOT)
    try:
        return measure(args, old, new)
    finally:
        old.close()
        new.close()
        shutil.rmtree(exported)


def measure(args: argparse.Namespace, old: Worker, new: Worker) -> int:
    """The identity check, then the timings; -> the exit status (1 where the versions differ)."""
    worst, failed = 0.0, []
    for settings, held in [(c, False) for c in CHECKED] + [(c, True) for c in CHECKED_HELD]:
        gap, where = compare(old, new, settings, args.check_steps, held)
        worst = max(worst, gap)
        if gap > args.tolerance:
            failed.append(f"{settings}{' held' if held else ''}: {where} (by {gap:.3g})")
    verdict = ("bit-identical" if worst == 0 else f"the same within {worst:.3g}" if not failed
               else "DIFFERENT at " + "; ".join(failed))
    checked = len(CHECKED) + len(CHECKED_HELD)
    print(f"identity check, {checked} settings x 3 episodes: {verdict}")
    figures: dict[str, float] = {"same_settings": float(checked - len(failed)), "checked_settings": float(checked),
                                 "largest_difference": worst, "tolerance": args.tolerance, "rounds": args.rounds}
    print(f"{'setting':<20}{'at commit ms':>14}{'here ms':>10}{'here/commit':>13}   (CPU per step, medians)")
    for name, chosen in TIMED.items():
        settings = dict(image_size=224, goal_mode="mask", mask_source="gt", **chosen)
        samples: dict[str, list[float]] = {"commit": [], "here": []}
        rng = np.random.default_rng(0)
        width = action_dim(EnvConfig(**settings))
        for worker in (old, new):  # build the envs (and compile what they compile) before timing
            worker.ask("time", settings, 0, rng.uniform(-0.3, 0.3, (5, width)))
        for round_index in range(args.rounds):
            # The versions take turns every TURN steps: this machine's speed drifts from one second
            # to the next, and short turns put both under the same load.
            round_ms = {"commit": 0.0, "here": 0.0}
            for turn in range(0, args.steps, TURN):
                actions = rng.uniform(-0.3, 0.3, (min(TURN, args.steps - turn), width))
                versions = [("commit", old), ("here", new)]
                for version, worker in versions if turn % (2 * TURN) == 0 else versions[::-1]:
                    seed = round_index if turn == 0 else None
                    round_ms[version] += worker.ask("time", settings, seed, actions) * len(actions) / args.steps
            for version, ms in round_ms.items():
                samples[version].append(ms)
        ratio = statistics.median(h / c for h, c in zip(samples["here"], samples["commit"]))
        commit_ms, here_ms = (statistics.median(samples[k]) for k in ("commit", "here"))
        figures.update({f"{name}_cpu_ms_at_commit": round(commit_ms, 3), f"{name}_cpu_ms_here": round(here_ms, 3),
                        f"{name}_here_over_commit": round(ratio, 3)})
        print(f"{name:<20}{commit_ms:>14.3f}{here_ms:>10.3f}{ratio:>13.3f}")
    if args.json:
        write_json(args.json, "env_against_commit", figures)  # the commit is in the provenance's command
    return 0 if not failed else 1


if __name__ == "__main__":
    sys.exit(main())

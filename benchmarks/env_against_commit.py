"""One env step of this checkout's ``actors/sim/env.py`` beside the same file at another commit.

For changes to the env's own step: both versions run in this process on the same model (only
``env.py`` is taken from the commit; the robot, scene and renderer are this checkout's), on the
same seeds and actions, rounds interleaved. It first checks that both give bit-identical
observations, rewards, flags and infos over a few episodes in several settings (so a speed-up
changed nothing a user sees), then times the 224 camera + GT mask step in both control modes,
and the same step without the camera, where the step's own Python is most of the cost and a
change to it shows above the renderer's noise.

    .venv/bin/python benchmarks/env_against_commit.py --commit fba6de6 [--rounds 7] [--json out.json]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
from record import ROOT, write_json  # noqa: E402

from actors.sim.env import ReachGraspEnv  # noqa: E402

CHECKED = [dict(control="ee_delta"), dict(control="joint_velocity"), dict(n_objects=3), dict(goal_mode="onehot"),
           dict(proprio_time=False, control="joint_velocity"), dict(camera=False, n_objects=1),
           dict(mask_source="external"), dict(detector_frame=True, n_objects=3), dict(goal_mode="image")]


def env_class_at(commit: str) -> type:
    source = subprocess.run(["git", "show", f"{commit}:actors/sim/env.py"], cwd=ROOT, capture_output=True,
                            text=True, check=True).stdout
    path = Path(tempfile.mkdtemp()) / "env_at_commit.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("env_at_commit", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.ReachGraspEnv


def identical(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(identical(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(identical(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
    return type(a) is type(b) and (a == b or (a != a and b != b))


def first_difference(old_class: type, settings: dict, steps: int) -> str:
    """'' when both versions agree on every reset and step of three episodes, else where they part."""
    settings = {"image_size": 64, "goal_mode": "mask", "mask_source": "gt", **settings}
    old, new = old_class(**settings), ReachGraspEnv(**settings)
    rng = np.random.default_rng(1)
    try:
        for episode in range(3):
            if not identical(old.reset(seed=episode), new.reset(seed=episode)):
                return f"{settings}: reset of episode {episode}"
            for step in range(steps):
                action = rng.uniform(-1, 1, old.action_space.shape).astype(np.float32)
                if settings["mask_source"] == "external" and step % 5 == 0:
                    mask = rng.integers(0, 2, (64, 64))
                    old.set_goal_mask(mask, 2)
                    new.set_goal_mask(mask, 2)
                a, b = old.step(action), new.step(action)
                if not identical(a, b):
                    return f"{settings}: episode {episode}, step {step}"
                if a[2] or a[3]:
                    break
        return ""
    finally:
        old.close()
        new.close()


def cpu_ms_per_step(env, actions: np.ndarray, seed: int) -> float:
    env.reset(seed=seed)
    start = time.process_time()
    for a in actions:
        if any(env.step(a)[2:4]):
            env.reset()
    return (time.process_time() - start) / len(actions) * 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--commit", required=True, help="the commit whose env.py to compare with")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--steps", type=int, default=300, help="env steps per measurement")
    parser.add_argument("--check-steps", type=int, default=100, help="steps per episode of the identity check")
    parser.add_argument("--json", metavar="PATH")
    args = parser.parse_args()
    old_class = env_class_at(args.commit)

    differences = [d for d in (first_difference(old_class, s, args.check_steps) for s in CHECKED) if d]
    print(f"identity check, {len(CHECKED)} settings x 3 episodes: "
          + ("bit-identical" if not differences else "DIFFERENT at " + "; ".join(differences)))
    figures: dict[str, float] = {"identical_settings": float(len(CHECKED) - len(differences)),
                                 "checked_settings": float(len(CHECKED)), "rounds": args.rounds}
    print(f"{'setting':<20}{'at commit ms':>14}{'here ms':>10}{'here/commit':>13}   (CPU per step, medians)")
    timed_settings = {"ee_delta": dict(control="ee_delta"), "joint_velocity": dict(control="joint_velocity"),
                      "no_camera_ee_delta": dict(control="ee_delta", camera=False)}
    for name, chosen in timed_settings.items():
        settings = dict(image_size=224, goal_mode="mask", mask_source="gt", **chosen)
        envs = {"commit": old_class(**settings), "here": ReachGraspEnv(**settings)}
        samples: dict[str, list[float]] = {"commit": [], "here": []}
        rng = np.random.default_rng(0)
        for round_index in range(args.rounds):
            actions = rng.uniform(-0.3, 0.3, (args.steps, envs["here"].action_space.shape[0]))
            order = list(envs) if round_index % 2 == 0 else list(envs)[::-1]
            for version in order:
                samples[version].append(cpu_ms_per_step(envs[version], actions, seed=round_index))
        ratio = statistics.median(h / c for h, c in zip(samples["here"], samples["commit"]))
        commit_ms, here_ms = (statistics.median(samples[k]) for k in ("commit", "here"))
        figures.update({f"{name}_cpu_ms_at_commit": round(commit_ms, 3), f"{name}_cpu_ms_here": round(here_ms, 3),
                        f"{name}_here_over_commit": round(ratio, 3)})
        print(f"{name:<20}{commit_ms:>14.3f}{here_ms:>10.3f}{ratio:>13.3f}")
        for env in envs.values():
            env.close()
    if args.json:
        write_json(args.json, "env_against_commit", figures)  # the commit is in the provenance's command
    return 0 if not differences else 1


if __name__ == "__main__":
    sys.exit(main())

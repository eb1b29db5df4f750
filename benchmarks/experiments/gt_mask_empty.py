"""How often the ground-truth goal mask is empty along scripted grasps, by phase and distance.

A question from issue 34: ``gt_local`` (exact masks in the actors) needs more env steps to
reach 0.5 than ``latest_pose`` (the detector's boxes, 120 ms late, moved with the camera's
pose) in every replicate (``results/README.md``, sections 12 and 15). One explanation would
be a GT mask that vanishes when the closing fingers hide the object, where the tracked box
would hold on. This counts the steps of ``ScriptedGrasper`` episodes (``cpu_learn.toml``'s
env: 48 px, one training object, ``ee_delta``) whose GT goal mask has no pixel set.

    .venv/bin/python -m benchmarks.experiments.gt_mask_empty [--episodes 30] [--json out.json]
"""

from __future__ import annotations

import argparse
import collections

from benchmarks.record import write_json

DISTANCE_BIN_M = 0.05
LAST_BIN = 6  # from 0.30 m on, one bin


def bin_name(distance: float) -> str:
    """The distance bin (pinch point to the goal's centre, m) a step's figures are counted in."""
    k = min(int(distance / DISTANCE_BIN_M), LAST_BIN)
    low = k * DISTANCE_BIN_M
    return f"{low:.2f} m on" if k == LAST_BIN else f"{low:.2f}-{low + DISTANCE_BIN_M:.2f} m"


def count_empty(episodes: int) -> dict:
    from actors.sim.env import ReachGraspEnv
    from actors.sim.scripted import ScriptedGrasper

    env = ReachGraspEnv(image_size=48, goal_mode="mask", mask_source="gt", control="ee_delta",
                        objects="train", n_objects=1, max_steps=100)
    expert = ScriptedGrasper()
    by_phase: dict[str, list[int]] = collections.defaultdict(lambda: [0, 0])
    by_distance: dict[str, list[int]] = collections.defaultdict(lambda: [0, 0])
    successes = 0
    for episode in range(episodes):
        env.reset(seed=episode)
        expert.reset(env)
        while True:
            obs, _, terminated, truncated, info = env.step(expert.act(env))
            empty = int(obs["goal_mask"].max() == 0)
            distance = bin_name(info["distance"])
            for table, key in ((by_phase, expert.phase), (by_distance, distance)):
                table[key][0] += empty
                table[key][1] += 1
            if terminated or truncated:
                successes += bool(info["success"])
                break
    env.close()
    steps = sum(n for _, n in by_phase.values())
    return {"episodes": episodes, "successes": successes, "steps": steps,
            "empty_steps": sum(e for e, _ in by_phase.values()),
            "by_phase": {k: {"empty": e, "steps": n} for k, (e, n) in by_phase.items()},
            "by_distance": {k: {"empty": e, "steps": n} for k, (e, n) in sorted(by_distance.items())}}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--json", metavar="PATH", help="also write the figures as one JSON object")
    args = parser.parse_args()
    figures = count_empty(args.episodes)
    print(f"{figures['successes']} of {figures['episodes']} scripted grasps succeeded; the GT goal mask was empty "
          f"at {figures['empty_steps']} of {figures['steps']} steps")
    for table in ("by_phase", "by_distance"):
        for key, row in figures[table].items():
            print(f"  {key:<14} empty {row['empty']} of {row['steps']}")
    if args.json:
        write_json(args.json, "gt_mask_empty", figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

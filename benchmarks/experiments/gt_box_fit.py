"""How big the GT goal box is near the object, fitted to its outline or to its 3D box's corners.

A question from issue 34: ``gt_local`` (exact masks in the actors) needs more env steps to
reach 0.5 than ``latest_pose`` (the detector's boxes, 120 ms late, moved with the camera's
pose), in every replicate. The pose-moved box is lifted onto a plane at the objects' middle
height and projected from there; the GT box was the image of the object's 3D bounding box,
whose top corners come close to a camera above the object. This measures, along scripted
grasps with action noise (``--noise``: 0 the expert's path, 1.0 the jerky motion of early
training) on ``cpu_learn.toml``'s env, per distance from the pinch point to the goal's centre:

- the goal mask's share of the 48 px image, for each ``env.gt_box_fit``;
- at the detector's 224 px, how many pixels each edge of the box lies outside the box around
  the goal's pixels in a segmentation render (what a perfect detector would draw), as medians;
- what a step's boxes cost (``VisibleBoxes.boxes``: projection and visibility rays) with one
  and three objects on the table, both fits timed side by side.

    .venv/bin/python -m benchmarks.experiments.gt_box_fit [--episodes 12] [--noise 0 1.0] [--json out.json]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np

from benchmarks.experiments.gt_mask_empty import bin_name
from benchmarks.record import write_json

FITS = ("corners", "outline")
DETECTOR_SIZE = 224


def pixel_box(env, renderer) -> np.ndarray | None:
    """The box around the goal object's pixels in a segmentation render of the wrist camera."""
    import mujoco

    renderer.update_scene(env.data, camera=env.cam)
    segmentation = renderer.render()
    pixels = np.isin(segmentation[..., 0], env.gt.object_geoms[env.names.index(env.goal)])
    pixels &= segmentation[..., 1] == mujoco.mjtObj.mjOBJ_GEOM
    if not pixels.any():
        return None
    ys, xs = np.nonzero(pixels)
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float64)


def measure(fit: str, episodes: int, noise: float) -> dict[str, dict[str, float]]:
    """Per distance bin: steps, mean mask share, the median excess over the pixel box per edge."""
    import mujoco

    from actors.sim.env import ReachGraspEnv
    from actors.sim.scripted import ScriptedGrasper

    env = ReachGraspEnv(image_size=48, goal_mode="mask", mask_source="gt", control="ee_delta", objects="train",
                        n_objects=1, max_steps=100, gt_box_fit=fit, detector_size=DETECTOR_SIZE)
    renderer = mujoco.Renderer(env.model, DETECTOR_SIZE, DETECTOR_SIZE)
    renderer.enable_segmentation_rendering()
    expert, rng = ScriptedGrasper(), np.random.default_rng(0)
    shares: dict[str, list[float]] = {}
    excess: dict[str, list[np.ndarray]] = {}
    for episode in range(episodes):
        env.reset(seed=episode)
        expert.reset(env)
        while True:
            action = expert.act(env) + rng.normal(0.0, noise, env.action_space.shape)
            obs, _, terminated, truncated, info = env.step(np.clip(action, -1, 1).astype(np.float32))
            where = bin_name(info["distance"])
            shares.setdefault(where, []).append(float((obs["goal_mask"] > 0).mean()))
            seen = pixel_box(env, renderer)
            if seen is not None and info["goal_box"] is not None:
                excess.setdefault(where, []).append((info["goal_box"] - seen) * (-1, -1, 1, 1))
            if terminated or truncated:
                break
    renderer.close()
    env.close()
    out = {}
    for where in sorted(shares):
        row = {"steps": len(shares[where]), "mask_share": float(np.mean(shares[where]))}
        if excess.get(where):
            medians = np.median(np.array(excess[where]), axis=0)
            row.update({f"excess_px_{edge}": float(v) for edge, v in zip(("x0", "y0", "x1", "y1"), medians)})
            row["boxed_steps"] = len(excess[where])
        out[where] = row
    return out


def boxes_cost_us(fit: str, n_objects: int, calls: int = 2000, rounds: int = 5) -> float:
    """Microseconds of ``VisibleBoxes.boxes`` per call (the best of ``rounds``), one step's state."""
    import timeit

    from actors.sim.env import ReachGraspEnv

    env = ReachGraspEnv(image_size=48, goal_mode="mask", control="ee_delta", objects="train", n_objects=n_objects,
                        gt_box_fit=fit)
    env.reset(seed=0)
    best = min(timeit.repeat(lambda: env.gt.boxes(env.data, env.cfg.detector_size), number=calls, repeat=rounds))
    env.close()
    return 1e6 * best / calls


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--noise", type=float, nargs="+", default=[0.0, 1.0])
    parser.add_argument("--json", metavar="PATH", help="also write the figures as one JSON object")
    args = parser.parse_args()
    figures: dict = {"episodes": args.episodes, "detector_size": DETECTOR_SIZE, "image_size": 48}
    for noise in args.noise:
        for fit in FITS:
            rows = measure(fit, args.episodes, noise)
            figures[f"noise_{noise:g}/{fit}"] = rows
            print(f"noise {noise:g}, gt_box_fit {fit!r}:")
            for where, row in rows.items():
                edges = " ".join(f"{row.get('excess_px_' + e, float('nan')):5.1f}" for e in ("x0", "y0", "x1", "y1"))
                print(f"  {where:<12} steps {row['steps']:4d}  mask share {row['mask_share']:.3f}  "
                      f"excess over the pixels (x0 y0 x1 y1) {edges}")
    for n_objects in (1, 3):
        costs = {fit: boxes_cost_us(fit, n_objects) for fit in FITS}
        figures[f"boxes_us/{n_objects}_objects"] = costs
        print(f"a step's boxes, {n_objects} object(s): corners {costs['corners']:.1f} us, outline "
              f"{costs['outline']:.1f} us ({costs['outline'] / costs['corners']:.2f}x)")
    if args.json:
        write_json(args.json, "gt_box_fit", figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

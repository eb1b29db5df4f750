"""Steps per second of one ReachGraspEnv process, each beside the bare MuJoCo cost of the same work.

Five settings: physics only (camera off), the 224 wrist camera, the camera plus the GT
goal mask (end-effector control, and joint-velocity control), and the camera plus the GT
mask plus an 800x800 detector frame every step. Beside each: a bare loop of ``mj_step``
(the same substeps, from the env's own states and actuator commands) plus one render of the same
scene at the same size(s), measured in the same run, the two taking turns every 20 steps (and
the settings in interleaved rounds) so that other load on the machine hits both alike. The
bare render is MuJoCo's own work only (update the
scene, render, read the pixels back: ``OffscreenCamera.render_raw``), not even the split into
the policy's planes; it draws every geom, as a loop on MuJoCo's API does, where the env's camera
leaves out those out of view (``actors/sim/view_culling.py``, the same pixels), so the env can
cost less than this floor. Beside it: the same frame culled as the env's is, the policy's
planes as the env makes them (culled, read upright where the driver inverts the read) and
flipped by OpenCV instead, and what ``mujoco.Renderer.render`` costs for the same frame.
Goals: one env step with the 224 camera and GT mask costs at most 1.15x the bare loop's
CPU, in both control modes; >= 400 steps/s.

"Envs per actor": an actor with several envs steps them all and then renders them all
(``step_deferring_frames``, then ``render_frames``), so the physics and the step's Python
run back to back, and so do the renders. Four envs (224 camera + GT mask, both control
modes) stepped that way and stepped one after the other (``step``), beside the bare loop in
both orders (each env's ``mj_step`` then its render; all the ``mj_step`` then all the
renders); the floor is the cheaper of the two. A third bare loop renders in runs with the
geoms out of view left out, as the env does: the env against it is what the step's own work
(control, GT boxes and mask, info) adds beyond its physics and frames. The four take turns every 5 steps of all the envs.

"Draw order": the wrist frame's render cost (MuJoCo's own work) with the scene as built,
the floor last, against the same scene with the floor first; and whether their pixels differ.

"Buffer size": one env step (224 camera + GT mask) with the camera's offscreen buffer the
frame's size (as built) against the model's (800 px, the detector's; MuJoCo's default); and
whether their pixels differ.

"Render threads": Mesa's software renderer picks its thread count once per process, so
the same env step (GT mask, 64 px, 224 px, and 224 px plus an 800 px detector frame) is
timed in child processes with ``LP_NUM_THREADS`` = the core count (Mesa's default) and 0
(on the calling thread, ``actors/sim/frames.py``'s default), rounds interleaved. Everything
above runs under the setting this process has (printed).

    .venv/bin/python -m benchmarks.parts.env_speed [--steps 300] [--rounds 3] [--json out.json]
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from actors.sim import ReachGraspEnv, frames
from actors.sim.frames import OffscreenCamera
from benchmarks.record import write_json

# Every setting names its control mode: the env's default is joint_velocity, and until
# 2026-12-16 the unnamed ones measured it under the ee_delta label.
SETTINGS = {
    "physics": dict(camera=False, goal_mode="onehot", control="ee_delta"),
    "camera224": dict(camera=True, goal_mode="onehot", control="ee_delta"),
    "camera224_gtmask": dict(camera=True, goal_mode="mask", mask_source="gt", control="ee_delta"),
    "camera224_gtmask_joint": dict(camera=True, goal_mode="mask", mask_source="gt", control="joint_velocity"),
    "camera224_gtmask_det800": dict(camera=True, goal_mode="mask", mask_source="gt", detector_frame=True,
                                    control="ee_delta"),
}


def timed(loop) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process, all its threads) of ``loop()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    loop()
    return time.perf_counter() - wall, time.process_time() - cpu


def paired_rates(env: ReachGraspEnv, renderers: list, steps: int, rng: np.random.Generator,
                 block: int = 20) -> tuple[float, float, float, float]:
    """-> (env steps/s, env steps per CPU-second, bare steps/s, bare steps per CPU-second).

    The env and its bare loop take turns every ``block`` steps: the env steps (keeping the physics
    state before every step and its actuator commands), then the bare loop replays those states,
    ``mj_step`` x substeps + one render per renderer (so the same contacts, the same views, across
    the env's resets and its undone steps): what the env costs at the very least. Turns this short
    put both under the same load, where this machine's speed drifts from one second to the next.
    """
    env.reset(seed=int(rng.integers(1 << 30)))
    totals = np.zeros(4)  # env wall, env CPU, bare wall, bare CPU
    for start in range(0, steps, block):
        actions = rng.uniform(-0.3, 0.3, (min(block, steps - start), env.action_space.shape[0]))
        states: list[tuple] = []
        totals[:2] += timed(functools.partial(env_block, env, actions, states))
        after = state_of(env)
        totals[2:] += timed(functools.partial(bare_block, env, renderers, states))
        go_on_from(env, after)
    return steps / totals[0], steps / totals[1], steps / totals[2], steps / totals[3]


KEPT_STATE = int(mujoco.mjtState.mjSTATE_FULLPHYSICS | mujoco.mjtState.mjSTATE_CTRL)


def state_of(env: ReachGraspEnv) -> np.ndarray:
    """The env's physics state and commands, for it to go on from after a bare loop used its data."""
    state = np.empty(mujoco.mj_stateSize(env.model, KEPT_STATE))
    mujoco.mj_getState(env.model, env.data, state, KEPT_STATE)
    return state


def go_on_from(env: ReachGraspEnv, state: np.ndarray) -> None:
    mujoco.mj_setState(env.model, env.data, state, KEPT_STATE)
    mujoco.mj_forward(env.model, env.data)


def env_block(env: ReachGraspEnv, actions: np.ndarray, states: list) -> None:
    """Step the env, keeping its physics state before every step and its commands."""
    d = env.data
    for a in actions:
        states.append((d.qpos.copy(), d.qvel.copy(), d.act.copy()))
        _, _, terminated, truncated, _ = env.step(a)
        states[-1] += (d.ctrl.copy(),)
        if terminated or truncated:
            env.reset()


def bare_block(env: ReachGraspEnv, renderers: list, states: list) -> None:
    """mj_step x substeps + one render per renderer from each of those states."""
    m, d = env.model, env.data
    for qpos, qvel, act, ctrl in states:
        d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:] = qpos, qvel, act, ctrl
        mujoco.mj_step(m, d, nstep=env.cfg.substeps)
        for r in renderers:
            r.render_raw(d, env.cam)


def frame_costs(env: ReachGraspEnv, raw: OffscreenCamera, flipping: OffscreenCamera, wrapper: mujoco.Renderer,
                frames: int) -> dict:
    """CPU ms of one frame of the env's current state: MuJoCo's own work; the policy's planes read
    upright (the env's way, where the driver inverts the read) and flipped by OpenCV; through
    mujoco.Renderer."""

    def raw_loop(cull: bool = False) -> None:
        for _ in range(frames):
            raw.render_raw(env.data, env.cam, cull=cull)

    def wrapper_loop() -> None:
        for _ in range(frames):
            wrapper.update_scene(env.data, camera=env.cam)
            wrapper.render()

    def planes_loop(camera: OffscreenCamera) -> None:
        for _ in range(frames):
            camera.render_planes(env.data, env.cam)

    return {"render_raw": timed(raw_loop)[1] / frames * 1e3,
            "render_raw_culled": timed(functools.partial(raw_loop, True))[1] / frames * 1e3,
            "planes_upright_read": timed(functools.partial(planes_loop, raw))[1] / frames * 1e3,
            "planes_flipped": timed(functools.partial(planes_loop, flipping))[1] / frames * 1e3,
            "mujoco_renderer": timed(wrapper_loop)[1] / frames * 1e3}


TURN_ROWS = 5  # steps of all an actor's envs per turn of each loop in "envs per actor"


def envs_per_actor_costs(n_envs: int, steps: int, rounds: int, image_size: int, **table: Any) -> dict[str, float]:
    """CPU ms per env step of ``n_envs`` envs stepped one by one and in two runs, beside the bare floors
    (``table``: more env settings, the objects say)."""
    figures: dict[str, float] = {}
    print(f"\nenvs per actor ({n_envs} envs, {image_size} camera + GT mask{', ' if table else ''}"
          f"{', '.join(f'{k} {v}' for k, v in table.items())}), CPU ms per env step:")
    print(f"{'control':<16}{'one by one':>12}{'two runs':>10}{'bare by env':>13}{'bare in runs':>14}{'bare culled':>13}"
          f"{'two runs/one by one':>21}{'two runs/bare':>15}{'two runs/culled':>16}")
    for control in ("ee_delta", "joint_velocity"):
        envs = [ReachGraspEnv(image_size=image_size, goal_mode="mask", mask_source="gt", control=control, **table)
                for _ in range(n_envs)]
        rng = np.random.default_rng(0)
        samples: dict[str, list[float]] = {"one_by_one": [], "two_runs": [], "bare_by_env": [], "bare_in_runs": [],
                                           "bare_in_runs_culled": []}
        width = envs[0].action_space.shape[0]
        for _ in range(rounds):
            for env, seed in zip(envs, rng.integers(1 << 30, size=n_envs)):
                env.reset(seed=int(seed))
            # The four loops take turns every TURN_ROWS steps of all the envs, in alternating
            # order: this machine's speed drifts from one second to the next.
            cpu = dict.fromkeys(samples, 0.0)
            for turn in range(0, steps, TURN_ROWS):
                rows = min(TURN_ROWS, steps - turn)
                states: list[list[tuple]] = [[] for _ in envs]
                for mode in ("one_by_one", "two_runs")[:: 1 if turn % (2 * TURN_ROWS) == 0 else -1]:
                    kept: list[list[tuple]] = states if mode == "two_runs" else [[] for _ in envs]
                    actions = rng.uniform(-0.3, 0.3, (rows, n_envs, width))
                    cpu[mode] += timed(functools.partial(multi_env_loop, envs, actions, kept, mode == "two_runs"))[1]
                after = [state_of(env) for env in envs]
                for mode in BARE_MODES[:: 1 if turn % (2 * TURN_ROWS) == 0 else -1]:
                    cpu[mode] += timed(functools.partial(multi_bare_loop, envs, states, mode != "bare_by_env",
                                                         mode == "bare_in_runs_culled"))[1]
                for env, state in zip(envs, after):
                    go_on_from(env, state)
            for mode, seconds in cpu.items():
                samples[mode].append(seconds / (steps * n_envs) * 1e3)
        row = {k: statistics.median(v) for k, v in samples.items()}
        floor = min(row["bare_by_env"], row["bare_in_runs"])
        for k, v in row.items():
            figures[f"envs{n_envs}_{control}_cpu_ms_{k}"] = round(v, 3)
        figures[f"envs{n_envs}_{control}_two_runs_over_one_by_one"] = round(row["two_runs"] / row["one_by_one"], 3)
        figures[f"envs{n_envs}_{control}_env_cost_over_bare_cpu"] = round(row["two_runs"] / floor, 3)
        figures[f"envs{n_envs}_{control}_goal_1_15_met"] = float(row["two_runs"] / floor <= 1.15)
        figures[f"envs{n_envs}_{control}_env_cost_over_culled_bare_cpu"] = round(
            row["two_runs"] / row["bare_in_runs_culled"], 3)
        print(f"{control:<16}{row['one_by_one']:>12.3f}{row['two_runs']:>10.3f}{row['bare_by_env']:>13.3f}"
              f"{row['bare_in_runs']:>14.3f}{row['bare_in_runs_culled']:>13.3f}"
              f"{row['two_runs'] / row['one_by_one']:>21.2f}{row['two_runs'] / floor:>15.2f}"
              f"{row['two_runs'] / row['bare_in_runs_culled']:>16.2f}")
        for env in envs:
            env.close()
    return figures


def multi_env_loop(envs: list, actions: np.ndarray, states: list, two_runs: bool) -> None:
    """Step every env per action row, as an actor does: one by one, or all then all their frames.
    Keeps each env's state before every step and its commands (``states``) for the bare loop."""
    for row in actions:
        stepped = []
        for env, a, kept in zip(envs, row, states):
            d = env.data
            kept.append((d.qpos.copy(), d.qvel.copy(), d.act.copy()))
            stepped.append(env.step_deferring_frames(a) if two_runs else env.step(a))
            kept[-1] += (d.ctrl.copy(),)
        if two_runs:
            for env, (obs, *_, info) in zip(envs, stepped):
                env.render_frames(obs, info)
        for env, (_, _, terminated, truncated, _) in zip(envs, stepped):
            if terminated or truncated:
                env.reset()


# The floors: MuJoCo's own render of every geom (as a bare loop on MuJoCo's API does), env by
# env or in two runs; and, beside them, the same frames with the geoms out of view left out as
# the env's camera does (actors/sim/view_culling.py): what the env's step adds beyond its frames.
BARE_MODES = ("bare_by_env", "bare_in_runs", "bare_in_runs_culled")


def multi_bare_loop(envs: list, states: list, in_runs: bool, cull: bool = False) -> None:
    """mj_step + one render per env and step, from the envs' own states: by env, or in two runs
    (``cull``: with the geoms out of view left out)."""
    for step in range(len(states[0])):
        for env, kept in zip(envs, states):
            d = env.data
            d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:] = kept[step]
            mujoco.mj_step(env.model, d, nstep=env.cfg.substeps)
            if not in_runs:
                env._rgb.render_raw(d, env.cam)
        if in_runs:
            for env in envs:
                env._rgb.render_raw(env.data, env.cam, cull=cull)


def floor_first_xml(xml: str) -> str:
    """The same scene with the floor the first geom of the world body (drawn first)."""
    start, end = xml.index('<body name="ground">'), xml.index("</body>", xml.index('<body name="ground">'))
    floor = xml[xml.index("<geom", start):end].strip()
    xml = xml[:start] + xml[end + len("</body>"):]
    return xml.replace("<worldbody>", f"<worldbody>{floor}", 1)


def render_states(env: ReachGraspEnv, states: list) -> None:
    for qpos in states:
        env.data.qpos[:] = qpos
        mujoco.mj_kinematics(env.model, env.data)
        mujoco.mj_camlight(env.model, env.data)
        env._rgb.render_raw(env.data, env.cam)


def draw_order_costs(steps: int, rounds: int, image_size: int) -> dict[str, float]:
    """CPU ms of one wrist frame (MuJoCo's work) with the floor last (as built) and first, on the
    states of an episode; the pixels that differ, and the steps whose physics differ (both
    models stepped with the same actions)."""
    from actors.sim import robot

    env = ReachGraspEnv(image_size=image_size, goal_mode="mask", mask_source="gt", control="ee_delta")
    built = robot.scene_xml
    robot.scene_xml = lambda *a: floor_first_xml(built(*a))
    try:
        old = ReachGraspEnv(image_size=image_size, goal_mode="mask", mask_source="gt", control="ee_delta")
    finally:
        robot.scene_xml = built
    assert old.model.geom("floor").id == 0 and env.model.geom("floor").id == env.model.ngeom - 1
    rng, differing, samples = np.random.default_rng(0), 0, {"floor_last": [], "floor_first": []}
    physics_differs = 0
    for _ in range(rounds):
        states = []
        seed = int(rng.integers(1 << 30))
        env.reset(seed=seed)
        old.reset(seed=seed)
        for a in rng.uniform(-0.5, 0.5, (steps, 4)):
            done = any(env.step(a)[2:4])
            old.step(a)
            physics_differs += not np.array_equal(env.data.qpos, old.data.qpos)
            if done:
                env.reset()
                old.reset()
            states.append(env.data.qpos.copy())
        for name, e in (("floor_last", env), ("floor_first", old)):
            samples[name].append(timed(functools.partial(render_states, e, states))[1] / steps * 1e3)
        for qpos in states[:: max(1, steps // 20)]:
            for e in (env, old):
                e.data.qpos[:] = qpos
                mujoco.mj_kinematics(e.model, e.data)
                mujoco.mj_camlight(e.model, e.data)
            differing += int((env._rgb.render_raw(env.data, env.cam) != old._rgb.render_raw(old.data, old.cam)).sum())
    last, first = (statistics.median(samples[k]) for k in ("floor_last", "floor_first"))
    print(f"\ndraw order, one {image_size} wrist frame: floor last {last:.3f} ms of CPU, floor first {first:.3f} "
          f"({last / first:.2f}x); differing pixel values over the sampled states: {differing}; steps whose "
          f"physics differ: {physics_differs} of {steps * rounds}")
    env.close()
    old.close()
    return {"draw_order_cpu_ms_floor_last": round(last, 3), "draw_order_cpu_ms_floor_first": round(first, 3),
            "draw_order_last_over_first": round(last / first, 3), "draw_order_differing_values": float(differing),
            "draw_order_steps_whose_physics_differ": float(physics_differs), "draw_order_steps": float(steps * rounds)}


def model_buffer_camera(model: mujoco.MjModel, size: int) -> OffscreenCamera:
    """A camera with the buffer MuJoCo gives by default (the model's offwidth x offheight)."""
    sized = frames.frame_sized_context
    frames.frame_sized_context = lambda m, w, h: mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
    try:
        return OffscreenCamera(model, size, size)
    finally:
        frames.frame_sized_context = sized


def env_loop(env: ReachGraspEnv, actions: np.ndarray) -> None:
    for a in actions:
        if any(env.step(a)[2:4]):
            env.reset()


def buffer_size_costs(steps: int, rounds: int, image_size: int) -> dict[str, float]:
    """CPU ms per env step (GT mask, ee_delta) with the camera's buffer the frame's size (as
    built) and the model's (the detector's size), on the same seeds and actions; and whether
    their pixels differ."""
    sized = ReachGraspEnv(image_size=image_size, goal_mode="mask", mask_source="gt", control="ee_delta")
    whole = ReachGraspEnv(image_size=image_size, goal_mode="mask", mask_source="gt", control="ee_delta")
    whole._rgb.close()
    whole._rgb = model_buffer_camera(whole.model, image_size)
    buffer = whole.model.vis.global_.offwidth
    rng, differing, samples = np.random.default_rng(0), 0, {"frame_sized": [], "model_sized": []}
    for _ in range(rounds):
        seed, actions = int(rng.integers(1 << 30)), rng.uniform(-0.5, 0.5, (steps, 4))
        for name, env in (("frame_sized", sized), ("model_sized", whole)):
            env.reset(seed=seed)
            samples[name].append(timed(functools.partial(env_loop, env, actions))[1] / steps * 1e3)
        differing += int((sized.observation()["rgb"] != whole.observation()["rgb"]).sum())
    frame, model = (statistics.median(samples[k]) for k in ("frame_sized", "model_sized"))
    print(f"\nbuffer size, one env step (224 camera + GT mask, ee_delta): the buffer {image_size} px (the frame's) "
          f"{frame:.3f} ms of CPU, {buffer} px (the model's) {model:.3f} ({frame / model:.2f}x); differing pixel "
          f"values over {rounds} final states: {differing}")
    sized.close()
    whole.close()
    return {"buffer_cpu_ms_frame_sized": round(frame, 3), "buffer_cpu_ms_model_sized": round(model, 3),
            "buffer_model_px": float(buffer), "buffer_frame_over_model": round(frame / model, 3),
            "buffer_differing_values": float(differing)}


RENDER_THREADS_CHILD = """
import sys, time
import numpy as np
from actors.sim import ReachGraspEnv
size, detector_frame, steps = int(sys.argv[1]), sys.argv[2] == "1", int(sys.argv[3])
env = ReachGraspEnv(image_size=size, goal_mode="mask", mask_source="gt", control="ee_delta",
                    detector_frame=detector_frame)
actions = np.random.default_rng(0).uniform(-0.3, 0.3, (steps + 20, 4))
env.reset(seed=0)
for i, a in enumerate(actions):
    if i == 20:
        wall, cpu = time.perf_counter(), time.process_time()
    if any(env.step(a)[2:4]):
        env.reset()
print((time.perf_counter() - wall) / steps * 1e3, (time.process_time() - cpu) / steps * 1e3)
"""
RENDER_THREAD_SETTINGS = {"64": (64, False), "224": (224, False), "224_det800": (224, True)}


def render_thread_costs(steps: int, rounds: int) -> dict[str, float]:
    """ms of wall and CPU per env step, each setting with Mesa's threads and on the calling thread."""
    root = Path(__file__).resolve().parents[2]
    threads = {"threads": str(os.cpu_count() or 1), "in_thread": "0"}
    samples: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for _ in range(rounds):
        for name, (size, detector_frame) in RENDER_THREAD_SETTINGS.items():
            for mode, value in threads.items():
                env = dict(os.environ, LP_NUM_THREADS=value, MUJOCO_GL="egl", PYTHONPATH=str(root))
                out = subprocess.run([sys.executable, "-c", RENDER_THREADS_CHILD, str(size),
                                      str(int(detector_frame)), str(steps // (4 if detector_frame else 1))],
                                     cwd=root, env=env, capture_output=True, text=True, check=True).stdout
                wall_ms, cpu_ms = map(float, out.split())
                samples.setdefault((name, mode), []).append((wall_ms, cpu_ms))
    figures: dict[str, float] = {}
    print(f"\nrender threads (LP_NUM_THREADS {threads['threads']} = Mesa's default, against 0), "
          f"GT mask, ee_delta, ms per env step:")
    print(f"{'setting':<14}{'wall threads':>14}{'wall in-thread':>16}{'CPU threads':>13}{'CPU in-thread':>15}"
          f"{'CPU ratio':>11}")
    for name in RENDER_THREAD_SETTINGS:
        row = {}
        for mode in threads:
            for i, kind in enumerate(("wall", "cpu")):
                row[f"{kind}_{mode}"] = statistics.median(s[i] for s in samples[(name, mode)])
                figures[f"render_threads_{name}_{kind}_ms_{mode}"] = round(row[f"{kind}_{mode}"], 3)
        ratio = row["cpu_in_thread"] / row["cpu_threads"]
        figures[f"render_threads_{name}_cpu_in_thread_over_threads"] = round(ratio, 3)
        figures[f"render_threads_{name}_wall_in_thread_over_threads"] = round(
            row["wall_in_thread"] / row["wall_threads"], 3)
        print(f"{name:<14}{row['wall_threads']:>14.3f}{row['wall_in_thread']:>16.3f}{row['cpu_threads']:>13.3f}"
              f"{row['cpu_in_thread']:>15.3f}{ratio:>11.2f}")
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300, help="env steps per measurement")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds; the median is reported")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--detector-size", type=int, default=800)
    parser.add_argument("--json", metavar="PATH", help="write the figures as one flat JSON object")
    parser.add_argument("--skip-render-threads", action="store_true", help="leave out the render-threads section")
    parser.add_argument("--envs-per-actor", type=int, default=4, help="envs of the 'envs per actor' section")
    parser.add_argument("--envs-per-actor-only", action="store_true",
                        help="only the 'envs per actor' section, at --image-size and at cpu_learn.toml's 48 px with"
                             " one object (the actor's default mode)")
    args = parser.parse_args()
    if args.envs_per_actor_only:
        figures: dict[str, float] = {"steps_per_measurement": args.steps, "rounds": args.rounds,
                                     "image_size": args.image_size, "envs_per_actor": args.envs_per_actor}
        figures.update(envs_per_actor_costs(args.envs_per_actor, args.steps // args.envs_per_actor, args.rounds,
                                            args.image_size))
        figures.update({f"cpu_learn48_{k}": v for k, v in envs_per_actor_costs(
            args.envs_per_actor, args.steps // args.envs_per_actor, args.rounds, 48, objects="train", n_objects=1).items()})
        figures["load_average_1min"] = round(os.getloadavg()[0], 2)
        if args.json:
            write_json(args.json, "env_speed", figures)
        return 0
    print(f"this process renders with LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS')!r}")

    envs = {k: ReachGraspEnv(image_size=args.image_size, detector_size=args.detector_size, **v)
            for k, v in SETTINGS.items()}
    any_env = envs["physics"]
    cam = OffscreenCamera(any_env.model, args.image_size, args.image_size)
    det = OffscreenCamera(any_env.model, args.detector_size, args.detector_size)
    flipping = OffscreenCamera(any_env.model, args.image_size, args.image_size, upright_reads=False)
    wrapper = mujoco.Renderer(any_env.model, args.image_size, args.image_size)
    bare = {"physics": [], "camera224": [cam], "camera224_gtmask": [cam], "camera224_gtmask_joint": [cam],
            "camera224_gtmask_det800": [cam, det]}
    rng = np.random.default_rng(0)
    runs: dict[str, list[tuple[float, float, float, float]]] = {k: [] for k in SETTINGS}
    frame_cpu_ms: dict[str, list[float]] = {"render_raw": [], "render_raw_culled": [], "planes_upright_read": [],
                                            "planes_flipped": [], "mujoco_renderer": []}
    for _ in range(args.rounds):
        for k, env in envs.items():
            runs[k].append(paired_rates(env, bare[k], args.steps, rng))
        for name, ms in frame_costs(envs["camera224"], cam, flipping, wrapper, args.steps).items():
            frame_cpu_ms[name].append(ms)

    figures: dict[str, float] = {"steps_per_measurement": args.steps, "rounds": args.rounds,
                                 "image_size": args.image_size, "detector_size": args.detector_size}
    # Wall-clock rates suffer from whatever else runs on the machine; steps per CPU-second
    # (this process's threads only) estimate the rate with the cores to ourselves.
    print(f"{'setting':<26}{'env steps/s':>12}{'bare steps/s':>14}{'env/bare':>10}"
          f"{'env steps/cpu-s':>17}{'bare steps/cpu-s':>18}{'env/bare':>10}")
    for k in SETTINGS:
        e, e_cpu, b, b_cpu = (statistics.median(r[i] for r in runs[k]) for i in range(4))
        for name, value in (("env_steps_per_s", e), ("bare_steps_per_s", b), ("env_over_bare", e / b),
                            ("env_steps_per_cpu_s", e_cpu), ("bare_steps_per_cpu_s", b_cpu),
                            ("env_over_bare_cpu", e_cpu / b_cpu)):
            figures[f"{k}_{name}"] = round(value, 3 if "over" in name else 1)
        print(f"{k:<26}{e:>12.0f}{b:>14.0f}{e / b:>10.2f}{e_cpu:>17.0f}{b_cpu:>18.0f}{e_cpu / b_cpu:>10.2f}")
    frame_ms = {k: statistics.median(v) for k, v in frame_cpu_ms.items()}
    for k, v in frame_ms.items():
        figures[f"frame_cpu_ms_{k}"] = round(v, 3)
    figures["frame_planes_upright_over_flipped"] = round(frame_ms["planes_upright_read"] / frame_ms["planes_flipped"], 3)
    figures["frame_reads_upright"] = float(cam.reads_upright)
    print(f"one {args.image_size} frame: {frame_ms['render_raw']:.3f} ms of CPU for MuJoCo's own work (the bare "
          f"loops' render), {frame_ms['render_raw_culled']:.3f} with the geoms out of view left out (the env's); "
          f"the policy's planes {frame_ms['planes_upright_read']:.3f} read upright "
          f"({'the driver inverts the read' if cam.reads_upright else 'NOT inverted here'}), "
          f"{frame_ms['planes_flipped']:.3f} flipped by OpenCV; {frame_ms['mujoco_renderer']:.3f} through "
          "mujoco.Renderer.render")
    for k in ("camera224_gtmask", "camera224_gtmask_joint"):
        cost = figures[f"{k}_bare_steps_per_cpu_s"] / figures[f"{k}_env_steps_per_cpu_s"]
        figures[f"{k}_env_cost_over_bare_cpu"] = round(cost, 3)
        figures[f"{k}_goal_1_15_met"] = float(cost <= 1.15)
        print(f"{k}: one env step costs {cost:.2f}x the bare loop's CPU (goal <= 1.15: "
              f"{'met' if cost <= 1.15 else 'NOT met'})")
    target = figures["camera224_gtmask_env_steps_per_s"]
    target_cpu = figures["camera224_gtmask_env_steps_per_cpu_s"]
    figures["target_400_met"] = float(target >= 400)
    figures["lp_num_threads"] = float(os.environ.get("LP_NUM_THREADS", "-1"))
    figures.update(envs_per_actor_costs(args.envs_per_actor, args.steps // args.envs_per_actor, args.rounds,
                                        args.image_size))
    figures.update(draw_order_costs(args.steps, args.rounds, args.image_size))
    figures.update(buffer_size_costs(args.steps, args.rounds, args.image_size))
    if not args.skip_render_threads:
        figures.update(render_thread_costs(args.steps, args.rounds))
    figures["load_average_1min"] = round(os.getloadavg()[0], 2)
    print(f"target >= 400 steps/s with the {args.image_size} camera and GT mask: "
          f"{'met' if target >= 400 else 'NOT met'} ({target:.0f} wall, {target_cpu:.0f} per CPU-second); "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    if args.json:
        write_json(args.json, "env_speed", figures)
    for env in envs.values():
        env.close()
    for r in (cam, det, flipping, wrapper):
        r.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

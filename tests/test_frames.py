"""OffscreenCamera: the env's renders, pixel for pixel what mujoco.Renderer gives, in either layout."""

from __future__ import annotations

import gc
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from actors.sim import ReachGraspEnv  # noqa: E402
from actors.sim.frames import OffscreenCamera  # noqa: E402
from protocol.config_loading import ConfigError  # noqa: E402


@pytest.mark.parametrize("upright_reads", [True, False], ids=["reads-inverted-by-the-driver", "flipped-by-opencv"])
def test_frames_match_mujoco_renderer_in_both_layouts(upright_reads):
    env = ReachGraspEnv(image_size=48, detector_size=96, n_objects=3)
    env.reset(seed=7)
    for _ in range(5):
        env.step(env.action_space.sample())
    reference = mujoco.Renderer(env.model, 40, 64)
    camera = OffscreenCamera(env.model, 40, 64, upright_reads=upright_reads)  # not square: rows must not swap
    if not upright_reads:
        assert not camera.reads_upright
    reference.update_scene(env.data, camera=env.cam)
    expected = reference.render()
    assert expected.std() > 0, "the frame shows something"
    np.testing.assert_array_equal(camera.render(env.data, env.cam), expected)
    np.testing.assert_array_equal(camera.render_planes(env.data, env.cam), expected.transpose(2, 0, 1))
    raw_rows = expected if camera.reads_upright else expected[::-1]
    np.testing.assert_array_equal(camera.render_raw(env.data, env.cam), raw_rows)

    free = mujoco.MjvCamera()
    mujoco.mjv_defaultFreeCamera(env.model, free)
    reference.update_scene(env.data, camera=free)
    np.testing.assert_array_equal(camera.render(env.data, free), reference.render())
    reference.close()
    camera.close()
    env.close()


def test_the_headless_renderer_reads_frames_upright():
    # Mesa (all a headless machine has) inverts the read, which spares every frame a flip.
    env = ReachGraspEnv(image_size=32, camera=False)
    camera = OffscreenCamera(env.model, 32, 32)
    assert camera.reads_upright, "GL_MESA_pack_invert missing: frames fall back to an OpenCV flip"
    camera.close()
    env.close()


def test_each_frame_is_a_new_array():
    env = ReachGraspEnv(image_size=32, detector_size=64)
    obs, _ = env.reset(seed=0)
    first = obs["rgb"].copy()
    for _ in range(3):
        env.step(np.ones(env.action_space.shape))
    np.testing.assert_array_equal(obs["rgb"], first)  # later renders did not write into it
    env.close()


def test_a_camera_renders_any_frame_size_the_model_names_or_not():
    # Each camera's buffer is its frame's size, so a frame wider than the model's <global
    # offwidth> renders, with the pixels mujoco.Renderer gives from a model that allows it.
    env = ReachGraspEnv(image_size=32, detector_size=64, n_objects=3)
    env.reset(seed=2)
    width = env.model.vis.global_.offwidth + 16
    camera = OffscreenCamera(env.model, 24, width)
    frame = camera.render(env.data, env.cam)
    assert env.model.vis.global_.offwidth == width - 16, "the model is left as it was"
    env.model.vis.global_.offwidth = width
    reference = mujoco.Renderer(env.model, 24, width)
    reference.update_scene(env.data, camera=env.cam)
    np.testing.assert_array_equal(frame, reference.render())
    reference.close()
    camera.close()
    env.close()


def test_an_empty_or_huge_frame_and_a_closed_camera_say_what_to_do():
    env = ReachGraspEnv(image_size=32, detector_size=64, camera=False)
    with pytest.raises(ConfigError, match="no pixels"):
        OffscreenCamera(env.model, 0, 32)
    with pytest.raises(ConfigError, match="smaller frame"):
        OffscreenCamera(env.model, 32, 1 << 16)  # past any driver's frame buffer
    camera = OffscreenCamera(env.model, 32, 32)
    camera.close()
    with pytest.raises(RuntimeError, match="closed"):
        camera.render(env.data, env.cam)
    env.close()


RENDER_ONE_FRAME = """
import hashlib, os
from actors.sim import ReachGraspEnv
env = ReachGraspEnv(image_size=48, n_objects=3)
obs, _ = env.reset(seed=3)
print(os.environ.get("LP_NUM_THREADS"), hashlib.sha1(obs["rgb"].tobytes()).hexdigest())
"""


def test_software_rendering_runs_on_the_calling_thread_unless_the_user_says_otherwise():
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent

    def render(**extra: str) -> list[str]:
        env = {k: v for k, v in os.environ.items() if k != "LP_NUM_THREADS"} | {"MUJOCO_GL": "egl", **extra}
        return subprocess.run([sys.executable, "-c", RENDER_ONE_FRAME], cwd=root, env=env, capture_output=True,
                              text=True, check=True).stdout.split()

    default, chosen = render(), render(LP_NUM_THREADS="2")
    assert default[0] == "0", "frames.py's default: less CPU a step at the policy's sizes"
    assert chosen[0] == "2", "a user's own LP_NUM_THREADS is kept"
    assert default[1] == chosen[1], "the thread count changes the cost, never the pixels"


def test_an_env_dropped_without_close_leaves_the_others_frames_intact():
    # Each GL context numbers its textures and buffers alike; a camera freed by the garbage
    # collector must free its own, not those of the camera that happens to be current.
    first = ReachGraspEnv(image_size=32, n_objects=3)
    expected = first.reset(seed=1)[0]["rgb"]
    dropped = ReachGraspEnv(image_size=32, n_objects=3)
    kept = ReachGraspEnv(image_size=32, n_objects=3)  # the current context from here on
    del dropped
    gc.collect()
    np.testing.assert_array_equal(kept.reset(seed=1)[0]["rgb"], expected)
    np.testing.assert_array_equal(first.reset(seed=1)[0]["rgb"], expected)
    first.close()
    kept.close()


def culled_and_full_frames(env: ReachGraspEnv, camera: OffscreenCamera, camera_id: int, steps: int):
    """Along a random episode: (the culled frame equals the full one at every step, the fewest geoms
    a culled scene drew)."""
    rng = np.random.default_rng(0)
    env.reset(seed=4)
    same, fewest = True, env.model.ngeom
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        full = camera.render_raw(env.data, camera_id).copy()
        same &= np.array_equal(camera.render_raw(env.data, camera_id, cull=True), full)
        fewest = min(fewest, camera._scene.ngeom)
        if terminated or truncated:
            env.reset(seed=int(rng.integers(1 << 30)))
    return same, fewest


def test_frames_leave_out_the_geoms_out_of_view_and_keep_every_pixel():
    # The software renderer pays for every geom in the scene, seen or not (actors/sim/view_culling.py).
    env = ReachGraspEnv(image_size=48, n_objects=3, control="ee_delta")
    groups = env.model.geom_group.copy()
    wrist = OffscreenCamera(env.model, 40, 64)  # not square: the sides' slopes differ
    same, fewest = culled_and_full_frames(env, wrist, env.cam, steps=60)
    assert same, "a culled frame differs from the full one"
    assert fewest < env.model.ngeom - 10, "the arm behind the camera and the parked objects are left out"
    scene = OffscreenCamera(env.model, 48, 64)
    same, _ = culled_and_full_frames(env, scene, env.model.camera("scene").id, steps=10)
    assert same, "the overview camera's culled frame differs from the full one"
    np.testing.assert_array_equal(env.model.geom_group, groups)  # the model is left as it was
    obs, _ = env.reset(seed=2)
    np.testing.assert_array_equal(obs["rgb"], env._rgb.render_planes(env.data, env.cam))
    assert env._rgb.cull_out_of_view, "the env's frames are culled"
    for camera in (wrist, scene):
        camera.close()
    env.close()


def test_a_model_with_every_geom_group_taken_renders_every_geom():
    env = ReachGraspEnv(image_size=32, n_objects=3)
    env.reset(seed=1)
    env.model.geom_group[:] = np.arange(env.model.ngeom) % mujoco.mjNGROUP  # no group left to hide geoms in
    camera = OffscreenCamera(env.model, 32, 32)
    frame = camera.render_raw(env.data, env.cam, cull=True).copy()
    assert not camera._out_of_view[env.cam].usable
    np.testing.assert_array_equal(frame, camera.render_raw(env.data, env.cam))
    camera.close()
    env.close()


def test_culled_frames_keep_every_pixel_up_close_through_a_grasp():
    # Random actions seldom bring the camera in among the objects; the scripted expert's grasps
    # do, where a geom may lie around or behind the camera and still show.
    from actors.sim import ScriptedGrasper

    env = ReachGraspEnv(image_size=48, n_objects=3, control="ee_delta")
    expert = ScriptedGrasper()
    compared = grasped = 0
    for episode in range(2):
        env.reset(seed=episode)
        expert.reset(env)
        for _ in range(100):
            _, _, terminated, truncated, info = env.step(expert.act(env))
            full = env._rgb.render_raw(env.data, env.cam).copy()
            np.testing.assert_array_equal(env._rgb.render_raw(env.data, env.cam, cull=True), full)
            compared += 1
            if terminated or truncated:
                grasped += bool(info["success"])
                break
    assert grasped == 2 and compared > 60
    env.close()


def test_an_orthographic_camera_renders_every_geom():
    # Its view is a box, not the pyramid the culling assumes.
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><light pos="0 0 3"/><camera name="top" projection="orthographic" fovy="4" pos="0 0 2"/>'
        '<geom type="box" size=".3 .3 .3" pos="1.5 0 0" rgba="1 0 0 1"/><geom type="plane" size="5 5 .1"/>'
        '</worldbody></mujoco>')
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    camera = OffscreenCamera(model, 32, 32)
    frame = camera.render_raw(data, 0, cull=True).copy()
    assert not camera._out_of_view[0].usable
    np.testing.assert_array_equal(frame, camera.render_raw(data, 0))
    assert (frame[..., 0] > 200).any(), "the box beside the view's centre shows"
    camera.close()

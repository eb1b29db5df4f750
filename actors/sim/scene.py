"""Building the scene model and the pictures rendered outside the step loop.

``build_model`` puts the robot (robot.py), the table and the objects (objects.py) into one
MuJoCo model; ``object_local_box`` gives each object's bounding box and ``object_outline``
the points on its surface that its GT box is fitted to (``env.gt_box_fit``);
``render_goal_image`` makes the canonical goal pictures of ``goal_mode="image"``.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402

from actors.sim import objects as objs  # noqa: E402
from actors.sim import robot  # noqa: E402
from actors.sim.camera import box_corners  # noqa: E402
from protocol.config import EnvConfig  # noqa: E402
from protocol.config_loading import ConfigError  # noqa: E402


def object_local_box(model, body: int) -> np.ndarray:
    """(8, 3) corners of a body's bounding box in its own frame, tight around its primitive geoms."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    g_type = mujoco.mjtGeom
    for g in np.flatnonzero(model.geom_bodyid == body):
        flat = np.zeros(9)
        mujoco.mju_quat2Mat(flat, model.geom_quat[g])
        rot = flat.reshape(3, 3)
        size, kind = model.geom_size[g], model.geom_type[g]
        if kind == g_type.mjGEOM_SPHERE:
            half = np.full(3, size[0])
        elif kind == g_type.mjGEOM_CAPSULE:
            half = np.abs(rot[:, 2]) * size[1] + size[0]
        elif kind == g_type.mjGEOM_CYLINDER:
            half = np.abs(rot[:, 2]) * size[1] + size[0] * np.sqrt(np.clip(1 - rot[:, 2] ** 2, 0, 1))
        elif kind == g_type.mjGEOM_ELLIPSOID:
            half = np.sqrt(((rot * size[:3]) ** 2).sum(axis=1))
        else:  # boxes and anything else: the rotated box of MuJoCo's own geom bounds
            centre, aabb_half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
            pts = box_corners(aabb_half, centre) @ rot.T + model.geom_pos[g]
            lo, hi = np.minimum(lo, pts.min(0)), np.maximum(hi, pts.max(0))
            continue
        lo, hi = np.minimum(lo, model.geom_pos[g] - half), np.maximum(hi, model.geom_pos[g] + half)
    return box_corners((hi - lo) / 2, (hi + lo) / 2)


def object_outline(model, body: int) -> np.ndarray:
    """(P, 3) points on the surface of a body's primitive geoms, in its own frame: those whose
    projection bounds the body's image from any viewpoint (its convex hull's extreme points).

    A detector boxes what it sees, the object's outline. The box around the eight corners of
    its 3D bounding box is larger, the more so the closer the camera: a round object seen from
    a hand's width fills the whole view that way, where its outline fills a third of it
    (benchmarks/experiments/gt_box_fit.py). Spheres, ellipsoids and capsule ends are sampled at
    OUTLINE_DIRECTIONS directions (within 2% of the radius), cylinder rims at RIM_POINTS points.
    """
    g_type = mujoco.mjtGeom
    sphere = fibonacci_directions(OUTLINE_DIRECTIONS)
    rim = np.linspace(0.0, 2 * np.pi, RIM_POINTS, endpoint=False)
    circle = np.stack([np.cos(rim), np.sin(rim), np.zeros_like(rim)], axis=1)
    clouds = []
    for g in np.flatnonzero(model.geom_bodyid == body):
        size, kind = model.geom_size[g], model.geom_type[g]
        if kind == g_type.mjGEOM_SPHERE:
            local = sphere * size[0]
        elif kind == g_type.mjGEOM_ELLIPSOID:
            local = sphere * size[:3]
        elif kind == g_type.mjGEOM_CAPSULE:  # two half spheres, the ends of its axis (local z)
            local = sphere * size[0] + np.where(sphere[:, 2:] >= 0, 1.0, -1.0) * np.array([0.0, 0.0, size[1]])
        elif kind == g_type.mjGEOM_CYLINDER:  # its two rims
            local = np.concatenate([circle * size[0] + (0.0, 0.0, z) for z in (-size[1], size[1])])
        else:  # boxes and anything else: the corners of MuJoCo's own geom bounds
            local = box_corners(model.geom_aabb[g, 3:], model.geom_aabb[g, :3])
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[g])
        clouds.append(local @ rot.reshape(3, 3).T + model.geom_pos[g])
    points = np.concatenate(clouds)
    # Keep the points that lie furthest out along some direction: the rest are inside the hull,
    # and no camera sees them at the edge of the object's image.
    extreme = np.unique(np.argmax(points @ fibonacci_directions(SUPPORT_DIRECTIONS).T, axis=0))
    return points[extreme]


OUTLINE_DIRECTIONS = 64
RIM_POINTS = 24
SUPPORT_DIRECTIONS = 400


def fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    angle = np.pi * (1.0 + 5 ** 0.5) * i
    return np.stack([r * np.cos(angle), r * np.sin(angle), z], axis=1)


def build_model(names: tuple[str, ...], cfg: EnvConfig) -> mujoco.MjModel:
    bodies = objs.table_xml() + "".join(objs.object_xml(n, objs.parked_position(i)) for i, n in enumerate(names))
    offscreen = max(cfg.detector_size, cfg.image_size, 640)
    if cfg.robot_assets_dir:
        check_robot_assets(cfg.robot_assets_dir)
    xml = robot.scene_xml(bodies, offscreen, cfg.control_period_s / cfg.substeps)
    model = mujoco.MjModel.from_xml_string(xml)
    objs.scale_object_masses(model, [model.body(n).id for n in names])
    return model


MENAGERIE_FILES = ("universal_robots_ur10e/ur10e.xml", "robotiq_2f85/2f85.xml")


def check_robot_assets(directory: str) -> None:
    """``robot_assets_dir``: say what is missing, or that this build cannot load them yet."""
    missing = [f for f in MENAGERIE_FILES if not (Path(directory) / f).is_file()]
    if missing:
        raise ConfigError(
            f"robot_assets_dir = {directory!r} lacks {', '.join(missing)}; point it at a MuJoCo Menagerie "
            "checkout, or leave it empty for the built-in UR10e + 2F-85-like model"
        )
    raise ConfigError(
        f"robot_assets_dir = {directory!r} holds the Menagerie models, but loading them is not implemented "
        "in this build; leave robot_assets_dir empty for the built-in model (same DH geometry and limits)"
    )


def render_goal_image(env, name: str) -> np.ndarray:
    """Render ``name`` alone on the table from above-front, the rest of the scene left as it was."""
    d = env.data
    saved = (d.qpos.copy(), d.qvel.copy())
    for k in range(len(env.names)):
        adr = env.obj_qpos[k]
        d.qpos[adr:adr + 7] = (*objs.parked_position(k), 1, 0, 0, 0)
    k = env.names.index(name)
    adr = env.obj_qpos[k]
    d.qpos[adr:adr + 7] = (objs.SLOT_LINE_X, -0.55, robot.TABLE_Z + 0.001, 1, 0, 0, 0)
    mujoco.mj_forward(env.model, d)
    centre = env.object_centres()[k]
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = centre
    extent = float(np.ptp(env.local_corners[k], axis=0).max())
    cam.distance, cam.azimuth, cam.elevation = 0.1 + 1.8 * extent, -120.0, -35.0  # object fills the view
    image = env._rgb.render_planes(d, cam)
    if env.cfg.goal_image_framing == "object":
        d.qpos[adr:adr + 7] = (*objs.parked_position(k), 1, 0, 0, 0)
        mujoco.mj_forward(env.model, d)
        image = _crop_to_difference(image, env._rgb.render_planes(d, cam))
    d.qpos[:], d.qvel[:] = saved
    mujoco.mj_forward(env.model, d)
    return image


def _crop_to_difference(image: np.ndarray, background: np.ndarray) -> np.ndarray:
    """``image`` (3, H, W) cropped to the pixels where it differs from ``background`` and resized
    back to (3, H, W): the object's own box, found without a segmentation pass."""
    rows, cols = np.nonzero((image != background).any(axis=0))
    if rows.size == 0:
        return image
    box = image[:, rows.min():rows.max() + 1, cols.min():cols.max() + 1].transpose(1, 2, 0)
    size = (image.shape[2], image.shape[1])
    return np.ascontiguousarray(cv2.resize(box, size, interpolation=cv2.INTER_LINEAR).transpose(2, 0, 1))

"""ReachGraspEnv: a UR10e with a 2F-85-like gripper reaches for and grasps a named object.

The contract (observation keys and shapes, info keys, ``set_goal_mask``,
``render_detector_frame``) is docs/ARCHITECTURE.md "Env"; the task and its choices are
described in docs/simulation.md.
"""

from __future__ import annotations

import dataclasses
import os

import cv2
import gymnasium as gym
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402

from actors.sim import objects as objs  # noqa: E402
from actors.sim import robot  # noqa: E402
from actors.sim.camera import project_boxes, project_points  # noqa: E402
from actors.sim.scene import build_model, object_local_box, render_goal_image  # noqa: E402
from protocol.config import ALL_OBJECTS, EnvConfig, resolve_objects  # noqa: E402
from protocol.config_loading import ConfigError  # noqa: E402
from protocol.masks import boxes_to_mask, scale_boxes  # noqa: E402
from protocol.spaces import action_dim, observation_specs  # noqa: E402

WORK_BOX = (np.array([-0.3, -0.9, robot.TABLE_Z + 0.02]), np.array([1.35, 0.9, robot.TABLE_Z + 1.5]))
EE_BOX = (np.array([0.35, -0.6, robot.TABLE_Z + 0.01]), np.array([1.2, 0.6, robot.TABLE_Z + 0.8]))
DOWN = np.diag([1.0, -1.0, -1.0])  # tool frame for ee_delta: fingers close along world x, tool z down
# eps[i, j, k] * a[j] * b[k] = cross(a, b)[i]: the cross products of rows as one einsum
# (np.cross costs about 30 us a call on 3x3, a tenth of a physics-only step).
LEVI_CIVITA = np.zeros((3, 3, 3))
LEVI_CIVITA[0, 1, 2] = LEVI_CIVITA[1, 2, 0] = LEVI_CIVITA[2, 0, 1] = 1.0
LEVI_CIVITA[0, 2, 1] = LEVI_CIVITA[2, 1, 0] = LEVI_CIVITA[1, 0, 2] = -1.0
JOINT_LIMITS = np.array(robot.JOINT_LIMITS)
DAMPING_6 = 1e-4 * np.eye(6)  # damped least squares for the 6x6 IK solve
HOME_PINCH = np.array([objs.SLOT_LINE_X, robot.CAMERA_OFFSET, robot.TABLE_Z + 0.62])


def make_config(config: EnvConfig | None, overrides: dict) -> EnvConfig:
    """The env's config: ``config`` (or the defaults) with ``overrides`` applied; EnvConfig checks
    the values itself (on ``dataclasses.replace`` too), here only the names are."""
    names = {f.name for f in dataclasses.fields(EnvConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ConfigError(f"unknown env setting(s) {unknown}; valid: {', '.join(sorted(names))}")
    return dataclasses.replace(config or EnvConfig(), **overrides)


class ReachGraspEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 1.0 / 0.024}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None, **overrides):
        self.cfg = cfg = make_config(config, overrides)
        if render_mode not in (None, "rgb_array"):
            raise ConfigError(f"render_mode = {render_mode!r}; valid: None, 'rgb_array'")
        self.render_mode = render_mode
        self.metadata = dict(self.metadata, render_fps=1.0 / cfg.control_period_s)
        self.names = resolve_objects(cfg.objects)
        self.model = build_model(self.names, cfg)
        self.data = mujoco.MjData(self.model)
        self._index_model()

        size = cfg.image_size
        self.observation_space = gym.spaces.Dict({
            key: gym.spaces.Box(spec.low, spec.high, spec.shape, np.dtype(spec.dtype))
            for key, spec in observation_specs(cfg).items()
        })
        self.action_space = gym.spaces.Box(-1.0, 1.0, (action_dim(cfg),), np.float32)

        self._rgb = mujoco.Renderer(self.model, size, size)
        self._rgb_hwc = np.zeros((size, size, 3), np.uint8)
        self._detector: mujoco.Renderer | None = None
        self._scene: mujoco.Renderer | None = None
        self._goal_images: dict[str, np.ndarray] = {}
        self._external_mask: np.ndarray | None = None
        self._mask_age = -1
        self.goal = self.names[0]
        self.on_table: tuple[str, ...] = ()
        self.on_table_idx = np.zeros(0, np.int64)
        self.episode_seed = 0
        self.steps = 0
        self.gripper_cmd = 0.0

    # --- model bookkeeping ------------------------------------------------------------------
    def _index_model(self) -> None:
        m = self.model
        self.arm_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in robot.ARM_JOINTS])
        self.arm_dof = np.array([m.jnt_dofadr[m.joint(j).id] for j in robot.ARM_JOINTS])
        self.finger_qpos = np.array([m.jnt_qposadr[m.joint(f"{s}_finger").id] for s in ("left", "right")])
        self.finger_dof = np.array([m.jnt_dofadr[m.joint(f"{s}_finger").id] for s in ("left", "right")])
        self.obj_body = np.array([m.body(n).id for n in self.names])
        self.obj_qpos = np.array([m.jnt_qposadr[m.joint(n).id] for n in self.names])
        self.obj_of_geom = np.full(m.ngeom, -1, np.int64)
        for k, b in enumerate(self.obj_body):
            self.obj_of_geom[m.geom_bodyid == b] = k
        self.pads = np.array([m.geom("left_pad").id, m.geom("right_pad").id])
        self.pinch = m.site("pinch").id
        self.cam = m.camera("wrist").id
        self.box_bodies = np.array([m.body(n).id for n in ("link4", "link5", "link6", "gripper")])
        self.local_corners = np.stack([object_local_box(m, b) for b in self.obj_body])
        ray_points = [m.geom_pos[m.geom_bodyid == b] for b in self.obj_body]
        self.ray_local = np.concatenate(ray_points)
        self.ray_owner = np.concatenate([np.full(len(p), k) for k, p in enumerate(ray_points)])
        self._ray_geom, self._ray_dist = np.zeros(len(self.ray_owner), np.int32), np.zeros(len(self.ray_owner))
        self.centre_local = self.local_corners.mean(axis=1)
        self.grasp_local = np.array([objs.OBJECTS[n].grasp for n in self.names])
        self.servo_gain = robot.SERVO_KP / robot.SERVO_KV  # steady joint speed per rad of servo error
        self._jacobian = np.zeros((6, m.nv))  # filled by mj_jacSite every ee_delta step

    # --- gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.episode_seed = int(seed) if seed is not None else int(self.np_random.integers(0, 2**31 - 1))
        rng = np.random.default_rng(self.episode_seed)
        n = self.cfg.n_objects
        chosen = rng.choice(len(self.names), size=n, replace=False)
        self.on_table = tuple(self.names[k] for k in chosen)
        self.goal = self.on_table[int(rng.integers(n))]
        wanted = (options or {}).get("goal")
        if wanted is not None:
            # Evaluation per object: this goal, the rest drawn as usual.
            if wanted not in self.names:
                raise ConfigError(f"options['goal'] = {wanted!r} is not in this env's objects {self.names}")
            if wanted not in self.on_table:
                self.on_table = (wanted,) + self.on_table[1:]
            self.goal = wanted
        self.on_table_idx = np.array([self.names.index(o) for o in self.on_table])
        slots = objs.slot_positions()[rng.permutation(objs.N_SLOTS)[:n]]
        offset = rng.uniform(-self.cfg.layout_offset_m, self.cfg.layout_offset_m, size=2)

        d = self.data
        mujoco.mj_resetData(self.model, d)
        d.qpos[self.arm_qpos] = robot.HOME_Q
        d.ctrl[:6] = robot.HOME_Q
        parked = 0
        for k, name in enumerate(self.names):
            adr = self.obj_qpos[k]
            if name in self.on_table:
                xy = slots[self.on_table.index(name)] + offset
                d.qpos[adr:adr + 3] = (xy[0], xy[1], robot.TABLE_Z + 0.001)
            else:
                d.qpos[adr:adr + 3] = objs.parked_position(parked)
                parked += 1
            d.qpos[adr + 3:adr + 7] = (1.0, 0.0, 0.0, 0.0)
        mujoco.mj_forward(self.model, d)
        self.gripper_cmd = 0.0
        self.steps = 0
        self._external_mask, self._mask_age = None, -1
        obs, info = self._observe()
        return obs, info

    def step(self, action):
        # np.minimum/maximum rather than np.clip: its dispatch costs more than the work here.
        action = np.minimum(np.maximum(np.asarray(action, dtype=np.float64).reshape(-1), -1.0), 1.0)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action has shape {action.shape}; this env ({self.cfg.control}) takes {self.action_space.shape}")
        m, d, dt = self.model, self.data, self.cfg.control_period_s
        q = d.qpos[self.arm_qpos]
        if self.cfg.control == "joint_velocity":
            # The original code: position target = q + v dt with v = a * vmax.
            target = q + action[:6] * robot.VMAX * dt
        else:
            velocity = self._ik_velocity(action[:3] * self.cfg.ee_step_m / dt)
            target = q + velocity / self.servo_gain  # servo error that holds this joint speed
        d.ctrl[:6] = np.minimum(np.maximum(target, -JOINT_LIMITS), JOINT_LIMITS)
        self.gripper_cmd = min(max(self.gripper_cmd + float(action[-1]) * robot.GRIPPER_SPEED * dt, 0.0),
                               robot.GRIPPER_DRIVER_MAX)
        d.ctrl[6:8] = self.gripper_cmd / robot.GRIPPER_DRIVER_MAX * robot.FINGER_STROKE

        saved = (d.qpos.copy(), d.qvel.copy(), d.act.copy(), d.time)
        mujoco.mj_step(m, d, nstep=self.cfg.substeps)
        xpos = d.xpos[self.box_bodies]
        if np.any(xpos < WORK_BOX[0]) or np.any(xpos > WORK_BOX[1]):
            # The original code undoes a step that takes the arm out of its work box.
            d.qpos[:], d.qvel[:], d.act[:] = saved[0], saved[1], saved[2]
            d.time = saved[3]
            mujoco.mj_forward(m, d)
        self.steps += 1
        if self._mask_age >= 0:
            self._mask_age += 1
        obs, info = self._observe()
        reward = -info["distance"] + self.cfg.touch_reward * info["touched"] + 10.0 * info["success"]
        terminated = bool(info["success"])
        truncated = self.steps >= self.cfg.max_steps and not terminated
        return obs, float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.render_scene()

    def close(self) -> None:
        for r in (self._rgb, self._detector, self._scene):
            if r is not None:
                r.close()
        self._detector = self._scene = None

    # --- goal masks from outside ------------------------------------------------------------
    def set_goal_mask(self, mask: np.ndarray | None, age_steps: int = 0) -> None:
        """Give the env the goal mask for the next observations (``mask_source="external"``).

        ``mask`` is 1xHxW or HxW (H = W = image_size), nonzero inside; None means no
        detection (an empty mask). ``age_steps`` is how many steps old the frame it was
        computed from already is; ``info["mask_age"]`` counts on from there each step.
        """
        size = self.cfg.image_size
        if mask is None:
            self._external_mask = np.zeros((1, size, size), np.uint8)
        else:
            mask = np.asarray(mask)
            if mask.shape not in ((size, size), (1, size, size)):
                raise ValueError(f"goal mask has shape {mask.shape}; expected (1, {size}, {size}) or ({size}, {size})")
            self._external_mask = np.where(mask.reshape(1, size, size) > 0, 255, 0).astype(np.uint8)
        self._mask_age = int(age_steps)

    def observation(self) -> dict:
        """The current observation, rendered anew (e.g. after ``set_goal_mask``)."""
        return self._observe()[0]

    # --- rendering --------------------------------------------------------------------------
    def render_detector_frame(self) -> np.ndarray:
        """The wrist camera at ``detector_size`` (D, D, 3) RGB uint8, for a detector."""
        if self._detector is None:
            self._detector = mujoco.Renderer(self.model, self.cfg.detector_size, self.cfg.detector_size)
        self._detector.update_scene(self.data, camera=self.cam)
        return self._detector.render()

    def render_scene(self, width: int = 640, height: int = 480) -> np.ndarray:
        """An overview of the table from the fixed scene camera (for humans)."""
        if self._scene is None or (self._scene.width, self._scene.height) != (width, height):
            if self._scene is not None:
                self._scene.close()
            self._scene = mujoco.Renderer(self.model, height, width)
        self._scene.update_scene(self.data, camera="scene")
        return self._scene.render()

    def goal_image(self, name: str) -> np.ndarray:
        """The canonical (3, H, W) picture of object ``name``, rendered once."""
        if name not in self._goal_images:
            self._goal_images[name] = render_goal_image(self, name)
        return self._goal_images[name]

    # --- what the policy and the info see ------------------------------------------------------
    def pinch_position(self) -> np.ndarray:
        return self.data.site_xpos[self.pinch].copy()

    def object_centres(self) -> np.ndarray:
        d = self.data
        return np.einsum("kij,kj->ki", d.xmat[self.obj_body].reshape(-1, 3, 3), self.centre_local) + d.xpos[self.obj_body]

    def object_centre(self, k: int) -> np.ndarray:
        """The centre of object ``k``'s bounding box, in world coordinates."""
        b = self.obj_body[k]
        return self.data.xmat[b].reshape(3, 3) @ self.centre_local[k] + self.data.xpos[b]

    def grasp_point(self, name: str) -> np.ndarray:
        k = self.names.index(name)
        b = self.obj_body[k]
        return self.data.xmat[b].reshape(3, 3) @ self.grasp_local[k] + self.data.xpos[b]

    def pad_contacts(self) -> np.ndarray:
        """(2,) bool: left / right pad touching the goal object."""
        d = self.data
        g = d.contact.geom[: d.ncon]
        if len(g) == 0:
            return np.zeros(2, bool)
        goal = self.names.index(self.goal)
        on_goal = self.obj_of_geom[g] == goal
        pads = self.pads[:, None]
        # (2 pads, n contacts): the pad is one side of the contact and the goal the other.
        touching = ((g[:, 0] == pads) & on_goal[:, 1]) | ((g[:, 1] == pads) & on_goal[:, 0])
        return touching.any(axis=1)

    def visible_boxes(self, size: int) -> np.ndarray:
        """(n_names, 4) boxes at ``size`` pixels; NaN rows for objects out of view, occluded or parked."""
        d = self.data
        ks = self.on_table_idx
        rot = d.xmat[self.obj_body[ks]].reshape(-1, 3, 3)
        corners = np.einsum("kij,kcj->kci", rot, self.local_corners[ks]) + d.xpos[self.obj_body[ks]][:, None, :]
        cam_pos, cam_mat = d.cam_xpos[self.cam], d.cam_xmat[self.cam].reshape(3, 3)
        boxes = np.full((len(self.names), 4), np.nan)
        boxes[ks] = project_boxes(corners, cam_pos, cam_mat, robot.CAMERA_FOVY, size)
        in_view = ks[np.isfinite(boxes[ks, 0])]
        if len(in_view):
            boxes[in_view[~self._unoccluded(in_view, cam_pos)]] = np.nan
        return boxes

    def _unoccluded(self, ks: np.ndarray, cam_pos: np.ndarray) -> np.ndarray:
        """For each object in ``ks``: does a ray from the camera to a point inside it meet it first?

        Much cheaper than a segmentation render; the points are its geoms' centres.
        """
        d = self.data
        wanted = np.zeros(len(self.names), bool)
        wanted[ks] = True
        pick = wanted[self.ray_owner]
        owner, local = self.ray_owner[pick], self.ray_local[pick]
        bodies = self.obj_body[owner]
        points = np.einsum("pij,pj->pi", d.xmat[bodies].reshape(-1, 3, 3), local) + d.xpos[bodies]
        n = len(owner)
        hit, dist = self._ray_geom[:n], self._ray_dist[:n]
        mujoco.mj_multiRay(self.model, d, cam_pos, (points - cam_pos).ravel(), None, True, -1,
                           hit, dist, None, n, 10.0)
        own = (hit >= 0) & (self.obj_of_geom[np.maximum(hit, 0)] == owner)
        return np.bincount(owner[own], minlength=len(self.names))[ks] > 0

    def _goal_mask(self, goal_box: np.ndarray | None) -> np.ndarray:
        size = self.cfg.image_size
        if self.cfg.mask_source == "external":
            return self._external_mask if self._external_mask is not None else np.zeros((1, size, size), np.uint8)
        if goal_box is None:
            return np.zeros((1, size, size), np.uint8)
        if self.cfg.mask_style == "bbox":
            return boxes_to_mask(scale_boxes(goal_box, (self.cfg.detector_size,) * 2, (size, size)), (size, size))
        # The original code: a square on the projected centre, half-side 4/d pixels (at 224).
        centre = self.object_centres()[self.names.index(self.goal)]
        uv, _ = project_points(centre[None], self.data.cam_xpos[self.cam],
                               self.data.cam_xmat[self.cam].reshape(3, 3), robot.CAMERA_FOVY, size)
        half = 4.0 / max(float(np.linalg.norm(centre - self.pinch_position())), 1e-3) * size / 224
        u, v = uv[0]
        return boxes_to_mask(np.array([u - half, v - half, u + half, v + half]), (size, size))

    def _observe(self) -> tuple[dict, dict]:
        cfg, d = self.cfg, self.data
        if cfg.camera:
            self._rgb.update_scene(d, camera=self.cam)
            self._rgb.render(out=self._rgb_hwc)
        obs: dict = {"rgb": self._channels_first(self._rgb_hwc) if cfg.camera
                     else np.zeros((3, cfg.image_size, cfg.image_size), np.uint8)}
        to_driver = 0.5 * robot.GRIPPER_DRIVER_MAX / robot.FINGER_STROKE  # mean of the two fingers
        fingers = (d.qpos[self.finger_qpos[0]] + d.qpos[self.finger_qpos[1]]) * to_driver
        finger_v = (d.qvel[self.finger_dof[0]] + d.qvel[self.finger_dof[1]]) * to_driver
        parts = [d.qpos[self.arm_qpos], [fingers], d.qvel[self.arm_dof], [finger_v]]
        if cfg.proprio_time:
            parts.insert(0, [self.steps / cfg.max_steps])
        obs["proprio"] = np.concatenate(parts).astype(np.float32)

        boxes = self.visible_boxes(cfg.detector_size)
        goal_k = self.names.index(self.goal)
        goal_box = boxes[goal_k].astype(np.float32) if np.isfinite(boxes[goal_k, 0]) else None
        if cfg.goal_mode == "onehot":
            obs["goal_onehot"] = np.zeros(len(ALL_OBJECTS), np.float32)
            obs["goal_onehot"][ALL_OBJECTS.index(self.goal)] = 1.0
        elif cfg.goal_mode == "image":
            obs["goal_image"] = self.goal_image(self.goal).copy()
        else:
            obs["goal_mask"] = self._goal_mask(goal_box)

        contacts = self.pad_contacts()
        visible = [k for k in range(len(self.names)) if np.isfinite(boxes[k, 0])]
        info = {
            "success": bool(contacts.all()),
            "touched": bool(contacts.any()),
            "goal": self.goal,
            "prompt": cfg.prompt_for(self.goal),
            "objects": list(self.on_table),
            "n_objects": len(self.on_table),
            "distance": float(np.linalg.norm(self.object_centre(goal_k) - d.site_xpos[self.pinch])),
            "seed": self.episode_seed,
            "goal_box": goal_box,
            "gt_boxes": boxes[visible].astype(np.float32).reshape(-1, 4),
            "gt_labels": [cfg.prompt_for(self.names[k]) for k in visible],
            "gt_names": [self.names[k] for k in visible],
            "mask_age": self._mask_age if cfg.mask_source == "external" else 0,
            "step": self.steps,
            # What the arm's forward kinematics gives a real robot: the wrist camera's position and
            # rotation (row-major, camera axes as columns; it looks down its -z), for mask_tracking='pose'.
            "camera_pose": np.concatenate([d.cam_xpos[self.cam], d.cam_xmat[self.cam]]),
        }
        if cfg.detector_frame:
            info["detector_frame"] = self.render_detector_frame()
        return obs, info

    @staticmethod
    def _channels_first(hwc: np.ndarray) -> np.ndarray:
        """A new (3, H, W) copy of an (H, W, 3) frame: OpenCV's split into the new array's
        planes costs a tenth of numpy's strided transpose copy (5 against 44 us at 224)."""
        chw = np.empty((3, *hwc.shape[:2]), np.uint8)
        cv2.split(hwc, [chw[0], chw[1], chw[2]])
        return chw

    # --- end-effector control -------------------------------------------------------------------
    def _ik_velocity(self, pinch_velocity: np.ndarray) -> np.ndarray:
        """Joint speeds that move the pinch point at ``pinch_velocity`` and keep the tool pointing down."""
        m, d, dt = self.model, self.data, self.cfg.control_period_s
        p = d.site_xpos[self.pinch]
        wanted = np.minimum(np.maximum(p + pinch_velocity * dt, EE_BOX[0]), EE_BOX[1])
        rot = d.site_xmat[self.pinch].reshape(3, 3)
        # Half the sum of cross(tool axis, wanted axis) over the three axes: the rotation error.
        rot_err = 0.5 * np.einsum("ijk,nj,nk->i", LEVI_CIVITA, rot.T, DOWN.T)
        err = np.concatenate([(wanted - p) / dt, 2.0 * rot_err / max(dt, 1e-6) * 0.2])
        full = self._jacobian
        mujoco.mj_jacSite(m, d, full[:3], full[3:], self.pinch)
        jac = full[:, self.arm_dof]
        qdot = jac.T @ np.linalg.solve(jac @ jac.T + DAMPING_6, err)
        return qdot / max(1.0, float(np.max(np.abs(qdot) / robot.VMAX)))  # within vmax, same direction

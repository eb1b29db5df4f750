"""ReachGraspEnv: a UR10e with a 2F-85-like gripper reaches for and grasps a named object.

The contract (observation keys and shapes, info keys, ``set_goal_mask``,
``render_detector_frame``) is docs/ARCHITECTURE.md "Env"; the task and its choices are
described in docs/simulation.md.
"""

from __future__ import annotations

import dataclasses
import math
import os

import gymnasium as gym
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402

from actors.sim import objects as objs  # noqa: E402
from actors.sim import robot  # noqa: E402
from actors.sim.camera import project_points  # noqa: E402
from actors.sim.frames import OffscreenCamera  # noqa: E402
from actors.sim.gt_boxes import VisibleBoxes  # noqa: E402
from actors.sim.late_masks import LateGoalBox, jittered  # noqa: E402
from actors.sim.scene import build_model, object_local_box, object_outline, render_goal_image  # noqa: E402
from protocol.config import ALL_OBJECTS, EnvConfig, resolve_objects  # noqa: E402
from protocol.config_loading import ConfigError  # noqa: E402
from protocol.masks import boxes_to_mask, scale_boxes  # noqa: E402
from protocol.spaces import action_dim, observation_specs  # noqa: E402

WORK_BOX = (np.array([-0.3, -0.9, robot.TABLE_Z + 0.02]), np.array([1.35, 0.9, robot.TABLE_Z + 1.5]))
WORK_BOX_FLOATS = tuple(corner.tolist() for corner in WORK_BOX)
DOWN = np.diag([1.0, -1.0, -1.0])  # tool frame for ee_delta: fingers close along world x, tool z down
FINGERS_TO_DRIVER = 0.5 * robot.GRIPPER_DRIVER_MAX / robot.FINGER_STROKE  # the mean finger travel, as the driver's
EE_BOX = (np.array([0.35, -0.6, robot.TABLE_Z + 0.01]), np.array([1.2, 0.6, robot.TABLE_Z + 0.8]))
JOINT_LIMITS = np.array(robot.JOINT_LIMITS)
VMAX = np.array(robot.VMAX)
INVERSE_VMAX = 1.0 / VMAX
PHYSICS_STATE = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)  # time, qpos, qvel, act (and plugins': none here)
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
        self.prompts = [cfg.prompt_for(name) for name in self.names]
        self.model = build_model(self.names, cfg)
        self.data = mujoco.MjData(self.model)
        self._index_model()

        size = cfg.image_size
        self.observation_space = gym.spaces.Dict({
            key: gym.spaces.Box(spec.low, spec.high, spec.shape, np.dtype(spec.dtype))
            for key, spec in observation_specs(cfg).items()
        })
        self.action_space = gym.spaces.Box(-1.0, 1.0, (action_dim(cfg),), np.float32)

        self._rgb = OffscreenCamera(self.model, size, size, cull_out_of_view=cfg.cull_out_of_view)
        self._detector: OffscreenCamera | None = None
        self._scene: OffscreenCamera | None = None
        self._goal_images: dict[str, np.ndarray] = {}
        self._external_mask: np.ndarray | None = None
        self._mask_age = -1
        late = cfg.gt_mask_delay_steps and cfg.goal_mode == "mask" and cfg.mask_source == "gt"
        self._late = (LateGoalBox(cfg.gt_mask_delay_steps, size, carried=cfg.gt_mask_late_tracking == "pose")
                      if late else None)
        self._jitter_rng: np.random.Generator | None = None  # drawn from each episode's seed
        self.goal = self.names[0]
        self.on_table: tuple[str, ...] = ()
        self.on_table_idx = np.zeros(0, np.int64)
        self.episode_seed = 0
        self.steps = 0
        self.gripper_cmd = 0.0
        self._frames_pending = False
        self._episode_lookups()

    # --- model bookkeeping ------------------------------------------------------------------
    def _index_model(self) -> None:
        m = self.model
        self.arm_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in robot.ARM_JOINTS])
        self.arm_dof = np.array([m.jnt_dofadr[m.joint(j).id] for j in robot.ARM_JOINTS])
        self.finger_qpos = np.array([m.jnt_qposadr[m.joint(f"{s}_finger").id] for s in ("left", "right")])
        self.finger_dof = np.array([m.jnt_dofadr[m.joint(f"{s}_finger").id] for s in ("left", "right")])
        self.obj_body = np.array([m.body(n).id for n in self.names])
        self.obj_qpos = np.array([m.jnt_qposadr[m.joint(n).id] for n in self.names])
        self.pads = np.array([m.geom("left_pad").id, m.geom("right_pad").id])
        self.pinch = m.site("pinch").id
        self.cam = m.camera("wrist").id
        self.box_bodies = np.array([m.body(n).id for n in ("link4", "link5", "link6", "gripper")])
        # Views where the ids run consecutively (they do in this model): indexing with an array
        # copies, and an env step reads these a dozen times.
        self._arm_q, self._arm_v, self._box_rows = (contiguous(ids) for ids in (self.arm_qpos, self.arm_dof,
                                                                                 self.box_bodies))
        self.local_corners = np.stack([object_local_box(m, b) for b in self.obj_body])
        box_points = (list(self.local_corners) if self.cfg.gt_box_fit == "corners"
                      else [object_outline(m, b) for b in self.obj_body])
        self.gt = VisibleBoxes(m, self.obj_body, box_points, self.cam)
        self.centre_local = self.local_corners.mean(axis=1)
        self.grasp_local = np.array([objs.OBJECTS[n].grasp for n in self.names])
        self.servo_gain = robot.SERVO_KP / robot.SERVO_KV  # steady joint speed per rad of servo error
        self._jacobian = np.zeros((6, m.nv))  # filled by mj_jacSite every ee_delta step
        self._ik_solution = np.zeros(6)
        self._ik_error = np.zeros(6)
        self._finger_q, self._finger_v = self.finger_qpos.tolist(), self.finger_dof.tolist()
        self._state_before = np.zeros(mujoco.mj_stateSize(m, PHYSICS_STATE))  # a step's, to undo it
        # Boxes come at the detector's size; masks are the policy's (protocol.masks.scale_boxes's factors).
        self._detector_to_image = scale_boxes(np.ones(4), (self.cfg.detector_size,) * 2, (self.cfg.image_size,) * 2)[0]

    def _episode_lookups(self) -> None:
        """What every step of an episode reads about its objects and goal, worked out once."""
        self._goal_k = self.names.index(self.goal)
        self._goal_geoms = frozenset(self.gt.object_geoms[self._goal_k].tolist())
        self.gt.start_episode(self.on_table_idx)

    # --- gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._check_no_frames_pending()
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
        self._episode_lookups()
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
        if self.cfg.gt_box_jitter_frac:
            self._jitter_rng = np.random.default_rng([self.episode_seed, 1])
        obs, info = self._observe()
        return obs, info

    def step(self, action):
        result = self.step_deferring_frames(action)
        self.render_frames(result[0], result[4])
        return result

    def step_deferring_frames(self, action):
        """``step`` without rendering: ``obs["rgb"]`` (and ``info["detector_frame"]``) stay None
        until ``render_frames(obs, info)``, which must come before this env steps or resets again.

        An actor with several envs steps them all and then renders them all. The renderer's
        code and buffers push the physics' and the step's Python out of the caches; done in two
        runs, each run finds its own code warm (docs/simulation.md, "Measured here").
        """
        self._check_no_frames_pending()
        # np.minimum/maximum rather than np.clip: its dispatch costs more than the work here.
        action = np.minimum(np.maximum(np.asarray(action, dtype=np.float64).reshape(-1), -1.0), 1.0)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action has shape {action.shape}; this env ({self.cfg.control}) takes {self.action_space.shape}")
        m, d, dt = self.model, self.data, self.cfg.control_period_s
        q = d.qpos[self._arm_q]
        if self.cfg.control == "joint_velocity":
            # The original code: position target = q + v dt with v = a * vmax.
            target = q + action[:6] * VMAX * dt
        else:
            velocity = self._ik_velocity(action[:3] * self.cfg.ee_step_m / dt)
            target = q + velocity / self.servo_gain  # servo error that holds this joint speed
        d.ctrl[:6] = np.minimum(np.maximum(target, -JOINT_LIMITS), JOINT_LIMITS)
        self.gripper_cmd = min(max(self.gripper_cmd + float(action[-1]) * robot.GRIPPER_SPEED * dt, 0.0),
                               robot.GRIPPER_DRIVER_MAX)
        d.ctrl[6:8] = self.gripper_cmd / robot.GRIPPER_DRIVER_MAX * robot.FINGER_STROKE

        mujoco.mj_getState(m, d, self._state_before, PHYSICS_STATE)
        mujoco.mj_step(m, d, nstep=self.cfg.substeps)
        if outside_work_box(d.xpos[self._box_rows].tolist()):
            # The original code undoes a step that takes the arm out of its work box.
            mujoco.mj_setState(m, d, self._state_before, PHYSICS_STATE)
            mujoco.mj_forward(m, d)
        self.steps += 1
        if self._mask_age >= 0:
            self._mask_age += 1
        obs, info = self._observe_state()
        self._frames_pending = True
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
            self._detector = OffscreenCamera(self.model, self.cfg.detector_size, self.cfg.detector_size,
                                             cull_out_of_view=self.cfg.cull_out_of_view)
        return self._detector.render(self.data, self.cam)

    def render_scene(self, width: int = 640, height: int = 480) -> np.ndarray:
        """An overview of the table from the fixed scene camera (for humans)."""
        if self._scene is None or (self._scene.width, self._scene.height) != (width, height):
            if self._scene is not None:
                self._scene.close()
            self._scene = OffscreenCamera(self.model, height, width, cull_out_of_view=self.cfg.cull_out_of_view)
        return self._scene.render(self.data, self.model.camera("scene").id)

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
        return np.array(self._pads_touching())

    def _pads_touching(self) -> list[bool]:
        d = self.data
        touching = [False, False]
        goal, left, right = self._goal_geoms, int(self.pads[0]), int(self.pads[1])
        # A plain loop: a step has a dozen contacts or so, fewer than the numpy calls it replaces.
        for a, b in d.contact.geom[: d.ncon].tolist():
            other = b if a in goal else a if b in goal else -1  # the geom the goal touches
            if other == left:
                touching[0] = True
            elif other == right:
                touching[1] = True
        return touching

    def visible_boxes(self, size: int) -> np.ndarray:
        """(n_names, 4) boxes at ``size`` pixels; NaN rows for objects out of view, occluded or parked."""
        return self.gt.boxes(self.data, size)[0]

    def _goal_mask(self, goal_box: np.ndarray | None, camera_pose: np.ndarray) -> np.ndarray:
        size = self.cfg.image_size
        if self.cfg.mask_source == "external":
            return self._external_mask if self._external_mask is not None else np.zeros((1, size, size), np.uint8)
        if self.cfg.mask_style == "bbox":
            box = None if goal_box is None else goal_box * self._detector_to_image
            if self._late is not None:
                box = self._late.shown(self.steps, box, camera_pose)
            if self._jitter_rng is not None:
                box = jittered(box, self.cfg.gt_box_jitter_frac, self._jitter_rng)
            return np.zeros((1, size, size), np.uint8) if box is None else boxes_to_mask(box, (size, size))
        if goal_box is None:
            return np.zeros((1, size, size), np.uint8)
        # The original code: a square on the projected centre, half-side 4/d pixels (at 224).
        centre = self.object_centres()[self.names.index(self.goal)]
        uv, _ = project_points(centre[None], self.data.cam_xpos[self.cam],
                               self.data.cam_xmat[self.cam].reshape(3, 3), robot.CAMERA_FOVY, size)
        half = 4.0 / max(float(np.linalg.norm(centre - self.pinch_position())), 1e-3) * size / 224
        u, v = uv[0]
        return boxes_to_mask(np.array([u - half, v - half, u + half, v + half]), (size, size))

    def _observe_state(self) -> tuple[dict, dict]:
        """Everything of an observation but its frames."""
        cfg, d = self.cfg, self.data
        qpos, qvel = d.qpos, d.qvel
        (left_q, right_q), (left_v, right_v) = self._finger_q, self._finger_v
        # [time,] joint positions, fingers, joint speeds, fingers' speed (fingers: the mean of the two).
        values = [self.steps / cfg.max_steps] if cfg.proprio_time else []
        values += qpos[self._arm_q].tolist()
        values.append((qpos[left_q] + qpos[right_q]) * FINGERS_TO_DRIVER)
        values += qvel[self._arm_v].tolist()
        values.append((qvel[left_v] + qvel[right_v]) * FINGERS_TO_DRIVER)
        obs: dict = {"rgb": None, "proprio": np.array(values, np.float32)}

        boxes, visible = self.gt.boxes(d, cfg.detector_size)
        camera_pose = np.concatenate([d.cam_xpos[self.cam], d.cam_xmat[self.cam]])
        goal_k = self._goal_k
        goal_box = boxes[goal_k].astype(np.float32) if math.isfinite(boxes[goal_k, 0]) else None
        if cfg.goal_mode == "onehot":
            obs["goal_onehot"] = np.zeros(len(ALL_OBJECTS), np.float32)
            obs["goal_onehot"][ALL_OBJECTS.index(self.goal)] = 1.0
        elif cfg.goal_mode == "image":
            obs["goal_image"] = self.goal_image(self.goal).copy()
        else:
            obs["goal_mask"] = self._goal_mask(goal_box, camera_pose)

        left, right = self._pads_touching()
        goal_centre = self.object_centre(goal_k)
        info = {
            "success": left and right,
            "touched": left or right,
            "goal": self.goal,
            "prompt": self.prompts[goal_k],
            "objects": list(self.on_table),
            "n_objects": len(self.on_table),
            "distance": math.dist(goal_centre.tolist(), d.site_xpos[self.pinch].tolist()),
            "seed": self.episode_seed,
            "goal_box": goal_box,
            "gt_boxes": boxes[visible].astype(np.float32),  # (0, 4) when none is seen
            "gt_labels": [self.prompts[k] for k in visible],
            "gt_names": [self.names[k] for k in visible],
            "mask_age": (self._mask_age if cfg.mask_source == "external"
                         else self._late.age(self.steps) if self._late is not None else 0),
            "step": self.steps,
            # What the arm's forward kinematics gives a real robot: the wrist camera's position and
            # rotation (row-major, camera axes as columns; it looks down its -z), for mask_tracking='pose'.
            "camera_pose": camera_pose,
        }
        if cfg.detector_frame:
            info["detector_frame"] = None
        return obs, info

    def _observe(self) -> tuple[dict, dict]:
        self._check_no_frames_pending()
        obs, info = self._observe_state()
        self._fill_frames(obs, info)
        return obs, info

    def render_frames(self, obs: dict, info: dict) -> None:
        """Fill in the frames of the observation ``step_deferring_frames`` just returned."""
        if not self._frames_pending:
            raise RuntimeError("render_frames: no step is waiting for its frames (each step's frames "
                               "are rendered once, right after step_deferring_frames)")
        self._fill_frames(obs, info)
        self._frames_pending = False

    def _fill_frames(self, obs: dict, info: dict) -> None:
        cfg = self.cfg
        if cfg.camera:
            obs["rgb"] = self._rgb.render_planes(self.data, self.cam)
        else:
            obs["rgb"] = np.zeros((3, cfg.image_size, cfg.image_size), np.uint8)
        if cfg.detector_frame:
            info["detector_frame"] = self.render_detector_frame()

    def _check_no_frames_pending(self) -> None:
        if self._frames_pending:
            raise RuntimeError("the last step_deferring_frames is still waiting for render_frames(obs, info); "
                               "render its frames before the env steps again, or they would show the wrong state")

    # --- end-effector control -------------------------------------------------------------------
    def _ik_velocity(self, pinch_velocity: np.ndarray) -> np.ndarray:
        """Joint speeds that move the pinch point at ``pinch_velocity`` and keep the tool pointing down."""
        m, d, dt = self.model, self.data, self.cfg.control_period_s
        p = d.site_xpos[self.pinch]
        wanted = np.minimum(np.maximum(p + pinch_velocity * dt, EE_BOX[0]), EE_BOX[1])
        # The rotation error, half the sum over the axes n of cross(tool axis n, wanted axis n),
        # is half the skew part of M = rot @ DOWN.T: (M[1,2] - M[2,1], M[2,0] - M[0,2], M[0,1] - M[1,0]).
        # DOWN only flips the signs of rot's last two columns, so M's entries are rot's, in plain floats.
        r = d.site_xmat[self.pinch].tolist()  # row-major 3x3
        gain = 0.2 / max(dt, 1e-6)
        err = self._ik_error
        err[:3] = (wanted - p) / dt
        err[3:] = ((r[7] - r[5]) * gain, (r[6] + r[2]) * gain, (-r[1] - r[3]) * gain)
        full = self._jacobian
        mujoco.mj_jacSite(m, d, full[:3], full[3:], self.pinch)
        jac = full[:, self.arm_dof]  # a contiguous copy: BLAS then sums as it always did
        # Damped least squares through MuJoCo's Cholesky: a fifth of np.linalg.solve's cost at 6x6.
        normal = jac @ jac.T + DAMPING_6
        mujoco.mju_cholFactor(normal, 0.0)
        mujoco.mju_cholSolve(self._ik_solution, normal, err)
        qdot = jac.T @ self._ik_solution
        return qdot / max(1.0, float((np.abs(qdot) * INVERSE_VMAX).max()))  # within vmax, same direction


def outside_work_box(points: list[list[float]]) -> bool:
    """Is any of these points outside ``WORK_BOX``? (Plain floats: four points, fewer operations
    than the numpy calls it replaces.)"""
    (lx, ly, lz), (hx, hy, hz) = WORK_BOX_FLOATS
    return any(x < lx or y < ly or z < lz or x > hx or y > hy or z > hz for x, y, z in points)


def contiguous(ids: np.ndarray) -> slice | np.ndarray:
    """``ids`` as a slice when they run consecutively (a view, no copy), else unchanged."""
    first = int(ids[0])
    return slice(first, first + len(ids)) if np.array_equal(ids, np.arange(first, first + len(ids))) else ids

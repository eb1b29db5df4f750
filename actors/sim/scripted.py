"""A privileged scripted expert: reads the true poses and grasps the goal object.

It proves the task is solvable and that success detection is right. Three phases:
hover above the goal's grasp point with the fingers pre-shaped, descend, close. It
acts through the env's own action space (either control mode), so what it does a
policy could do too.
"""

from __future__ import annotations

import numpy as np

from actors.sim import robot
from actors.sim.objects import OBJECTS

HOVER_M = 0.08  # height above the grasp point to line up at
GAIN = 8.0  # 1/s: pinch speed per metre of error
MAX_SPEED = 1.0  # m/s


class ScriptedGrasper:
    def __init__(self) -> None:
        self.phase = "hover"
        self.phase_steps = 0

    def reset(self, env) -> None:
        env = getattr(env, "unwrapped", env)
        self.phase = "hover"
        self.phase_steps = 0

    def act(self, env) -> np.ndarray:
        env = getattr(env, "unwrapped", env)
        grasp = env.grasp_point(env.goal)
        pinch = env.pinch_position()
        above = grasp + np.array([0.0, 0.0, HOVER_M])
        open_width = OBJECTS[env.goal].width
        self.phase_steps += 1
        if self.phase == "hover":
            target, width = above, open_width
            if np.linalg.norm((pinch - above)[:2]) < 0.006 and abs(pinch[2] - above[2]) < 0.03:
                self._next("descend")
        elif self.phase == "descend":
            target, width = grasp, open_width
            if np.linalg.norm(pinch - grasp) < 0.006 or self.phase_steps > 80:
                self._next("close")
        else:
            target, width = grasp, 0.0
        velocity = GAIN * (target - pinch)
        if self.phase == "descend" and np.linalg.norm((target - pinch)[:2]) > 0.004:
            velocity[2] = 0.0  # line up before going down, so the fingers clear the object
        speed = np.linalg.norm(velocity)
        if speed > MAX_SPEED:
            velocity *= MAX_SPEED / speed
        return self._action(env, velocity, width)

    def _next(self, phase: str) -> None:
        self.phase, self.phase_steps = phase, 0

    def _action(self, env, velocity: np.ndarray, width: float) -> np.ndarray:
        dt = env.cfg.control_period_s
        # Gripper: drive the command towards the opening that leaves ``width`` between the pads.
        closing = max(0.0, robot.FINGER_STROKE - width / 2) / robot.FINGER_STROKE * robot.GRIPPER_DRIVER_MAX
        if width == 0.0:
            closing = robot.GRIPPER_DRIVER_MAX
        grip = np.clip((closing - env.gripper_cmd) / (robot.GRIPPER_SPEED * dt), -1.0, 1.0)
        if env.cfg.control == "ee_delta":
            move = velocity * dt / env.cfg.ee_step_m
            move /= max(1.0, float(np.abs(move).max()))
            return np.append(move, grip).astype(np.float32)
        qdot = env._ik_velocity(velocity)
        # joint_velocity: the servo turns a * vmax * dt of target lead into a * vmax * dt * kp/kv rad/s.
        per_action = robot.VMAX * dt * env.servo_gain
        arm = qdot / per_action
        arm /= max(1.0, float(np.abs(arm).max()))  # scale as a whole: keeps the direction
        return np.append(arm, grip).astype(np.float32)

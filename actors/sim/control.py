"""The env's actions as actuator commands: servo targets for the arm's six joints.

``joint_velocity`` actions are joint speeds as fractions of each joint's vmax. ``ee_delta``
actions are pinch-point velocities: every env step turns one into joint speeds by damped least
squares on the pinch site's 6 x 6 Jacobian (MuJoCo's ``mj_jacSite``), the wanted motion being
the velocity (its target clipped to the reachable box) and a rotation that turns the tool back
to pointing down. Either way the servo target is the joint position plus the lead that holds
the speed, within the joint's limits.

Compiled (numba, cached on disk): in numpy this was some twenty calls on 6-vectors and a 6 x 6
solve every step, each call's dispatch costing more than its arithmetic.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def ee_joint_speeds(jacobian: np.ndarray, dofs: np.ndarray, pinch: np.ndarray, pinch_rot: np.ndarray,
                    pinch_velocity: np.ndarray, dt: float, box_low: np.ndarray, box_high: np.ndarray,
                    inverse_vmax: np.ndarray, damping: float, out: np.ndarray) -> None:
    """Joint speeds of the arm's ``dofs`` into ``out`` (6,), within each joint's vmax, same direction.

    ``jacobian`` is (6, nv): translation rows then rotation rows at the pinch site, whose position
    is ``pinch`` and row-major rotation ``pinch_rot``. The tool points down when its frame is
    diag(1, -1, -1): fingers closing along world x, tool z down.
    """
    wanted = np.empty(6)
    for i in range(3):
        target = min(max(pinch[i] + pinch_velocity[i] * dt, box_low[i]), box_high[i])
        wanted[i] = (target - pinch[i]) / dt
    # The rotation error, half the sum over the axes n of cross(tool axis n, wanted axis n), is
    # half the skew part of M = rot @ diag(1, -1, -1): (M[1,2] - M[2,1], M[2,0] - M[0,2], M[0,1] - M[1,0]).
    gain = 0.2 / max(dt, 1e-6)
    r = pinch_rot
    wanted[3], wanted[4], wanted[5] = (r[7] - r[5]) * gain, (r[6] + r[2]) * gain, (-r[1] - r[3]) * gain

    # Solve (J J^T + damping I) y = wanted by Cholesky (lower triangle of a), then qdot = J^T y.
    a = np.empty((6, 6))
    for i in range(6):
        for j in range(i + 1):
            s = 0.0
            for k in range(6):
                s += jacobian[i, dofs[k]] * jacobian[j, dofs[k]]
            a[i, j] = s + (damping if i == j else 0.0)
    for j in range(6):
        s = a[j, j]
        for k in range(j):
            s -= a[j, k] * a[j, k]
        a[j, j] = math.sqrt(s)
        for i in range(j + 1, 6):
            s = a[i, j]
            for k in range(j):
                s -= a[i, k] * a[j, k]
            a[i, j] = s / a[j, j]
    y = np.empty(6)
    for i in range(6):  # L z = wanted
        s = wanted[i]
        for k in range(i):
            s -= a[i, k] * y[k]
        y[i] = s / a[i, i]
    for i in range(5, -1, -1):  # L^T y = z
        s = y[i]
        for k in range(i + 1, 6):
            s -= a[k, i] * y[k]
        y[i] = s / a[i, i]
    over = 1.0  # the most any joint exceeds its vmax by
    for k in range(6):
        s = 0.0
        for i in range(6):
            s += jacobian[i, dofs[k]] * y[i]
        out[k] = s
        over = max(over, abs(s) * inverse_vmax[k])
    for k in range(6):
        out[k] /= over


@njit(cache=True)
def ee_delta_targets(action: np.ndarray, ee_step: float, jacobian: np.ndarray, dofs: np.ndarray,
                     pinch: np.ndarray, pinch_rot: np.ndarray, dt: float, box_low: np.ndarray,
                     box_high: np.ndarray, inverse_vmax: np.ndarray, damping: float, qpos: np.ndarray,
                     arm_qpos: np.ndarray, servo_gain: float, limits: np.ndarray, ctrl: np.ndarray) -> None:
    """The arm's servo targets into ``ctrl[:6]`` for an ``ee_delta`` action (clipped to [-1, 1]):
    the pinch point moves ``action[:3] * ee_step`` this step. ``servo_gain`` is the steady joint
    speed per radian of servo error."""
    velocity = np.empty(3)
    for i in range(3):
        velocity[i] = action[i] * ee_step / dt
    speeds = np.empty(6)
    ee_joint_speeds(jacobian, dofs, pinch, pinch_rot, velocity, dt, box_low, box_high, inverse_vmax, damping, speeds)
    for k in range(6):
        target = qpos[arm_qpos[k]] + speeds[k] / servo_gain  # the servo error that holds this speed
        ctrl[k] = min(max(target, -limits[k]), limits[k])


@njit(cache=True)
def joint_velocity_targets(action: np.ndarray, vmax: np.ndarray, dt: float, qpos: np.ndarray,
                           arm_qpos: np.ndarray, limits: np.ndarray, ctrl: np.ndarray) -> None:
    """The arm's servo targets into ``ctrl[:6]`` for a ``joint_velocity`` action (clipped to
    [-1, 1]). The original code: target = q + v dt with v = a * vmax."""
    for k in range(6):
        target = qpos[arm_qpos[k]] + action[k] * vmax[k] * dt
        ctrl[k] = min(max(target, -limits[k]), limits[k])

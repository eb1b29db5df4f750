"""End-effector control: the joint speeds that move the pinch point as asked and keep the tool down.

``ee_delta`` actions are pinch-point velocities. Every env step turns one into arm joint
speeds by damped least squares on the pinch site's 6 x 6 Jacobian (MuJoCo's ``mj_jacSite``):
the wanted motion is the velocity (its target clipped to the reachable box) and a rotation that
turns the tool back to pointing down. Compiled (numba, cached on disk): in numpy this was a
dozen calls on 6-vectors and a 6 x 6 solve, every step.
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

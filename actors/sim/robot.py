"""The UR10e arm and a 2F-85-like gripper as MJCF, built from primitive geoms.

Each arm body sits exactly on a frame of the public UR10e DH convention, so the body
chain *is* the DH chain: body i+1 hangs off body i at (a_i, 0, d_i) rotated by
alpha_i about x, and joint i+1 turns about the body's z axis. The gripper keeps the
2F-85's stroke (two prismatic fingers, 0 to 42.5 mm each) and pad geometry.
"""

from __future__ import annotations

import math

import numpy as np

# UR10e DH parameters (m, rad): d, a, alpha per joint.
DH_D = (0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655)
DH_A = (0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0)
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
LINK_MASSES = (7.8, 12.9, 3.9, 2.0, 2.0, 0.2)  # shoulder .. wrist 3; the fixed base is 4.0
BASE_MASS = 4.0
TORQUE_LIMITS = (330.0, 330.0, 150.0, 56.0, 56.0, 56.0)
JOINT_LIMITS = (2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi)
VMAX = np.array([2.09, 2.09, 1.57, 1.57, 1.57, 1.57])  # rad/s, the original code's scaling
ARM_JOINTS = tuple(f"joint{i + 1}" for i in range(6))
LINK_RADII = (0.075, 0.065, 0.05, 0.045, 0.045, 0.04)
SERVO_KP, SERVO_KV = 5000.0, 500.0

# Gripper: driver units follow the 2F-85 (0 open .. 0.8 closed); fingers move 42.5 mm each.
GRIPPER_DRIVER_MAX = 0.8
GRIPPER_SPEED = 10.0  # driver units per second at full action
FINGER_STROKE = 0.0425
PAD_HALF = (0.004, 0.011, 0.0095)  # thickness (closing axis), width, length (half sizes)
PAD_FRICTION = 0.7
GRIPPER_BODY_LEN = 0.10  # flange to the finger roots
PINCH_Z = 0.14  # flange to the pads' centres, along the tool axis
CAMERA_OFFSET = 0.06  # wrist camera, off the tool axis
CAMERA_FOVY = 65.0

# The robot stands on the table top; the table top is at z = TABLE_Z.
TABLE_Z = 0.75
BASE_POS = np.array([0.0, 0.0, TABLE_Z])
# Starting pose: pinch point high above the slot line, tool pointing down, so the wrist
# camera sees the whole table (found with the built-in IK, see env.py).
HOME_Q = np.array([2.9976, -1.4084, 1.2482, -1.4105, -1.5708, -1.7148])


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))


def _rx_quat(angle: float) -> str:
    return _fmt([math.cos(angle / 2), math.sin(angle / 2), 0.0, 0.0])


def _rod_inertia(mass: float, vec: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Centre and diagonal inertia of a solid rod from the origin to ``vec`` (axis-aligned)."""
    length = float(np.linalg.norm(vec))
    axis = int(np.argmax(np.abs(vec))) if length > 1e-9 else 2
    length = max(length, 2 * radius)
    perp = mass * (length**2 / 12 + radius**2 / 4)
    diag = np.full(3, perp)
    diag[axis] = mass * radius**2 / 2
    return vec / 2, diag


def arm_xml(gripper: str) -> str:
    """Nested bodies of the six-joint arm with ``gripper`` (MJCF) attached to the flange.

    Link i+1 carries joint i+1 (about its z axis); what hangs off it (the next link, or
    the gripper for link 6) sits at DH offset (a_i, 0, d_i) rotated by alpha_i about x.
    """
    child = f'<body name="flange" pos="0 0 {DH_D[5]}">{gripper}</body>'
    for i in reversed(range(6)):
        offset = np.array([DH_A[i], 0.0, DH_D[i]])
        com, inertia = _rod_inertia(LINK_MASSES[i], offset, LINK_RADII[i])
        r = LINK_RADII[i]
        link = ""
        if np.linalg.norm(offset) > 1e-9:
            link = f'<geom type="capsule" fromto="0 0 0 {_fmt(offset)}" size="{r * 0.8:.4g}" material="ur_link"/>'
        rng = JOINT_LIMITS[i]
        housing_pos = ' pos="0 0 0.1"' if i == 0 else ""  # keep the base joint's housing above the table
        pose = "" if i == 0 else f' pos="{_fmt([DH_A[i - 1], 0.0, DH_D[i - 1]])}" quat="{_rx_quat(DH_ALPHA[i - 1])}"'
        child = (
            f'<body name="link{i + 1}"{pose} gravcomp="1">'
            f'<inertial pos="{_fmt(com)}" mass="{LINK_MASSES[i]}" diaginertia="{_fmt(inertia)}"/>'
            f'<joint name="joint{i + 1}" axis="0 0 1" range="{-rng:.6f} {rng:.6f}" armature="1" damping="1"/>'
            f'<geom type="cylinder" size="{r} {r * 0.9:.4g}"{housing_pos} material="ur_joint"/>{link}'
            f"{child}</body>"
        )
    return (
        f'<body name="ur_base" pos="{_fmt(BASE_POS)}">'
        f'<inertial pos="0 0 0.04" mass="{BASE_MASS}" diaginertia="0.01 0.01 0.01"/>'
        f'<geom type="cylinder" size="0.09 0.045" pos="0 0 0.045" material="ur_joint"/>'
        f"{child}</body>"
    )


def gripper_xml() -> str:
    """Gripper base, camera and two prismatic fingers; tool axis = flange z."""
    pad_x = FINGER_STROKE + PAD_HALF[0]  # pad centre when fully open
    finger_len = PINCH_Z - GRIPPER_BODY_LEN + PAD_HALF[2]
    fingers = ""
    for side, sign in (("left", 1.0), ("right", -1.0)):
        fingers += (
            f'<body name="{side}_finger" pos="{sign * pad_x:.5f} 0 {GRIPPER_BODY_LEN}" gravcomp="1">'
            f'<inertial pos="0 0 0.02" mass="0.05" diaginertia="2e-5 2e-5 1e-5"/>'
            f'<joint name="{side}_finger" type="slide" axis="{-sign} 0 0" range="0 {FINGER_STROKE}" '
            f'armature="0.01" damping="5"/>'
            f'<geom type="box" size="{PAD_HALF[0] + 0.003} 0.011 {finger_len / 2 - PAD_HALF[2]:.4f}" '
            f'pos="{sign * 0.003:.4f} 0 {(finger_len / 2 - PAD_HALF[2]):.4f}" material="finger"/>'
            f'<geom name="{side}_pad" type="box" size="{_fmt(PAD_HALF)}" '
            f'pos="0 0 {PINCH_Z - GRIPPER_BODY_LEN}" friction="{PAD_FRICTION} 0.02 0.001" material="pad"/>'
            f"</body>"
        )
    # Camera: looks along +tool z (its own -z), image up = tool +x, offset along tool +y.
    return (
        '<body name="gripper" gravcomp="1">'
        '<inertial pos="0 0 0.05" mass="0.7" diaginertia="0.002 0.002 0.001"/>'
        '<geom type="cylinder" size="0.04 0.02" pos="0 0 0.02" material="ur_joint"/>'
        '<geom type="box" size="0.06 0.03 0.03" pos="0 0 0.07" material="gripper"/>'
        f'<geom type="box" size="0.018 0.015 0.02" pos="0 {CAMERA_OFFSET} {GRIPPER_BODY_LEN - 0.02}" '
        'material="gripper" contype="0" conaffinity="0"/>'
        f'<camera name="wrist" pos="0 {CAMERA_OFFSET} {GRIPPER_BODY_LEN + 0.001}" xyaxes="0 1 0 1 0 0" '
        f'fovy="{CAMERA_FOVY}"/>'
        f'<site name="pinch" pos="0 0 {PINCH_Z}" size="0.005" rgba="1 0 0 0"/>'
        f"{fingers}</body>"
    )


def actuators_xml() -> str:
    arm = "".join(
        f'<position name="act{i + 1}" joint="joint{i + 1}" kp="{SERVO_KP}" kv="{SERVO_KV}" '
        f'forcerange="{-TORQUE_LIMITS[i]} {TORQUE_LIMITS[i]}" ctrlrange="{-JOINT_LIMITS[i]:.6f} {JOINT_LIMITS[i]:.6f}"/>'
        for i in range(6)
    )
    fingers = "".join(
        f'<position name="{s}_finger" joint="{s}_finger" kp="1000" kv="20" forcerange="-20 20" '
        f'ctrlrange="0 {FINGER_STROKE}"/>'
        for s in ("left", "right")
    )
    return f"<actuator>{arm}{fingers}</actuator>"


ASSETS = """
<material name="floor" rgba=".78 .78 .76 1"/>
<material name="table" rgba=".55 .42 .30 1"/>
<material name="ur_link" rgba=".62 .70 .78 1"/>
<material name="ur_joint" rgba=".22 .25 .28 1"/>
<material name="gripper" rgba=".15 .15 .16 1"/>
<material name="finger" rgba=".35 .35 .37 1"/>
<material name="pad" rgba=".05 .05 .05 1"/>
"""


def lookat_xyaxes(eye, target) -> str:
    """MJCF xyaxes of a camera at ``eye`` looking at ``target`` with world z up."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return _fmt(np.concatenate([right, up]))


def scene_xml(world_bodies: str, offscreen_size: int, timestep: float) -> str:
    """The whole scene: options, assets, lights, the robot and ``world_bodies`` (table, objects)."""
    scene_eye, scene_target = (2.0, -1.45, 1.85), (0.5, 0.0, TABLE_Z + 0.2)
    return f"""
<mujoco model="ur10e_reach_grasp">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep:.6g}" integrator="implicitfast" cone="elliptic" solver="Newton">
    <flag sleep="enable"/>
  </option>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="8" numstacks="4" numquads="1"/>
    <global offwidth="{offscreen_size}" offheight="{offscreen_size}"/>
    <headlight ambient=".35 .35 .35" diffuse=".5 .5 .5" specular="0 0 0"/>
  </visual>
  <default><geom contype="2" conaffinity="0"/></default>
  <asset>{ASSETS}</asset>
  <worldbody>
    <light pos="0.5 -0.5 3" dir="0 0.2 -1" diffuse=".5 .5 .5" castshadow="false"/>
    <camera name="scene" pos="{_fmt(scene_eye)}" xyaxes="{lookat_xyaxes(scene_eye, scene_target)}" fovy="45"/>
    {arm_xml(gripper_xml())}
    {world_bodies}
    <!-- The floor comes last, in a body of its own (fixed, like the world), because MuJoCo draws
         geoms in model order: drawn after the table and the objects that hide most of it, its
         hidden pixels fail the depth test instead of being shaded and then painted over. The
         wrist frame costs less to render, with the same pixels (benchmarks/parts/env_speed.py,
         "draw order"). -->
    <body name="ground">
      <geom name="floor" type="plane" size="12 12 3" material="floor" contype="1" conaffinity="3"/>
    </body>
  </worldbody>
  {actuators_xml()}
</mujoco>
"""


def dh_forward_kinematics(q: np.ndarray) -> np.ndarray:
    """4x4 pose of the UR10e flange in the base frame from the DH parameters alone."""
    pose = np.eye(4)
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
        step = np.array(
            [
                [ct, -st * ca, st * sa, DH_A[i] * ct],
                [st, ct * ca, -ct * sa, DH_A[i] * st],
                [0.0, sa, ca, DH_D[i]],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        pose = pose @ step
    return pose

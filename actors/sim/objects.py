"""The table and the eight objects of the paper, built from primitive geoms.

Every object's local frame has its origin at the centre of its footprint on the table,
z up, and x the axis a top-down grasp closes along (the gripper's fingers close along
world x). ``grasp`` is the pinch point a top-down grasp aims at and ``width`` the finger
opening (m) the scripted expert pre-shapes to on the way down.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from actors.sim.robot import TABLE_Z

OBJECT_MASS = 0.09  # kg, every object (the original code's free bodies)
SLOT_SPACING = 0.15  # m between the five slots on a line across the table
SLOT_LINE_X = 0.80  # m in front of the robot base
N_SLOTS = 5


@dataclass(frozen=True)
class ObjectModel:
    name: str
    size_cm: tuple[float, float, float]  # x (grasp axis), y, z as built
    colour: str
    geoms: str  # MJCF geoms in the object's local frame
    grasp: tuple[float, float, float]
    width: float


def _ring(radius: float, tube: float, z: float, n: int, rgba: str, extra: str = "") -> str:
    """A torus-like ring of ``n`` capsules around the z axis."""
    out = ""
    for k in range(n):
        a0, a1 = 2 * math.pi * k / n, 2 * math.pi * (k + 1) / n
        p0 = (radius * math.cos(a0), radius * math.sin(a0), z)
        p1 = (radius * math.cos(a1), radius * math.sin(a1), z)
        out += (
            f'<geom type="capsule" fromto="{p0[0]:.5f} {p0[1]:.5f} {z} {p1[0]:.5f} {p1[1]:.5f} {z}" '
            f'size="{tube}" rgba="{rgba}"{extra}/>'
        )
    return out


def _walls(radius: float, thickness: float, height: float, n: int, rgba: str) -> str:
    """A thin cylindrical wall of ``n`` boxes (a cup's side)."""
    half_w = radius * math.tan(math.pi / n) + 0.001
    out = ""
    for k in range(n):
        a = 2 * math.pi * k / n
        x, y = (radius - thickness / 2) * math.cos(a), (radius - thickness / 2) * math.sin(a)
        out += (
            f'<geom type="box" size="{thickness / 2} {half_w:.5f} {height / 2 - 0.003}" pos="{x:.5f} {y:.5f} {height / 2 + 0.003}" '
            f'euler="0 0 {a:.5f}" rgba="{rgba}"/>'
        )
    return out


def _banana() -> str:
    # A bow of capsules along y, bulging towards +x; 20 cm long, 10 cm across, 4.5 cm thick.
    r, half_len, bow = 0.0225, 0.0775, 0.055
    ys = np.linspace(-half_len, half_len, 6)
    xs = bow * (1 - (ys / half_len) ** 2) - bow / 2
    out = ""
    for k in range(len(ys) - 1):
        out += (
            f'<geom type="capsule" fromto="{xs[k]:.5f} {ys[k]:.5f} {r} {xs[k + 1]:.5f} {ys[k + 1]:.5f} {r}" '
            f'size="{r}" rgba=".95 .82 .15 1"/>'
        )
    return out


OBJECTS: dict[str, ObjectModel] = {
    "apple": ObjectModel(
        "apple", (8, 9, 10), "red",
        '<geom type="ellipsoid" size="0.04 0.045 0.045" pos="0 0 0.045" rgba=".78 .08 .08 1"/>'
        '<geom type="cylinder" size="0.02 0.004" pos="0 0 0.004" rgba=".78 .08 .08 1"/>'
        '<geom type="capsule" fromto="0 0 0.088 0.004 0 0.1" size="0.003" rgba=".35 .22 .1 1"/>',
        grasp=(0.0, 0.0, 0.074), width=0.085,
    ),
    "block": ObjectModel(
        "block", (4, 4, 4), "green",
        '<geom type="box" size="0.02 0.02 0.02" pos="0 0 0.02" rgba=".1 .65 .2 1"/>',
        grasp=(0.0, 0.0, 0.022), width=0.065,
    ),
    "donut": ObjectModel(
        "donut", (8, 8, 2.7), "brown with pink icing",
        _ring(0.0265, 0.0135, 0.0135, 8, ".80 .52 .25 1")
        + _ring(0.0265, 0.0085, 0.021, 8, ".95 .50 .70 1", ' contype="0" conaffinity="0"'),
        grasp=(0.0265, 0.0, 0.016), width=0.045,
    ),
    "flask": ObjectModel(
        "flask", (8, 8, 13), "clear glass on a grey stand",
        '<geom type="cylinder" size="0.04 0.008" pos="0 0 0.008" rgba=".35 .35 .38 1"/>'
        '<geom type="sphere" size="0.038" pos="0 0 0.052" rgba=".70 .85 .95 .55"/>'
        '<geom type="cylinder" size="0.012 0.022" pos="0 0 0.108" rgba=".70 .85 .95 .55"/>',
        grasp=(0.0, 0.0, 0.112), width=0.05,
    ),
    "rubber_duck": ObjectModel(
        "rubber_duck", (7, 9, 10), "yellow, orange beak",
        '<geom type="box" size="0.025 0.03 0.004" pos="0 0 0.004" rgba=".98 .85 .1 1"/>'
        '<geom type="capsule" fromto="0 -0.015 0.032 0 0.015 0.032" size="0.03" rgba=".98 .85 .1 1"/>'
        '<geom type="sphere" size="0.025" pos="0 0.02 0.075" rgba=".98 .85 .1 1"/>'
        '<geom type="box" size="0.01 0.01 0.005" pos="0 0.049 0.072" rgba=".95 .45 .05 1"/>',
        grasp=(0.0, 0.02, 0.078), width=0.075,
    ),
    "banana": ObjectModel(
        "banana", (10, 20, 4.5), "yellow",
        _banana(),
        grasp=(0.0275, 0.0, 0.024), width=0.07,
    ),
    "alarm_clock": ObjectModel(
        "alarm_clock", (4.5, 13, 11), "blue with a white face",
        '<geom type="cylinder" fromto="0 0 0.055 -0.0225 0 0.055" size="0.045" rgba=".15 .30 .80 1"/>'
        '<geom type="cylinder" fromto="0 0 0.055 0.0225 0 0.055" size="0.045" rgba=".95 .95 .95 1"/>'
        '<geom type="sphere" size="0.017" pos="0 -0.046 0.093" rgba=".15 .30 .80 1"/>'
        '<geom type="sphere" size="0.017" pos="0 0.046 0.093" rgba=".15 .30 .80 1"/>'
        '<geom type="box" size="0.02 0.03 0.005" pos="0 0 0.005" rgba=".2 .2 .2 1"/>',
        grasp=(0.0, 0.0, 0.07), width=0.07,
    ),
    "cup": ObjectModel(
        "cup", (8.5, 8.5, 10), "white",
        _walls(0.0425, 0.005, 0.1, 12, ".93 .93 .93 1")
        + '<geom type="cylinder" size="0.04 0.004" pos="0 0 0.004" rgba=".93 .93 .93 1"/>',
        grasp=(0.04, 0.0, 0.085), width=0.035,
    ),
}


def object_xml(name: str, pos: tuple[float, float, float]) -> str:
    """One free body; mass is set after compiling (see ``scale_object_masses``)."""
    # Contact bits: objects touch the table, each other and the robot (see robot.py);
    # geoms that say otherwise (decoration) keep their own.
    geoms = "".join(
        g if "contype" in g else g.replace("<geom ", '<geom contype="1" conaffinity="3" ')
        for g in OBJECTS[name].geoms.replace("/>", "/>\n").splitlines()
    ).replace("<geom ", '<geom friction="1 0.01 0.001" ')
    return f'<body name="{name}" pos="{pos[0]} {pos[1]} {pos[2]}"><freejoint name="{name}"/>{geoms}</body>'


def table_xml() -> str:
    half = (0.75, 0.85, 0.02)
    top = (
        f'<geom name="table" type="box" size="{half[0]} {half[1]} {half[2]}" '
        f'pos="0.55 0 {TABLE_Z - half[2]}" material="table" contype="1" conaffinity="3"/>'
    )
    legs = "".join(
        f'<geom type="box" size="0.03 0.03 {(TABLE_Z - 0.04) / 2:.4f}" pos="{0.55 + sx * 0.68} {sy * 0.78} '
        f'{(TABLE_Z - 0.04) / 2:.4f}" material="table" contype="0" conaffinity="0"/>'
        for sx in (-1, 1)
        for sy in (-1, 1)
    )
    return top + legs


def parked_position(index: int) -> tuple[float, float, float]:
    """Where objects not on the table wait: on the floor behind the robot, out of every view."""
    return (-2.5 - 0.3 * index, 2.5, 0.002)


def slot_positions() -> np.ndarray:
    """(5, 2) xy of the slots before the episode's common offset."""
    ys = (np.arange(N_SLOTS) - (N_SLOTS - 1) / 2) * SLOT_SPACING
    return np.stack([np.full(N_SLOTS, SLOT_LINE_X), ys], axis=1)


def scale_object_masses(model, body_ids) -> None:
    """Give every object the same total mass, keeping its shape's inertia distribution."""
    import mujoco

    for b in body_ids:
        factor = OBJECT_MASS / model.body_mass[b]
        model.body_mass[b] *= factor
        model.body_inertia[b] *= factor
    mujoco.mj_setConst(model, mujoco.MjData(model))

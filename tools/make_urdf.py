"""Generate the UR5e URDFs in fdvla_gym/urdf/ from Universal Robots' published DH and mass table.

Run ``python tools/make_urdf.py`` after changing a parameter; a test checks the committed files
equal this script's output. Joint i's origin carries the *fixed* part of DH row i-1
(Tz(d) Tx(a) Rx(alpha)), so each URDF joint rotates about its own z axis exactly like the DH
joint; link i's frame is DH frame i-1 rotated by theta_i.

Primitive shapes only. The flange carries a fixed joint ``ft_sensor_joint`` to the tool mount:
that joint is the wrist F/T sensor. Each task has its own tool (pusher, eraser, plug), so one
URDF per tool is written.
"""

from __future__ import annotations

import math
from pathlib import Path

# (a [m], d [m], alpha [rad], mass [kg], centre of mass in DH frame i [m])
UR5E_DH = (
    (0.0, 0.1625, math.pi / 2, 3.761, (0.0, -0.02561, 0.00193)),
    (-0.425, 0.0, 0.0, 8.058, (0.2125, 0.0, 0.11336)),
    (-0.3922, 0.0, 0.0, 2.846, (0.15, 0.0, 0.0265)),
    (0.0, 0.1333, math.pi / 2, 1.37, (0.0, -0.0018, 0.01634)),
    (0.0, 0.0997, -math.pi / 2, 1.3, (0.0, 0.0018, 0.01634)),
    (0.0, 0.0996, 0.0, 0.365, (0.0, 0.0, -0.001159)),
)
JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
LINK_NAMES = (
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
)
# UR5e limits: +-2 pi for all joints (elbow +-pi), 150 / 150 / 150 / 28 / 28 / 28 Nm.
EFFORT = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)
VELOCITY = (3.14, 3.14, 3.14, 6.28, 6.28, 6.28)
LIMITS = (
    (-6.283, 6.283),
    (-6.283, 6.283),
    (-3.14159, 3.14159),
    (-6.283, 6.283),
    (-6.283, 6.283),
    (-6.283, 6.283),
)
LINK_RADIUS = (0.06, 0.054, 0.04, 0.035, 0.035, 0.032)
# Reflected rotor inertia of the harmonic drives (kg m^2 about each joint axis). PyBullet has no
# armature, so it is added to the link inertia about the joint axis; it stabilises the
# torque-level impedance controller at 240 Hz and lies before the F/T sensor, so the sensor's
# reading of the tool is unaffected.
ARMATURE = (1.0, 1.0, 0.5, 0.1, 0.1, 0.1)

# Tools: name -> (mass kg, list of (shape xml, origin xyz), tcp offset along tool z [m], colour)
TOOL_MOUNT_LENGTH = 0.02  # sensor body between flange and tool, like an add-on F/T ring


def _fmt(values) -> str:
    return " ".join(f"{v:.9g}" for v in values)


def _mat_mul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(4)) for j in range(4)] for i in range(4)]


def _static_dh(a: float, d: float, alpha: float):
    ca, sa = math.cos(alpha), math.sin(alpha)
    tz = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, d], [0, 0, 0, 1]]
    tx = [[1, 0, 0, a], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    rx = [[1, 0, 0, 0], [0, ca, -sa, 0], [0, sa, ca, 0], [0, 0, 0, 1]]
    return _mat_mul(_mat_mul(tz, tx), rx)


def _rpy(m) -> tuple[float, float, float]:
    # URDF rpy = fixed-axis X-Y-Z: R = Rz(yaw) Ry(pitch) Rx(roll)
    pitch = math.asin(max(-1.0, min(1.0, -m[2][0])))
    if abs(math.cos(pitch)) > 1e-9:
        roll = math.atan2(m[2][1], m[2][2])
        yaw = math.atan2(m[1][0], m[0][0])
    else:
        roll, yaw = math.atan2(-m[1][2], m[1][1]), 0.0
    return roll, pitch, yaw


def _apply(m, p):
    return tuple(m[i][0] * p[0] + m[i][1] * p[1] + m[i][2] * p[2] + m[i][3] for i in range(3))


def _cylinder_inertia(mass: float, radius: float, length: float) -> tuple[float, float, float]:
    ixx = mass * (3 * radius**2 + length**2) / 12.0
    return ixx, ixx, 0.5 * mass * radius**2


def _link(name: str, mass: float, com, inertia, visuals: str, collisions: str) -> str:
    ixx, iyy, izz = inertia
    return f"""  <link name="{name}">
    <inertial>
      <origin xyz="{_fmt(com)}" rpy="0 0 0"/>
      <mass value="{mass:.6g}"/>
      <inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/>
    </inertial>
{visuals}{collisions}  </link>
"""


def _shape(kind: str, geometry: str, xyz, rpy=(0, 0, 0), rgba=None) -> str:
    material = (
        f'\n      <material name="rgba_{"_".join(f"{c:.2f}" for c in rgba)}"><color rgba="{_fmt(rgba)}"/></material>'
        if rgba
        else ""
    )
    return f"""    <{kind}>
      <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>
      <geometry>{geometry}</geometry>{material}
    </{kind}>
"""


def _tool_parts(tool: str):
    """(mass, [(geometry, xyz, rgba)], tcp z offset from the tool link origin)."""
    dark = (0.15, 0.15, 0.17, 1)
    if tool == "pusher":
        # an 8 cm rod with a rubber tip; TCP at the tip
        parts = [
            ('<cylinder radius="0.012" length="0.08"/>', (0, 0, 0.04), dark),
            ('<sphere radius="0.012"/>', (0, 0, 0.08), (0.9, 0.5, 0.1, 1)),
        ]
        return 0.12, parts, 0.092
    if tool == "eraser":
        # stem + 8 x 5 x 2.5 cm felt block; TCP at the felt face centre
        parts = [
            ('<cylinder radius="0.015" length="0.05"/>', (0, 0, 0.025), dark),
            ('<box size="0.08 0.05 0.025"/>', (0, 0, 0.0625), (0.2, 0.3, 0.8, 1)),
        ]
        return 0.18, parts, 0.075
    if tool == "plug":
        # gripper body holding a square 18 mm peg, 45 mm long; TCP at the peg tip
        parts = [
            ('<box size="0.05 0.05 0.03"/>', (0, 0, 0.015), dark),
            ('<box size="0.018 0.018 0.045"/>', (0, 0, 0.0525), (0.95, 0.95, 0.9, 1)),
        ]
        return 0.2, parts, 0.075
    raise ValueError(f"unknown tool {tool!r}")


TOOLS = ("pusher", "eraser", "plug")


def make_urdf(tool: str) -> str:
    grey = (0.55, 0.58, 0.62, 1)
    blue = (0.2, 0.35, 0.55, 1)
    out = ['<?xml version="1.0"?>\n', f'<robot name="ur5e_{tool}">\n']
    out.append(
        _link(
            "base_link",
            4.0,
            (0, 0, 0.04),
            (0.0061, 0.0061, 0.0056),
            _shape("visual", '<cylinder radius="0.075" length="0.09"/>', (0, 0, 0.045), rgba=grey),
            _shape("collision", '<cylinder radius="0.075" length="0.09"/>', (0, 0, 0.045)),
        )
    )
    parent = "base_link"
    origin = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    for i, (a, d, alpha, mass, com) in enumerate(UR5E_DH):
        static = _static_dh(a, d, alpha)
        com_link = _apply(static, com)  # com given in DH frame i = link frame * static
        # a capsule-like cylinder along the link's segment from its joint to the next joint
        end = _apply(static, (0, 0, 0))
        length = math.sqrt(sum(c * c for c in end))
        radius = LINK_RADIUS[i]
        visuals = _shape(
            "visual",
            f'<cylinder radius="{radius}" length="{2 * radius + 0.01:.4g}"/>',
            (0, 0, 0),
            rgba=blue,
        )
        collisions = ""
        if length > 1e-6:
            mid = tuple(c / 2 for c in end)
            # rotate the cylinder's z axis onto the segment direction
            dx, dy, dz = (c / length for c in end)
            pitch = math.acos(max(-1.0, min(1.0, dz)))
            yaw = math.atan2(dy, dx)
            seg = _shape(
                "visual",
                f'<cylinder radius="{radius * 0.85:.4g}" length="{length:.4g}"/>',
                mid,
                (0, pitch, yaw),
                rgba=grey,
            )
            visuals += seg
            if i in (1, 2):  # long links collide as segments; small wrist links are skipped
                collisions += _shape(
                    "collision",
                    f'<cylinder radius="{radius * 0.85:.4g}" length="{max(length - 2 * radius, 0.01):.4g}"/>',
                    mid,
                    (0, pitch, yaw),
                )
        ixx, iyy, izz = _cylinder_inertia(mass, radius, max(length, 2 * radius))
        # a rotor disk about z: (I/2, I/2, I) keeps the triangle inequality
        inertia = (ixx + ARMATURE[i] / 2, iyy + ARMATURE[i] / 2, izz + ARMATURE[i])
        xyz = (origin[0][3], origin[1][3], origin[2][3])
        rpy = _rpy(origin)
        out.append(
            f"""  <joint name="{JOINT_NAMES[i]}_joint" type="revolute">
    <parent link="{parent}"/>
    <child link="{LINK_NAMES[i]}"/>
    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>
    <axis xyz="0 0 1"/>
    <limit lower="{LIMITS[i][0]}" upper="{LIMITS[i][1]}" effort="{EFFORT[i]}" velocity="{VELOCITY[i]}"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>
"""
        )
        out.append(_link(LINK_NAMES[i], mass, com_link, inertia, visuals, collisions))
        parent = LINK_NAMES[i]
        origin = static
    # flange frame = DH frame 6 (tool z axis out of the flange)
    xyz, rpy = (origin[0][3], origin[1][3], origin[2][3]), _rpy(origin)
    out.append(
        f"""  <joint name="flange_joint" type="fixed">
    <parent link="wrist_3_link"/>
    <child link="flange"/>
    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>
  </joint>
"""
    )
    out.append(_link("flange", 0.01, (0, 0, 0), (1e-6, 1e-6, 1e-6), "", ""))
    # the F/T sensor: the fixed joint between flange and tool mount
    sensor = (0.3, 0.3, 0.32, 1)
    out.append(
        """  <joint name="ft_sensor_joint" type="fixed">
    <parent link="flange"/>
    <child link="tool_mount"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
"""
    )
    tool_mass, parts, tcp_z = _tool_parts(tool)
    mount_mass = 0.1
    mount_visual = _shape(
        "visual",
        f'<cylinder radius="0.035" length="{TOOL_MOUNT_LENGTH}"/>',
        (0, 0, TOOL_MOUNT_LENGTH / 2),
        rgba=sensor,
    )
    total = mount_mass + tool_mass
    # tool mount carries the tool's mass too (rigidly joined); centre of mass along z
    tool_com_z = TOOL_MOUNT_LENGTH + sum(p[1][2] for p in parts) / len(parts)
    com_z = (mount_mass * TOOL_MOUNT_LENGTH / 2 + tool_mass * tool_com_z) / total
    tool_visuals = "".join(
        _shape("visual", g, (x, y, z + TOOL_MOUNT_LENGTH), rgba=c) for g, (x, y, z), c in parts
    )
    tool_collisions = "".join(
        _shape("collision", g, (x, y, z + TOOL_MOUNT_LENGTH)) for g, (x, y, z), c in parts
    )
    out.append(
        _link(
            "tool_mount",
            total,
            (0, 0, com_z),
            (4e-4, 4e-4, 2e-4),
            mount_visual + tool_visuals,
            tool_collisions,
        )
    )
    out.append(
        f"""  <joint name="tcp_joint" type="fixed">
    <parent link="tool_mount"/>
    <child link="tcp"/>
    <origin xyz="0 0 {tcp_z + TOOL_MOUNT_LENGTH:.6g}" rpy="0 0 0"/>
  </joint>
"""
    )
    out.append(_link("tcp", 0.001, (0, 0, 0), (1e-7, 1e-7, 1e-7), "", ""))
    out.append(
        """  <joint name="wrist_camera_joint" type="fixed">
    <parent link="tool_mount"/>
    <child link="wrist_camera"/>
    <origin xyz="0.06 0 0.01" rpy="0 -0.35 0"/>
  </joint>
"""
    )
    out.append(
        _link(
            "wrist_camera",
            0.001,
            (0, 0, 0),
            (1e-7, 1e-7, 1e-7),
            _shape("visual", '<box size="0.02 0.04 0.02"/>', (0, 0, 0), rgba=dark_rgba()),
            "",
        )
    )
    out.append("</robot>\n")
    return "".join(out)


def dark_rgba():
    return (0.1, 0.1, 0.1, 1)


def main() -> None:
    urdf_dir = Path(__file__).resolve().parents[1] / "fdvla_gym" / "urdf"
    for tool in TOOLS:
        (urdf_dir / f"ur5e_{tool}.urdf").write_text(make_urdf(tool))
        print("wrote", urdf_dir / f"ur5e_{tool}.urdf")


if __name__ == "__main__":
    main()

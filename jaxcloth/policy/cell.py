"""The CloPeMa dual-arm cell as one data table (REFERENCE §4), and the models generated from it.

One source of truth for the geometry: the same table generates

* the URDF of each arm for pytorch-kinematics (:func:`arm_urdf`, root at the arm's mount, the
  turntable fixed at 0),
* the MuJoCo bodies, joints and collision capsules of the cell (:func:`add_cell`), used by the
  planner's collision model and, kinematic and collision-free, by the cloth scenes in ``envs``.

World frame: z up; the turntable axis at the origin; the front table centred at (0, −1.2) with its
top at z = 0.70; at turntable angle 0 the arms face world −y (towards the table). Metres, radians.

MA1400 joint table (origin of each joint frame relative to the previous one, fixed-axis rpy, each
joint about its local z): S, L, U, R, B, T. The wrist is not spherical (30 mm B–T offset), so IK
is numerical. Tool: the flange is 0.20 m along z after T, the gripper 0.02 m further with a
120° yaw, its fingertip (the tool centre point, TCP) 0.30 m beyond.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = [
    "JointSpec",
    "MA1400_JOINTS",
    "ArmMount",
    "CellSpec",
    "CELL",
    "LINK_RADII",
    "arm_urdf",
    "add_cell",
    "rpy_matrix",
    "mount_transform",
    "HOME",
]

D = math.pi / 180.0


@dataclasses.dataclass(frozen=True)
class JointSpec:
    """One revolute joint about its local z: origin ``xyz`` (m) and fixed-axis ``rpy`` (rad)
    relative to the previous frame, limits (rad) and maximum speed (rad/s)."""

    name: str
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float]
    lower: float
    upper: float
    vmax: float


#: MA1400 (REFERENCE §4)
MA1400_JOINTS: tuple[JointSpec, ...] = (
    JointSpec("s", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), -170 * D, 170 * D, 220 * D),
    JointSpec("l", (0.150, 0.0, 0.450), (-math.pi / 2, 0.0, 0.0), -90 * D, 155 * D, 200 * D),
    JointSpec("u", (0.0, -0.614, 0.0), (math.pi, 0.0, -math.pi / 2), -80 * D, 92 * D, 220 * D),
    JointSpec("r", (0.200, 0.0, 0.0), (-math.pi / 2, 0.0, 0.0), -150 * D, 150 * D, 410 * D),
    JointSpec("b", (0.0, 0.0, -0.640), (math.pi / 2, 0.0, 0.0), -45 * D, 180 * D, 410 * D),
    JointSpec("t", (0.0, -0.030, 0.0), (math.pi / 2, 0.0, -math.pi / 2), -199 * D, 199 * D, 610 * D),
)

#: capsule radii (m) of the link that follows each joint, and of the tool
LINK_RADII = {"base": 0.12, "s": 0.11, "l": 0.085, "u": 0.075, "r": 0.06, "b": 0.05, "t": 0.045}


@dataclasses.dataclass(frozen=True)
class ArmMount:
    """An arm's mount on the turntable: position (m) and roll (rad) in the turntable frame."""

    name: str
    xyz: tuple[float, float, float]
    roll: float


@dataclasses.dataclass(frozen=True)
class CellSpec:
    """The CloPeMa cell (REFERENCE §4). Lengths in metres, angles in radians.

    Attributes:
      turntable_base_z: height of the turntable's base.
      turntable_joint_z: height of its rotating joint above the base.
      turntable_yaw0: fixed yaw of the turntable frame (−90°: its x axis is world −y).
      turntable_range, turntable_vmax: joint limit and speed.
      mounts: the right (r1) and left (r2) arm mounts in the turntable frame, rolled ±15°
        outward; 0.5 m apart.
      tool_flange, tool_gripper, tool_gripper_yaw, tool_tip: the tool chain after joint T.
      gripper_box: the gripper's collision box; its 0.35 m side runs along the tool axis.
      table_centre, table_size, table_top: the front table.
      stereo_head: the stereo head's position in the turntable frame (on a pole).
      stereo_baseline, stereo_vergence: from the public calibration of the Glasgow head
        (REFERENCE §6): 0.287 m, the cameras converge by 8.4° in total.
      stereo_focal_px, stereo_resolution: that head, 7,300 px at 4928 × 3264.
      top_camera_height: the top camera (the ideal sensor's): straight down at the table centre, this
        far above the table top.
      xtion_range, xtion_tilt: the Xtion carried on an arm (Fig. 1's caption: "each arm features
        a specialised gripper ... and a ASUS Xtion Pro"), aimed at the table centre from this
        distance along its optical axis, the axis tilted this far from the vertical towards the
        robot. The paper gives no viewing pose. The CloPeMa project's own Kinect-class depth
        maps of spread garments (``shared/data/real/clopema_ctu``) see the table 1.06–1.19 m
        away along the optical axis, tilted 2–16° (plane fits of its three frames); rounded,
        1.10 m and 10°. The arm can hold it there (the Xtion at the flange, looking along the
        tool axis: ``tests/test_sensors.py``), while straight down it reaches only 0.90 m above
        the table centre.
    """

    turntable_base_z: float = 0.011
    turntable_joint_z: float = 0.51
    turntable_yaw0: float = -math.pi / 2
    turntable_range: float = 115 * D
    turntable_vmax: float = 163 * D
    mounts: tuple[ArmMount, ArmMount] = (
        ArmMount("r1", (0.0, -0.25, 0.16), 15 * D),
        ArmMount("r2", (0.0, 0.25, 0.16), -15 * D),
    )
    tool_flange: float = 0.20
    tool_gripper: float = 0.02
    tool_gripper_yaw: float = 120 * D
    tool_tip: float = 0.30
    gripper_box: tuple[float, float, float] = (0.09, 0.08, 0.35)
    table_centre: tuple[float, float] = (0.0, -1.2)
    table_size: tuple[float, float] = (0.8, 0.8)
    table_top: float = 0.70
    stereo_head: tuple[float, float, float] = (-0.45, 0.15, 1.68)
    stereo_baseline: float = 0.287
    stereo_vergence: float = 8.4 * D
    stereo_focal_px: float = 7300.0
    stereo_resolution: tuple[int, int] = (4928, 3264)
    top_camera_height: float = 1.0
    xtion_range: float = 1.10
    xtion_tilt: float = 10 * D

    def mount(self, arm: str) -> ArmMount:
        for m in self.mounts:
            if m.name == arm:
                return m
        raise ValueError(f"unknown arm {arm!r}: the cell has {[m.name for m in self.mounts]}")


CELL = CellSpec()

#: home joint angles (rad), inside every joint's limits (B: −45…180°): upper arm up, forearm level,
#: the tool pointing straight down in the arm's vertical plane (B = −10° cancels L and U's tilt),
#: its TCP 0.77 m above the table top and clear of the other arm
HOME = np.array([0.0, -20 * D, -10 * D, 0.0, -10 * D, 0.0])


def rpy_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation ``Rz(yaw) Ry(pitch) Rx(roll)`` (URDF fixed-axis rpy)."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _transform(xyz, R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = xyz
    return T


def turntable_transform(cell: CellSpec = CELL, angle: float = 0.0) -> np.ndarray:
    """World transform of the turntable frame at ``angle`` (rad)."""
    return _transform(
        (0.0, 0.0, cell.turntable_base_z + cell.turntable_joint_z),
        rpy_matrix(0.0, 0.0, cell.turntable_yaw0 + angle),
    )


def mount_transform(arm: str, cell: CellSpec = CELL, turntable: float = 0.0) -> np.ndarray:
    """World transform ``(4, 4)`` of an arm's base (the frame of its joint S)."""
    m = cell.mount(arm)
    return turntable_transform(cell, turntable) @ _transform(m.xyz, rpy_matrix(m.roll, 0.0, 0.0))


def tool_chain(cell: CellSpec = CELL) -> tuple[tuple[str, tuple, tuple], ...]:
    """Fixed frames after T: (name, xyz, rpy)."""
    return (
        ("flange", (0.0, 0.0, cell.tool_flange), (0.0, 0.0, 0.0)),
        ("gripper", (0.0, 0.0, cell.tool_gripper), (0.0, 0.0, cell.tool_gripper_yaw)),
        ("tcp", (0.0, 0.0, cell.tool_tip), (0.0, 0.0, 0.0)),
    )


def arm_urdf(arm: str = "r1", cell: CellSpec = CELL) -> str:
    """URDF of one arm, rooted at its mount (``{arm}_base``), ending at ``{arm}_tcp``."""
    cell.mount(arm)
    links = [f"{arm}_base"]
    joints = []
    for j in MA1400_JOINTS:
        child = f"{arm}_link_{j.name}"
        joints.append(
            f'  <joint name="{arm}_joint_{j.name}" type="revolute">\n'
            f'    <parent link="{links[-1]}"/><child link="{child}"/>\n'
            f'    <origin xyz="{j.xyz[0]!r} {j.xyz[1]!r} {j.xyz[2]!r}" '
            f'rpy="{j.rpy[0]!r} {j.rpy[1]!r} {j.rpy[2]!r}"/>\n'
            f'    <axis xyz="0 0 1"/>\n'
            f'    <limit lower="{j.lower!r}" upper="{j.upper!r}" effort="100" velocity="{j.vmax!r}"/>\n'
            f"  </joint>"
        )
        links.append(child)
    for name, xyz, rpy in tool_chain(cell):
        child = f"{arm}_{name}"
        joints.append(
            f'  <joint name="{arm}_fixed_{name}" type="fixed">\n'
            f'    <parent link="{links[-1]}"/><child link="{child}"/>\n'
            f'    <origin xyz="{xyz[0]!r} {xyz[1]!r} {xyz[2]!r}" '
            f'rpy="{rpy[0]!r} {rpy[1]!r} {rpy[2]!r}"/>\n'
            f"  </joint>"
        )
        links.append(child)
    body = "\n".join(f'  <link name="{n}"/>' for n in links)
    return (
        f'<?xml version="1.0"?>\n<robot name="ma1400_{arm}">\n{body}\n' + "\n".join(joints) + "\n</robot>\n"
    )


def _capsule(body, a, b, radius, name, *, contype, conaffinity, group, rgba):
    """Add a capsule from point a to point b (body frame) to an MjSpec body."""
    import mujoco

    a, b = np.asarray(a, float), np.asarray(b, float)
    if np.linalg.norm(b - a) < 1e-6:
        return body.add_geom(
            name=name,
            type=mujoco.mjtGeom.mjGEOM_SPHERE,
            size=[radius, 0, 0],
            pos=a,
            contype=contype,
            conaffinity=conaffinity,
            group=group,
            rgba=rgba,
        )
    return body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=np.concatenate([a, b]),
        size=[radius, 0, 0],
        contype=contype,
        conaffinity=conaffinity,
        group=group,
        rgba=rgba,
    )


def _quat(R: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, float).reshape(-1))
    return q


def add_cell(
    spec,
    cell: CellSpec = CELL,
    *,
    arms: tuple[str, ...] = ("r1", "r2"),
    movable: bool = True,
    collide: bool = True,
    turntable: float = 0.0,
    arm_group: int = 3,
    table: bool = True,
) -> dict:
    """Add the cell (table, turntable, arms) to an ``mujoco.MjSpec``.

    Args:
      spec: the spec to extend.
      cell: the cell table.
      arms: which arms to build.
      movable: arm joints are hinges (the planner's model); False: the arms are fixed at
        :data:`HOME` (the cloth scenes, where they are kinematic scenery).
      collide: arm geoms collide with the other arm and the world (table, turntable), never
        with their own arm (joint limits keep it apart) nor the cloth: bit 2 (r1) and bit 3 (r2)
        of contype, the world bit 1; False: visual only.
      turntable: fixed turntable angle, rad.
      arm_group: geom group of the arms (hidden from the simulated sensors).
      table: add the front table (a box whose top is at ``cell.table_top``).

    Returns:
      ``{"tcp_sites": {arm: site name}, "joints": {arm: [joint names]}}``.
    """
    import mujoco

    wb = spec.worldbody
    arm_bits = {"r1": 4, "r2": 8}
    world_ct, world_ca = 1, (1 | 4 | 8) if collide else 1
    if table:
        cx, cy = cell.table_centre
        sx, sy = cell.table_size
        wb.add_geom(
            name="table",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[sx / 2, sy / 2, cell.table_top / 2],
            pos=[cx, cy, cell.table_top / 2],
            rgba=[0.55, 0.45, 0.35, 1],
            contype=world_ct,
            conaffinity=world_ca,
            group=0,
        )
    tt = turntable_transform(cell, turntable)
    base = wb.add_body(name="turntable", pos=tt[:3, 3], quat=_quat(tt[:3, :3]))
    half = (cell.turntable_joint_z - 0.02) / 2
    base.add_geom(
        name="turntable_col",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[0.3, half, 0],
        pos=[0, 0, -0.02 - half],
        contype=world_ct if collide else 0,
        conaffinity=world_ca if collide else 0,
        group=arm_group,
        rgba=[0.3, 0.3, 0.3, 1],
    )
    out = {"tcp_sites": {}, "joints": {}}
    for arm in arms:
        m = cell.mount(arm)
        other = sum(b for a, b in arm_bits.items() if a != arm)
        ct, ca = (arm_bits.get(arm, 4), 1 | other) if collide else (0, 0)
        parent = base.add_body(name=f"{arm}_base", pos=m.xyz, quat=_quat(rpy_matrix(m.roll, 0, 0)))
        _capsule(
            parent,
            [0, 0, 0.0],
            [0, 0, 0.1],
            LINK_RADII["base"],
            f"{arm}_base_col",
            contype=ct,
            conaffinity=ca,
            group=arm_group,
            rgba=[0.2, 0.3, 0.8, 1],
        )
        names = []
        for i, j in enumerate(MA1400_JOINTS):
            child = parent.add_body(name=f"{arm}_link_{j.name}", pos=j.xyz, quat=_quat(rpy_matrix(*j.rpy)))
            if movable:
                child.add_joint(
                    name=f"{arm}_joint_{j.name}",
                    type=mujoco.mjtJoint.mjJNT_HINGE,
                    axis=[0, 0, 1],
                    range=[j.lower, j.upper],
                    limited=mujoco.mjtLimited.mjLIMITED_TRUE,
                )
                names.append(f"{arm}_joint_{j.name}")
            else:
                child.quat = _quat(rpy_matrix(*j.rpy) @ rpy_matrix(0, 0, float(HOME[i])))
            nxt = MA1400_JOINTS[i + 1].xyz if i + 1 < len(MA1400_JOINTS) else (0.0, 0.0, cell.tool_flange)
            _capsule(
                child,
                [0, 0, 0],
                nxt,
                LINK_RADII[j.name],
                f"{arm}_{j.name}_col",
                contype=ct,
                conaffinity=ca,
                group=arm_group,
                rgba=[0.2, 0.3, 0.8, 1],
            )
            parent = child
        # tool: flange, gripper (yawed), TCP site; the collision box stops 5 cm short of the TCP
        # so that a grasp on the table is not a collision
        flange = parent.add_body(name=f"{arm}_flange", pos=[0, 0, cell.tool_flange])
        grip = flange.add_body(
            name=f"{arm}_gripper",
            pos=[0, 0, cell.tool_gripper],
            quat=_quat(rpy_matrix(0, 0, cell.tool_gripper_yaw)),
        )
        bx, by, bz = cell.gripper_box
        grip.add_geom(
            name=f"{arm}_gripper_col",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[bx / 2, by / 2, (cell.tool_tip - 0.05) / 2],
            pos=[0, 0, (cell.tool_tip - 0.05) / 2],
            contype=ct,
            conaffinity=ca,
            group=arm_group,
            rgba=[0.7, 0.7, 0.7, 1],
        )
        grip.add_site(name=f"{arm}_tcp", pos=[0, 0, cell.tool_tip])
        out["tcp_sites"][arm] = f"{arm}_tcp"
        out["joints"][arm] = names
    return out

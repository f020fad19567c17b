"""MuJoCo cloth scenes of the CloPeMa cell, built with ``mujoco.MjSpec``.

A scene is the front table, the turntable and two MA1400 arms (from the one cell table in
:mod:`jaxcloth.policy.cell`; here fixed at their home pose, visual only, hidden from the
simulated sensors), a top camera looking straight down at the table (the ideal sensor's), the
Xtion's camera where an arm holds it (:func:`xtion_camera_pose`), the two cameras of the stereo
head, two mocap grippers and the garment as a flex.

**Grasping.** Each gripper is a mocap body with one ``connect`` equality to a garment vertex,
inactive at start. Which vertex is grasped is only known at run time, so the equality's second
body (``eq_obj2id``) is set per world when a grasp starts (the native batch gives every
simulation its own copy of that field); the equality's anchor offset is zeroed after compiling
(otherwise MuJoCo keeps the initial offset between the bodies). A grasp moves the mocap onto the
vertex and activates the equality; a release deactivates it. Two equalities (not one per vertex)
keep the model small, so inactive grasps cost nothing.

**Physics** (DESIGN §3): 5 ms Euler steps, CG solver, plastic
bending (``yield``) so wrinkles stay, no elasticity damping (it destabilises Euler),
self-collision optional (``selfcollide="auto"`` for crumpled starts). **No air drag** by
default, unlike DESIGN §3's 4 s⁻¹: ``air_drag`` (damping ``air_drag`` × vertex mass on each
vertex's slide joints) at 4 s⁻¹ makes episodes go unstable (the simulator's vertex-speed limit
fails them); ``experiments/air_drag.py`` measures it.

**Table contact** (``table_contact``). By default (``"vertex"``) each cloth vertex carries a sphere
of the flex radius that touches the table, and the flex's own collision is kept for cloth–cloth
contact only (``contype``/``conaffinity`` bit 2, which the table does not carry). MuJoCo's
element contact (``"element"``) collides every triangle with the table box and makes 2–4 contacts
per triangle, so the constraint solver does several times the rows of the vertex spheres' and a
step costs more (``experiments/bench_sim.py`` measures it). Both rest the cloth at the same height
(table top + flex radius) with the same friction; they differ only where the table's edge passes between two
vertices (2 cm apart on a 25 × 25 towel), which the vertex spheres let through.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from envs.garments import GarmentMesh, GarmentSpec, garment, garment_mesh
from jaxcloth.policy.cell import CELL, CellSpec, add_cell, rpy_matrix, turntable_transform

__all__ = [
    "SceneConfig",
    "Scene",
    "TABLE_CONTACTS",
    "build_scene",
    "xtion_intrinsics",
    "xtion_camera_pose",
    "stereo_camera_poses",
]

#: the ways the cloth can touch the table (``SceneConfig.table_contact``)
TABLE_CONTACTS = ("vertex", "element")


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """Everything that defines a cloth scene (SI units). ``default_config()`` of each registered
    scene returns one; ``dataclasses.replace`` makes variants.

    Attributes:
      garment: registered garment name (``envs.garments.GARMENTS``).
      resolution: the garment has about ``resolution²`` vertices (25: a 25 × 25 towel).
      mesh_diagonal: how the mesh's squares are split into triangles
        (:func:`envs.garments.garment_mesh`: "alternate", "rising" or "falling").
      selfcollide: cloth–cloth contact ("none" or "auto"; DESIGN §3: "auto" for crumpled starts).
      table_contact: how the cloth touches the table: "vertex" (a sphere of the flex radius at
        each vertex, the default) or "element" (MuJoCo's flex-element contact, costlier per
        step; see the module docstring).
      plasticity: plastic bending on (keeps wrinkles); off for MJX parity tests.
      timestep, iterations: solver settings (DESIGN §3: 5 ms, 50 CG iterations).
      air_drag: vertex damping per unit mass, 1/s (DESIGN §3 suggests 4; 0 here, see the
        module docstring).
      garment_pos: ``(x, y)`` of the garment's centre on the table, m. Default (None): up to
        0.1 m from the table's centre towards the robot, as far as the garment still lies 2 cm
        inside the table's near edge; the table's far quarter is beyond an MA1400's reach from
        the cell's mounts (the planner's IK fails there).
      garment_yaw: rotation of the garment on the table, rad.
      camera_size: ``(height, width)`` of the Xtion's and the top camera's images, pixels
        (Xtion: 480 × 640).
      camera_fovy: their vertical field of view, degrees (Xtion Pro: 45°).
      stereo_scale: the stereo cameras render at the real head's resolution times this (default:
        the smallest scale whose depth beats the Xtion model's on crumpled towels and stays
        mostly valid, chosen with experiments/sensor_depth_quality.py).
      texture_seed: seed of the garment's procedural fabric texture.
      cell: the cell table.
    """

    garment: str = "towel"
    resolution: int = 25
    mesh_diagonal: str = "alternate"
    selfcollide: str = "none"
    table_contact: str = "vertex"
    plasticity: bool = True
    timestep: float = 0.005
    iterations: int = 50
    air_drag: float = 0.0
    garment_pos: tuple[float, float] | None = None
    garment_yaw: float = 0.0
    camera_size: tuple[int, int] = (480, 640)
    camera_fovy: float = 45.0
    stereo_scale: float = 0.5
    texture_seed: int = 0
    cell: CellSpec = CELL


@dataclasses.dataclass
class Scene:
    """A compiled cloth scene and the indices a simulator needs.

    Attributes:
      config: the :class:`SceneConfig`.
      spec: the ``mujoco.MjSpec`` it was compiled from.
      model: the ``mujoco.MjModel``.
      mesh: the garment's :class:`GarmentMesh` (flat, garment frame).
      garment_spec: its :class:`GarmentSpec`.
      vertex_bodies: ``(V,)`` body id of each garment vertex.
      vertex_qpos: ``(V, 3)`` qpos addresses of each vertex's x, y, z slide joints.
      vertex_dof: ``(V, 3)`` dof addresses.
      flat_positions: ``(V, 3)`` world positions of the garment lying flat, m.
      grip_mocap: ``(2,)`` mocap ids of the grippers (0: right arm r1, 1: left arm r2).
      grip_eq: ``(2,)`` equality ids of the grasp connects.
      table_z: world z of the table top, m.
      rest_z: z of a resting vertex (table top + flex radius), m.
    """

    config: SceneConfig
    spec: mujoco.MjSpec
    model: mujoco.MjModel
    mesh: GarmentMesh
    garment_spec: GarmentSpec
    vertex_bodies: np.ndarray
    vertex_qpos: np.ndarray
    vertex_dof: np.ndarray
    flat_positions: np.ndarray
    grip_mocap: np.ndarray
    grip_eq: np.ndarray
    table_z: float
    rest_z: float

    @property
    def nvert(self) -> int:
        return len(self.vertex_bodies)


FLEX_RADIUS = 0.004
#: torsional and rolling friction, and solref, of the cloth's contacts (flex and vertex spheres)
_SPIN_ROLL_FRICTION = (0.005, 0.0001)
_CONTACT_SOLREF = (0.01, 1.0)


def _table_texture(seed: int, size: int = 256) -> np.ndarray:
    """A low-contrast wood-grain texture for the table top (RGB uint8, seeded): brown, one
    colour family (a table GMM fits it), with enough grain for stereo matching."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size].astype(float)
    noise = rng.normal(size=(size, size))
    for _ in range(3):
        noise = (noise + np.roll(noise, 1, 1) + np.roll(noise, -1, 1) + np.roll(noise, 2, 0)) / 4
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (y + 6 * noise) / 11.0)
    noise = (noise - noise.min()) / (noise.max() - noise.min())
    base = np.array([0.55, 0.45, 0.35])
    img = base[None, None] * (0.8 + 0.15 * grain[..., None] + 0.2 * noise[..., None])
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def _fabric_texture(seed: int, size: int = 256) -> np.ndarray:
    """A procedural woven-fabric texture (RGB uint8, seeded): weave stripes plus band-limited
    noise, so that stereo matching finds texture everywhere."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size].astype(float)
    weave = 0.5 + 0.25 * np.sin(2 * np.pi * x / 6.0) * np.sin(2 * np.pi * y / 6.0)
    noise = rng.normal(size=(size, size))
    for _ in range(2):
        noise = (
            noise
            + np.roll(noise, 1, 0)
            + np.roll(noise, 1, 1)
            + np.roll(noise, -1, 0)
            + np.roll(noise, -1, 1)
        ) / 5
    noise = (noise - noise.min()) / (noise.max() - noise.min())
    base = np.array([0.25, 0.45, 0.75])
    img = base[None, None] * (0.55 + 0.3 * weave[..., None] + 0.4 * noise[..., None])
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def xtion_intrinsics(config: SceneConfig) -> np.ndarray:
    """Pinhole ``K`` (3, 3) of the Xtion's (and the top) camera, pixels."""
    h, w = config.camera_size
    f = (h / 2) / math.tan(math.radians(config.camera_fovy) / 2)
    return np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])


def xtion_camera_pose(cell: CellSpec = CELL) -> np.ndarray:
    """World pose ``(4, 4)`` (OpenCV axes: x right, y down, z forward) of the Xtion an arm holds
    (:class:`~jaxcloth.policy.cell.CellSpec`'s ``xtion_range`` and ``xtion_tilt``): aimed at the
    table centre from ``xtion_range`` m, its optical axis tilted ``xtion_tilt`` rad from the
    vertical towards the robot (world +y at turntable 0), image x along world +x as the top
    camera's."""
    target = np.array([cell.table_centre[0], cell.table_centre[1], cell.table_top])
    back = np.array([0.0, math.sin(cell.xtion_tilt), math.cos(cell.xtion_tilt)])
    fwd = -back
    right = np.array([1.0, 0.0, 0.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([right, np.cross(fwd, right), fwd], 1)
    T[:3, 3] = target + cell.xtion_range * back
    return T


def stereo_camera_poses(cell: CellSpec = CELL) -> tuple[np.ndarray, np.ndarray]:
    """World poses ``(4, 4)`` (OpenCV axes: x right, y down, z forward) of the left and right
    stereo cameras: on the head (turntable frame position), ``baseline`` apart, each turned
    inwards by half the vergence, both aimed at the table centre."""
    tt = turntable_transform(cell)
    head = tt[:3, :3] @ np.asarray(cell.stereo_head) + tt[:3, 3]
    target = np.array([cell.table_centre[0], cell.table_centre[1], cell.table_top])
    fwd = target - head
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    poses = []
    for side in (-1.0, 1.0):  # left, right
        centre = head + side * cell.stereo_baseline / 2 * right
        # turn towards the other camera by half the vergence (the optical axes converge)
        ang = -side * cell.stereo_vergence / 2
        R0 = np.stack([right, down, fwd], 1)
        Ry = rpy_matrix(0.0, ang, 0.0)
        T = np.eye(4)
        T[:3, :3] = R0 @ Ry
        T[:3, 3] = centre
        poses.append(T)
    return poses[0], poses[1]


def _cv_to_mj(R_cv: np.ndarray) -> np.ndarray:
    """MuJoCo camera frame (looking along −z, y up) from an OpenCV one (z forward, y down)."""
    return R_cv @ np.diag([1.0, -1.0, -1.0])


def _quat(R):
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, float).reshape(-1))
    return q


def _garment_position(cell: CellSpec, flat: np.ndarray) -> tuple[float, float]:
    """The table centre moved towards the robot by up to 0.1 m, as far as the garment's extent
    leaves 2 cm to the table's near edge."""
    cx, cy = cell.table_centre
    extent = flat[:, 1].max() - flat[:, 1].min()
    shift = min(0.1, max(0.0, (cell.table_size[1] - extent) / 2 - 0.02))
    # the robot (turntable axis) is at the origin: towards it along y
    return (float(cx), float(cy + math.copysign(shift, -cy)))


def build_scene(config: SceneConfig | None = None) -> Scene:
    """Compile the cloth scene described by ``config``."""
    config = config or SceneConfig()
    gspec = garment(config.garment)
    mesh = garment_mesh(gspec, config.resolution, config.mesh_diagonal)
    cell = config.cell
    top = cell.table_top
    rest_z = top + FLEX_RADIUS
    c, s = math.cos(config.garment_yaw), math.sin(config.garment_yaw)
    flat = mesh.vertices @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]])
    if config.garment_pos is None:
        config = dataclasses.replace(config, garment_pos=_garment_position(cell, flat))
    flat = flat + np.array([config.garment_pos[0], config.garment_pos[1], rest_z + 0.0005])
    if config.selfcollide not in ("none", "auto"):
        raise ValueError(f"selfcollide must be 'none' or 'auto', got {config.selfcollide!r}")
    if config.table_contact not in TABLE_CONTACTS:
        raise ValueError(f"table_contact must be one of {TABLE_CONTACTS}, got {config.table_contact!r}")
    vertex_contact = config.table_contact == "vertex"
    # vertex contact: the flex collides only with itself (bit 2, which no other geom carries)
    flex_bits = 'contype="2" conaffinity="2"' if vertex_contact else ""
    spin_roll = " ".join(str(v) for v in _SPIN_ROLL_FRICTION)
    solref = " ".join(str(v) for v in _CONTACT_SOLREF)
    yield_attr = f'yield="0 {gspec.yield_strain}"' if config.plasticity else ""
    point = " ".join(f"{v:.6f}" for v in flat.ravel())
    element = " ".join(str(i) for i in mesh.triangles.ravel())
    tex = " ".join(f"{v:.5f}" for v in mesh.texcoord.ravel())
    xml = f"""
<mujoco model="clopema_{config.garment}">
  <compiler autolimits="true"/>
  <option timestep="{config.timestep}" integrator="Euler" solver="CG" iterations="{config.iterations}"
          tolerance="1e-6" cone="pyramidal"/>
  <size memory="64M"/>
  <visual><global offwidth="1280" offheight="960"/><quality shadowsize="0"/></visual>
  <asset>
    <material name="fabric" texture="fabric" texrepeat="1 1" specular="0.1" shininess="0.1"/>
    <material name="tabletop" texture="tabletop" texrepeat="4 4" texuniform="true" specular="0.05"/>
  </asset>
  <worldbody>
    <light pos="{config.garment_pos[0]} {config.garment_pos[1]} 2.5" dir="0 0 -1" directional="true"/>
    <body name="grip_r1" mocap="true" pos="{config.garment_pos[0] - 0.3} {config.garment_pos[1]} {top + 0.4}">
      <geom type="sphere" size="0.01" contype="0" conaffinity="0" group="3" rgba="1 0 0 1"/>
    </body>
    <body name="grip_r2" mocap="true" pos="{config.garment_pos[0] + 0.3} {config.garment_pos[1]} {top + 0.4}">
      <geom type="sphere" size="0.01" contype="0" conaffinity="0" group="3" rgba="0 1 0 1"/>
    </body>
    <flexcomp name="cloth" type="direct" dim="2" point="{point}" element="{element}" texcoord="{tex}"
              radius="{FLEX_RADIUS}" mass="{gspec.mass}" material="fabric">
      <edge equality="true" solref="0.01 1" solimp="0.95 0.99 0.001 0.5 2"/>
      <elasticity young="{gspec.young}" poisson="0.2" thickness="{gspec.thickness}" elastic2d="bend"
                  damping="0" {yield_attr}/>
      <contact condim="3" friction="{gspec.friction} {spin_roll}" selfcollide="{config.selfcollide}"
               solref="{solref}" {flex_bits}/>
    </flexcomp>
  </worldbody>
  <equality>
    <connect name="grasp_r1" body1="grip_r1" body2="cloth_0" anchor="0 0 0" active="false"
             solimp="0.99 0.999 0.001 0.5 2"/>
    <connect name="grasp_r2" body1="grip_r2" body2="cloth_0" anchor="0 0 0" active="false"
             solimp="0.99 0.999 0.001 0.5 2"/>
  </equality>
</mujoco>"""
    spec = mujoco.MjSpec.from_string(xml)
    for name, texture in (
        ("fabric", _fabric_texture(config.texture_seed)),
        ("tabletop", _table_texture(config.texture_seed + 1)),
    ):
        spec.add_texture(
            name=name,
            type=mujoco.mjtTexture.mjTEXTURE_2D,
            width=texture.shape[1],
            height=texture.shape[0],
            nchannel=3,
            data=texture.ravel().tolist(),
        )
    add_cell(spec, cell, movable=False, collide=False)
    if vertex_contact:
        # contype 1 meets the table (conaffinity 1); conaffinity 0: never each other or the flex
        for i in range(len(mesh.vertices)):
            spec.body(f"cloth_{i}").add_geom(
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[FLEX_RADIUS, 0, 0],
                contype=1,
                conaffinity=0,
                condim=3,
                friction=[gspec.friction, *_SPIN_ROLL_FRICTION],
                solref=list(_CONTACT_SOLREF),
                mass=0.0,
                group=3,
            )
    spec.geom("table").material = "tabletop"
    # cameras: the top one straight above the table centre (the ideal sensor's), the Xtion where
    # an arm holds it, the stereo head's two
    cx, cy = config.garment_pos
    spec.worldbody.add_camera(
        name="top",
        pos=[cell.table_centre[0], cell.table_centre[1], top + cell.top_camera_height],
        quat=[1, 0, 0, 0],
        fovy=config.camera_fovy,
    )
    T = xtion_camera_pose(cell)
    spec.worldbody.add_camera(
        name="xtion", pos=T[:3, 3], quat=_quat(_cv_to_mj(T[:3, :3])), fovy=config.camera_fovy
    )
    left, right = stereo_camera_poses(cell)
    fovy_stereo = 2 * math.degrees(math.atan((cell.stereo_resolution[1] / 2) / cell.stereo_focal_px))
    for name, T in (("stereo_left", left), ("stereo_right", right)):
        spec.worldbody.add_camera(name=name, pos=T[:3, 3], quat=_quat(_cv_to_mj(T[:3, :3])), fovy=fovy_stereo)
    # the off-screen buffer holds the stereo head's images at this scale (at least 1280 x 960)
    offscreen = spec.visual.global_
    sw, sh = (int(round(r * config.stereo_scale)) for r in cell.stereo_resolution)
    offscreen.offwidth, offscreen.offheight = max(offscreen.offwidth, sw), max(offscreen.offheight, sh)
    model = spec.compile()

    vertex_bodies = np.array([model.body(f"cloth_{i}").id for i in range(len(mesh.vertices))])
    jnt = np.array([model.body_jntadr[b] for b in vertex_bodies])
    if np.any(model.body_jntnum[vertex_bodies] != 3):
        raise RuntimeError("expected three slide joints per cloth vertex (flex dof='full')")
    vertex_qpos = np.stack([model.jnt_qposadr[jnt + k] for k in range(3)], -1)
    vertex_dof = np.stack([model.jnt_dofadr[jnt + k] for k in range(3)], -1)
    # air drag: damping per vertex dof = air_drag × vertex mass
    vmass = model.body_mass[vertex_bodies]
    for k in range(3):
        model.dof_damping[vertex_dof[:, k]] = config.air_drag * vmass
    grip_eq = np.array([model.equality("grasp_r1").id, model.equality("grasp_r2").id])
    model.eq_data[grip_eq, :6] = 0.0
    grip_mocap = np.array(
        [model.body_mocapid[model.body("grip_r1").id], model.body_mocapid[model.body("grip_r2").id]]
    )
    # qpos of a flexcomp vertex is its offset from the body's reference position
    return Scene(
        config=config,
        spec=spec,
        model=model,
        mesh=mesh,
        garment_spec=gspec,
        vertex_bodies=vertex_bodies,
        vertex_qpos=vertex_qpos,
        vertex_dof=vertex_dof,
        flat_positions=flat,
        grip_mocap=grip_mocap,
        grip_eq=grip_eq,
        table_z=top,
        rest_z=rest_z,
    )

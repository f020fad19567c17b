"""The seven poses of a primitive flattening action (paper §V-B, Fig. "seven poses").

plan → touch-table → grasping → pulling → put-on-table → free-garment → leave-table.

* plan, touch-table and grasping lie in one vertical plane through the grasp point along the
  grasping direction ``g`` (the inward normal of the garment contour): the gripper comes down
  behind the edge, touches the table just outside the garment and slides under its edge;
* grasping, pulling, put-on-table, free-garment and leave-table lie in the vertical plane along
  the pulling direction ``f``: the garment is pulled ``distance`` along ``f`` while lifted by
  ``lift``, put back on the table, freed by backing off, and the gripper leaves upwards.

The gripper is open at plan, closes at grasping, and opens again at put-on-table. Its approach
axis (tool z) is tilted ``tilt`` below horizontal along ``g`` (the gripper's orientation relative
to the table, a parameter as in the paper's figure) and its jaws close across ``g``.

Poses are ``(…, 7, 4, 4)`` world transforms of the tool centre point (tool z = approach axis).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["PoseParams", "POSE_NAMES", "GRIPPER_CLOSED", "seven_poses", "grasp_poses", "tool_rotation"]

POSE_NAMES = ("plan", "touch_table", "grasping", "pulling", "put_on_table", "free_garment", "leave_table")
#: gripper state after reaching each pose: False open, True closed
GRIPPER_CLOSED = np.array([False, False, True, True, False, False, False])


@dataclasses.dataclass(frozen=True)
class PoseParams:
    """Geometry of the seven poses (metres, radians).

    Attributes:
      tilt: tool axis below horizontal along the grasping direction (45°: CloPeMa's flattening
        posture in the paper's figure, approximately).
      plan_back, plan_up: the plan pose is this far behind the grasp point and above the table.
      touch_back: the touch-table pose is this far behind the grasp point, on the table.
      grasp_in: the grasping pose slides this far under the garment edge.
      lift: height of the pulled edge above the table.
      free_back: after putting down, back off this far against the pull.
      leave_up: the leave-table pose rises this far.
      clearance: TCP height above the table surface when touching it.
    """

    tilt: float = math.radians(45.0)
    plan_back: float = 0.12
    plan_up: float = 0.15
    touch_back: float = 0.04
    grasp_in: float = 0.01
    lift: float = 0.03
    free_back: float = 0.03
    leave_up: float = 0.15
    clearance: float = 0.005


def tool_rotation(approach_xy: np.ndarray, tilt: float) -> np.ndarray:
    """Rotation(s) ``(…, 3, 3)`` whose z axis points along the horizontal unit direction(s)
    ``approach_xy`` (…, 3) tilted ``tilt`` downwards, x across it (the jaw axis), y = z × x."""
    a = np.asarray(approach_xy, float)
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    down = np.zeros_like(a)
    down[..., 2] = -1.0
    z = math.cos(tilt) * a + math.sin(tilt) * down
    x = np.cross(np.broadcast_to([0.0, 0.0, 1.0], a.shape), a)  # horizontal, across the approach
    x /= np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
    y = np.cross(z, x)
    return np.stack([x, y, z], -1)


def _pose(p, R):
    T = np.zeros(p.shape[:-1] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def seven_poses(
    grasp_point, grasp_direction, pull_direction, distance, table_z: float, params: PoseParams = PoseParams()
) -> np.ndarray:
    """The seven TCP poses of one flattening action per arm.

    Args:
      grasp_point: ``(…, 3)`` grasp point on the garment edge, world, m.
      grasp_direction: ``(…, 3)`` horizontal unit direction into the garment.
      pull_direction: ``(…, 3)`` horizontal unit pulling direction.
      distance: ``(…,)`` pull distance, m.
      table_z: world height of the table top, m.
      params: :class:`PoseParams`.

    Returns:
      ``(…, 7, 4, 4)`` poses (order :data:`POSE_NAMES`).
    """
    p = np.asarray(grasp_point, float)
    g = np.asarray(grasp_direction, float).copy()
    f = np.asarray(pull_direction, float).copy()
    g[..., 2] = 0.0
    f[..., 2] = 0.0
    g /= np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)
    f /= np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-12)
    d = np.asarray(distance, float)[..., None]
    up = np.array([0.0, 0.0, 1.0])
    on_table = p.copy()
    on_table[..., 2] = table_z + params.clearance
    R_grasp = tool_rotation(g, params.tilt)
    R_pull = R_grasp  # the pull is a Cartesian translation: the wrist keeps its orientation
    plan = on_table - params.plan_back * g + params.plan_up * up
    touch = on_table - params.touch_back * g
    grasping = on_table + params.grasp_in * g
    pulling = grasping + d * f + params.lift * up
    put = grasping + d * f
    free = put - params.free_back * f + 0.01 * up
    leave = free + params.leave_up * up
    pts = np.stack([plan, touch, grasping, pulling, put, free, leave], -2)
    Rs = np.stack([R_grasp, R_grasp, R_grasp, R_pull, R_pull, R_pull, R_pull], -3)
    return _pose(pts, Rs)


def grasp_poses(point, normal, rotation_axis, *, approach: float = 0.10, depth: float = 0.0) -> np.ndarray:
    """Before- and after-grasp TCP poses of grasp candidates (paper §V-A).

    Args:
      point: ``(…, 3)`` grasp point, world.
      normal: ``(…, 3)`` unit surface normal (towards the camera): the gripper comes down along
        ``−normal``.
      rotation_axis: ``(…, 3)`` unit jaw axis (perpendicular to the local candidate direction).
      approach: the before-grasp pose is this far above the point along the normal, m.
      depth: the after-grasp (grasping) pose goes this far past the point, m.

    Returns:
      ``(…, 2, 4, 4)``: before-grasp, after-grasp (grasping) poses.
    """
    n = np.asarray(normal, float)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    z = -n
    x = np.asarray(rotation_axis, float)
    x = x - np.sum(x * z, -1, keepdims=True) * z
    x /= np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
    y = np.cross(z, x)
    R = np.stack([x, y, z], -1)
    p = np.asarray(point, float)
    return np.stack([_pose(p + approach * n, R), _pose(p - depth * n, R)], -3)

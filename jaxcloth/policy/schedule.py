"""Schedules: what a planned action asks of the grippers, as waypoints with timings and events.

A :class:`Schedule` is the interface between the policy, which decides, and whatever executes
(the simulator in :mod:`envs.actuation`, or a robot): for every world and both grippers a list of
Cartesian waypoints (metres, world frame), the time each segment takes, and the waypoint after
which each gripper closes (grasps) and opens (releases).

The policy builds schedules from its poses:

* :func:`flattening_schedule`: the part of the seven poses (:data:`~jaxcloth.policy.POSE_NAMES`)
  during which the gripper touches the garment, read off :data:`~jaxcloth.policy.GRIPPER_CLOSED`:
  from the first closed pose (grasping) to the pose after it opens again (put-on-table), and the
  next one (free-garment), which backs off the released edge. The moves before it (plan,
  touch-table: the arm's approach, which leaves the cloth alone) and after it (leave-table) are
  not part of the schedule: a simulated gripper starts at the grasping pose.
* :func:`grasp_schedule`: a grasp trial's before-grasp pose, grasping pose and lift.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxcloth.policy.poses import GRIPPER_CLOSED, POSE_NAMES

__all__ = [
    "Schedule",
    "flattening_schedule",
    "grasp_schedule",
    "carry_schedule",
    "pull_schedule",
    "gripper_events",
    "MIN_PULL_TIME",
]

#: s: the shortest a pull segment takes: a pull of (nearly) zero length still lasts this long
MIN_PULL_TIME = 0.1


@dataclasses.dataclass
class Schedule:
    """Waypoints of both grippers in ``n`` worlds.

    Attributes:
      waypoints: ``(n, 2, K, 3)`` gripper positions, m (gripper 0: right arm r1, 1: left arm r2);
        NaN: that gripper does not move.
      durations: ``(n, K)`` (or ``(K,)``, the same for every world) seconds to reach each
        waypoint from the previous one (the first from wherever the gripper is; 0 teleports it).
      grasp_at: ``(n, 2)`` index of the waypoint after which the gripper grasps (−1: never).
      release_at: ``(n, 2)`` index of the waypoint after which it releases (−1: never).
      hold_steps: simulation steps the grippers hold still after the last waypoint (a lifted
        garment hanging from the gripper, say) before any settling.
    """

    waypoints: np.ndarray
    durations: np.ndarray
    grasp_at: np.ndarray
    release_at: np.ndarray
    hold_steps: int = 0

    def __post_init__(self):
        self.waypoints = np.asarray(self.waypoints, float)
        self.durations = np.asarray(self.durations, float)
        if self.waypoints.ndim != 4 or self.waypoints.shape[1] != 2 or self.waypoints.shape[3] != 3:
            raise ValueError(f"waypoints must be (n, 2, K, 3), got {self.waypoints.shape}")
        n, _, k, _ = self.waypoints.shape
        if self.durations.shape not in ((k,), (n, k)):
            raise ValueError(
                f"durations must be (K,) = ({k},) or (n, K) = ({n}, {k}), got {self.durations.shape}"
            )
        self.durations = np.broadcast_to(self.durations, (n, k)).copy()
        if np.any(self.durations < 0):
            raise ValueError("durations must be >= 0 seconds")
        self.grasp_at = np.asarray(self.grasp_at, int).reshape(n, 2)
        self.release_at = np.asarray(self.release_at, int).reshape(n, 2)
        if int(self.hold_steps) < 0:
            raise ValueError(f"hold_steps must be >= 0, got {self.hold_steps}")
        self.hold_steps = int(self.hold_steps)

    def __len__(self) -> int:
        return self.waypoints.shape[0]


def gripper_events(closed: np.ndarray = GRIPPER_CLOSED) -> tuple[int, int]:
    """``(grasp, release)``: the indices of the pose at which the gripper closes and of the first
    pose after it at which it is open again (grasping and put-on-table for the seven poses)."""
    closed = np.asarray(closed, bool)
    if not closed.any():
        raise ValueError("the gripper never closes in this pose sequence")
    grasp = int(np.argmax(closed))
    after = ~closed[grasp:]
    if not after.any():
        raise ValueError("the gripper never opens again after it closes")
    return grasp, grasp + int(np.argmax(after))


def flattening_schedule(poses: np.ndarray, used: np.ndarray, *, speed: float, lift_time: float) -> Schedule:
    """The schedule of flattening actions planned as seven poses per arm (module docstring).

    The gripper appears at the grasping pose and closes there; the segments it moves closed (the
    pull, grasping → pulling) take ``max(MIN_PULL_TIME, |pull| / speed)``, the longer arm's pull of the
    world setting both arms' time (the arms move together); the segment at whose end it opens
    (lowering the edge onto the table) takes ``lift_time``; once open it jumps to free-garment.
    Each world has its own durations: its pull does not wait for another world's.

    Args:
      poses: ``(n, 2, 7, 4, 4)`` TCP poses of both arms (:data:`POSE_NAMES` order).
      used: ``(n, 2)`` bool, which arms act (the others stay where they are).
      speed: pull speed, m/s.
      lift_time: seconds to put the edge down.
    """
    poses = np.asarray(poses, float)
    used = np.asarray(used, bool)
    if poses.shape[1:] != (2, len(POSE_NAMES), 4, 4) or used.shape != poses.shape[:2]:
        raise ValueError(f"poses must be (n, 2, 7, 4, 4) with used (n, 2), got {poses.shape}, {used.shape}")
    grasp, release = gripper_events()
    seq = np.arange(grasp, release + 2)  # grasping ... put_on_table, free_garment
    wp = poses[:, :, seq][..., :3, 3]  # (n, 2, K, 3)
    wp = np.where(used[:, :, None, None], wp, np.nan)
    n, k = len(wp), len(seq)
    durations = np.zeros((n, k))
    closed = GRIPPER_CLOSED
    for j in range(1, k):
        a, b = seq[j - 1], seq[j]
        if closed[a] and closed[b]:  # a move with the edge held: the pull
            seg = np.nan_to_num(np.linalg.norm(wp[:, :, j] - wp[:, :, j - 1], axis=-1)).max(axis=1)
            durations[:, j] = np.maximum(MIN_PULL_TIME, seg / speed)
        elif closed[a] and b == release:  # the edge put down
            durations[:, j] = lift_time
    grasp_at = np.where(used, 0, -1)
    release_at = np.where(used, release - grasp, -1)
    return Schedule(wp, durations, grasp_at, release_at)


def pull_schedule(
    grasp_points: np.ndarray, pulls: np.ndarray, *, lift: float, speed: float, lift_time: float
) -> Schedule:
    """The schedule of a straight pull along the table: grasp at the grasp point, lift by ``lift``
    m in ``lift_time`` s, pull by the pull's xy in ``max(MIN_PULL_TIME, |pull| / speed)`` (the
    world's longer gripper's pull setting both grippers' time), lower in ``lift_time`` and release.

    Args:
      grasp_points: ``(n, 2, 3)`` grasp point per gripper, m; a NaN row: that gripper idles.
      pulls: ``(n, 2, 3)`` pull vector per gripper, m (its z is ignored).
      lift: m; speed: m/s; lift_time: s.
    """
    grasp_points = np.asarray(grasp_points, float)
    pulls = np.asarray(pulls, float).copy()
    if grasp_points.ndim != 3 or grasp_points.shape[1:] != (2, 3) or pulls.shape != grasp_points.shape:
        raise ValueError(f"grasp_points and pulls must be (n, 2, 3), got {grasp_points.shape}, {pulls.shape}")
    pulls[..., 2] = 0.0
    up = grasp_points + np.array([0, 0, lift])
    moved = up + pulls
    down = moved - np.array([0, 0, lift])
    wp = np.stack([grasp_points, up, moved, down], 2)  # (n, 2, 4, 3)
    dist = np.nan_to_num(np.linalg.norm(pulls[..., :2], axis=-1), nan=0.0).max(axis=1)  # (n,)
    durations = np.stack(
        [np.zeros_like(dist), np.full_like(dist, lift_time), np.maximum(MIN_PULL_TIME, dist / speed),
         np.full_like(dist, lift_time)],
        1,
    )  # fmt: skip
    idle = np.isnan(grasp_points[..., 0])
    return Schedule(wp, durations, np.where(idle, -1, 0), np.where(idle, -1, 3))


def carry_schedule(waypoints: np.ndarray, durations: np.ndarray) -> Schedule:
    """One gripper (the right, r1) grasps at the first waypoint, moves through the others and
    releases at the last; the other idles (a pick-and-place, or a drop when the last waypoint is
    in the air).

    Args:
      waypoints: ``(n, K, 3)`` per world, m.
      durations: ``(K,)`` or ``(n, K)`` s per segment (the first is the move to the first waypoint).
    """
    waypoints = np.asarray(waypoints, float)
    if waypoints.ndim != 3 or waypoints.shape[-1] != 3 or waypoints.shape[1] < 2:
        raise ValueError(f"waypoints must be (n, K >= 2, 3), got {waypoints.shape}")
    n, k = waypoints.shape[:2]
    wp = np.full((n, 2, k, 3), np.nan)
    wp[:, 0] = waypoints
    return Schedule(wp, np.asarray(durations, float), np.tile([0, -1], (n, 1)), np.tile([k - 1, -1], (n, 1)))


def grasp_schedule(
    poses: np.ndarray,
    arm: np.ndarray,
    *,
    lift: float,
    approach_time: float = 0.3,
    lift_time: float = 0.6,
    hold_steps: int = 0,
) -> Schedule:
    """The schedule of grasp trials: appear at the before-grasp pose, come down to the grasping
    pose in ``approach_time``, close, lift by ``lift`` m in ``lift_time``, then hold
    ``hold_steps``; the gripper stays closed (the trial judges the lifted garment).

    Args:
      poses: ``(n, 2, 4, 4)`` before-grasp and grasping TCP poses of each world's grasp.
      arm: ``(n,)`` the arm that grasps (0 right r1, 1 left r2); the other stays where it is.
      lift: m.
    """
    poses = np.asarray(poses, float)
    arm = np.asarray(arm, int)
    n = len(poses)
    before, at = poses[:, 0, :3, 3], poses[:, 1, :3, 3]
    wp = np.full((n, 2, 3, 3), np.nan)
    rows = np.arange(n)
    wp[rows, arm] = np.stack([before, at, at + np.array([0.0, 0.0, lift])], 1)
    grasp_at = -np.ones((n, 2), int)
    grasp_at[rows, arm] = 1
    return Schedule(
        wp, np.array([0.0, approach_time, lift_time]), grasp_at, -np.ones((n, 2), int), hold_steps=hold_steps
    )

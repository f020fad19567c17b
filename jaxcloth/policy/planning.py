"""Planability for the dual-arm cell: Algorithm 2 and the single-arm fallback, on the IK of
:mod:`jaxcloth.policy.ik` and the collision checks of :mod:`jaxcloth.policy.collisions`.

**"Planable"** approximates what MoveIt's planning means on the robot: a pose is planable if IK
finds a solution and the straight joint-space path from the home pose to it is collision-free at
``path_points`` (12) points (the other arm moving along its own path at the same time, or resting
at home). This is an approximation of "a collision-free path exists": it accepts no path that
would collide on the way, but may reject poses that a path planner would reach by a detour.

**Algorithm 2** (:meth:`Planner.plan_dual`): if the ideal pair of grasping directions is planable it
is taken; else every pair of offsets ``k_l, k_r ∈ [−N_E, N_E]`` (each arm's grasping direction
rotated by ``k·d_I`` about the vertical through its grasp point) is tried and the planable pair of
least error is taken. The paper's error is the product ``e_l·e_r`` with ``e = |k|``, which is zero
whenever one offset is zero (REFERENCE §2.4); our default is ``e = 1 + |k|``
(``error="paper"`` restores the original). With no planable pair the action falls back to one arm,
chosen by the pull direction (left arm for a leftward pull), trying its offsets in order of size.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from jaxcloth.policy.cell import CELL, HOME, CellSpec
from jaxcloth.policy.collisions import CollisionChecker
from jaxcloth.policy.ik import ArmIK
from jaxcloth.policy.poses import PoseParams, seven_poses

__all__ = ["Planner", "PlannerParams", "ActionPlan", "rotate_z", "select_pair", "ARMS"]

#: the cell's arms, in the planner's order: right, left
ARMS = ("r1", "r2")


def rotate_z(v: np.ndarray, angle) -> np.ndarray:
    """Rotate ``(…, 3)`` vectors by ``angle`` (rad, broadcastable) about world z."""
    v = np.asarray(v, float)
    c, s = np.cos(angle), np.sin(angle)
    x = c * v[..., 0] - s * v[..., 1]
    y = s * v[..., 0] + c * v[..., 1]
    z = np.broadcast_to(v[..., 2], x.shape)
    return np.stack([x, y, z], -1)


def select_pair(planable: np.ndarray, ks: np.ndarray, error: str = "offset"):
    """Algorithm 2's choice among direction-offset pairs.

    Args:
      planable: ``(n, m, m)`` bool, pair (right offset ``ks[i]``, left offset ``ks[j]``) planable.
      ks: ``(m,)`` integer offsets (containing 0).
      error: ``"paper"`` (``e = |k|``, product ``e_r·e_l``: zero whenever one offset is zero) or
        ``"offset"`` (``e = 1 + |k|``).

    Returns:
      ``(success (n,), i (n,), j (n,))``: the ideal pair when planable, else the planable pair of
      least error (ties: the smaller ``|k_r| + |k_l|``, then the order of the loops).
    """
    ks = np.asarray(ks)
    n, m, _ = planable.shape
    e = np.abs(ks).astype(float) if error == "paper" else 1.0 + np.abs(ks)
    err = e[:, None] * e[None, :] + 1e-6 * (np.abs(ks)[:, None] + np.abs(ks)[None, :])
    cost = np.where(planable, err[None], np.inf)
    c0 = int(np.nonzero(ks == 0)[0][0])
    ideal = planable[:, c0, c0]
    cost[ideal, c0, c0] = -1.0
    flat = cost.reshape(n, -1)
    best = np.argmin(flat, 1)
    success = np.isfinite(flat[np.arange(n), best])
    i, j = np.unravel_index(best, (m, m))
    return success, i, j


@dataclasses.dataclass(frozen=True)
class PlannerParams:
    """Algorithm 2 and IK settings.

    Attributes:
      d_interval: ``d_I``, the direction interval, rad (ours: 10°).
      n_explore: ``N_E``, explorations each way per arm (6: 13 directions per arm).
      error: ``"offset"`` (``e = 1 + |k|``, the default) or ``"paper"`` (``e = |k|``).
      path_points: collision checks along each joint path.
      other_arm: single-arm fallback: where the arm the pull direction prefers cannot reach,
        try the other arm (the paper names only the preferred arm; off reproduces that).
      restarts, iterations, limit_refinement: IK settings (:class:`ArmIK`).
      table_margin: a pull is planable only where its end, where the put-on-table pose puts the
        grasped cloth down, lies at least this far inside the front table top's edge, m (ours:
        1 cm; None: no check). A pull that ends beyond it would drag the garment over the
        edge; the paper's fifth pose puts the cloth down on the table.
      seed: IK restart seed.
      poses: :class:`PoseParams`.
    """

    d_interval: float = math.radians(10.0)
    n_explore: int = 6
    error: str = "offset"
    path_points: int = 12
    other_arm: bool = True
    restarts: int = 20
    iterations: int = 12
    limit_refinement: int = 2
    table_margin: float | None = 0.01
    seed: int = 0
    poses: PoseParams = PoseParams()


@dataclasses.dataclass
class ActionPlan:
    """Planned flattening actions for ``n`` worlds (numpy).

    Attributes:
      mode: ``(n,)`` 0 none (done or not planable), 1 single arm, 2 dual arm.
      dual_success: ``(n,)`` the dual-arm plan succeeded (the paper's "dual-arm success").
      arms: ``(n, 2)`` bool, arm used (0 right r1, 1 left r2).
      poses: ``(n, 2, 7, 4, 4)`` the seven TCP poses per arm (NaN where unused).
      q_grasp: ``(n, 2, 6)`` IK solutions at the grasping pose (NaN where unused).
      offsets: ``(n, 2)`` chosen direction offsets ``k`` (0: the ideal direction).
      grasp_directions: ``(n, 2, 3)`` the grasping directions used.
      done: ``(n,)`` the garment was already flat.
    """

    mode: np.ndarray
    dual_success: np.ndarray
    arms: np.ndarray
    poses: np.ndarray
    q_grasp: np.ndarray
    offsets: np.ndarray
    grasp_directions: np.ndarray
    done: np.ndarray


class Planner:
    """IK and collision checks for both arms, Algorithm 2 and the single-arm fallback."""

    def __init__(self, cell: CellSpec = CELL, params: PlannerParams = PlannerParams(), *, nthread: int = 2):
        if params.error not in ("offset", "paper"):
            raise ValueError(f"error must be 'offset' or 'paper', got {params.error!r}")
        self.cell = cell
        self.params = params
        self.ik = {
            a: ArmIK(
                a,
                cell,
                restarts=params.restarts,
                iterations=params.iterations,
                seed=params.seed,
                limit_refinement=params.limit_refinement,
            )
            for a in ARMS
        }
        # arm_urdf gives both arms the same chain in their mount frames (only the names differ),
        # so one solver serves both: a pose P of arm a is solved as T_mount(r1) T_mount(a)⁻¹ P by
        # the right arm's (see the module docstring); the right arm's poses go in exactly as given
        ref = self.ik[ARMS[0]]
        self._to_ref = {
            a: np.eye(4) if a == ARMS[0] else ref.T_mount @ ik.T_mount_inv for a, ik in self.ik.items()
        }
        self.collision = CollisionChecker(cell, nthread=nthread)

    def offsets(self) -> np.ndarray:
        n = self.params.n_explore
        return np.arange(-n, n + 1)

    def _error(self, k):
        k = np.abs(k).astype(float)
        return k if self.params.error == "paper" else 1.0 + k

    def poses(self, points, directions, pull, distance, angles):
        """Seven poses for every (world, offset): ``(n, m, 7, 4, 4)``."""
        g = rotate_z(directions[:, None, :], angles[None, :])
        n, m = g.shape[:2]
        return seven_poses(
            np.broadcast_to(points[:, None], (n, m, 3)),
            g,
            np.broadcast_to(pull[:, None], (n, m, 3)),
            np.broadcast_to(distance[:, None], (n, m)),
            self.cell.table_top,
            self.params.poses,
        ), g

    def reach(self, requests):
        """The arm-planning core: IK of several ``(arm, poses)`` requests in one batched solve.

        Every planner (the dual pull, :meth:`plan_single`, :func:`~jaxcloth.policy.plan_grasp`)
        goes through here, so every pose is solved the same way.

        Args:
          requests: ``[(arm, poses (..., 4, 4)), ...]``: ``arm`` an index (0 right ``r1``, 1 left
            ``r2``) or a name; world TCP poses.

        Returns:
          ``[(q (..., 6), ok (...)), ...]``, one per request: the accepted IK solution nearest
          :data:`~jaxcloth.policy.cell.HOME` (NaN where none) and whether there is one.
        """
        names = [ARMS[a] if not isinstance(a, str) else a for a, _ in requests]
        for a in names:
            if a not in self._to_ref:
                raise ValueError(f"unknown arm {a!r}: the cell has {list(ARMS)}")
        shapes = [np.shape(poses)[:-2] for _, poses in requests]
        flat = [
            self._to_ref[a] @ np.asarray(poses, float).reshape(-1, 4, 4)
            for a, (_, poses) in zip(names, requests)
        ]
        if not flat:
            return []
        q, ok, _, _ = self.ik[ARMS[0]].solve(np.concatenate(flat))
        out, start = [], 0
        for shape, f in zip(shapes, flat):
            end = start + len(f)
            out.append((q[start:end].reshape(*shape, 6), ok[start:end].reshape(shape)))
            start = end
        return out

    def alone_free(self, arm, q) -> np.ndarray:
        """``(M,)`` whether one arm's straight joint path from home to ``q`` ``(M, 6)`` is
        collision-free with the other arm resting at home (``arm`` an index or a name)."""
        a = ARMS.index(arm) if isinstance(arm, str) else int(arm)
        q = np.asarray(q, float).reshape(-1, 6)
        if not len(q):
            return np.zeros(0, bool)
        home = np.broadcast_to(HOME, q.shape)
        return self.collision.path_free(q if a == 0 else home, home if a == 0 else q, self.params.path_points)

    def plan_dual(self, points, directions, pull, distance):
        """Algorithm 2 for ``n`` worlds.

        The ideal pair is checked first for every world; only the worlds where it is not
        planable explore all offset pairs (the paper's order: the exploration runs only when the
        ideal directions fail).

        Args:
          points: ``(n, 2, 3)`` grasp points (row 0 right arm, row 1 left arm).
          directions: ``(n, 2, 3)`` ideal grasping directions.
          pull: ``(n, 3)`` pull direction; distance: ``(n,)`` pull distance.

        Returns:
          ``(success (n,), k (n, 2), q (n, 2, 6), poses (n, 2, 7, 4, 4), g (n, 2, 3))``.
        """
        points, directions = np.asarray(points, float), np.asarray(directions, float)
        pull, distance = np.asarray(pull, float), np.asarray(distance, float)
        n = len(points)
        success = np.zeros(n, bool)
        k = np.zeros((n, 2), int)
        q = np.full((n, 2, 6), np.nan)
        P = np.full((n, 2, 7, 4, 4), np.nan)
        g = np.full((n, 2, 3), np.nan)
        # 1. the ideal directions
        ideal = self._explore(points, directions, pull, distance, np.array([0]))
        ok0 = ideal[0]
        for dst, src in zip((q, P, g), ideal[2:]):
            dst[ok0] = src[ok0]
        success[ok0] = True
        # 2. Algorithm 2's exploration where the ideal pair is not planable
        rest = np.nonzero(~ok0)[0]
        if len(rest):
            ok, kk, qq, PP, gg = self._explore(
                points[rest], directions[rest], pull[rest], distance[rest], self.offsets()
            )
            w = rest[ok]
            success[w] = True
            k[w], q[w], P[w], g[w] = kk[ok], qq[ok], PP[ok], gg[ok]
        return success, k, q, P, g

    def _explore(self, points, directions, pull, distance, ks):
        """IK of every (arm, offset), path checks of every pair, and the selection."""
        angles = ks * self.params.d_interval
        n = len(points)
        per_arm = [self.poses(points[:, a], directions[:, a], pull, distance, angles) for a in (0, 1)]
        poses, gs = zip(*per_arm)
        qs, oks = zip(*self.reach([(a, P[:, :, 2]) for a, P in enumerate(poses)]))
        pair_ok = oks[0][:, :, None] & oks[1][:, None, :]  # (n, m_r, m_l)
        w, i, j = np.nonzero(pair_ok)
        free = np.zeros_like(pair_ok)
        if len(w):
            free[w, i, j] = self.collision.path_free(qs[0][w, i], qs[1][w, j], self.params.path_points)
        success, bi, bj = select_pair(pair_ok & free, ks, self.params.error)
        r = np.arange(n)
        k = np.stack([ks[bi], ks[bj]], 1)
        q = np.stack([qs[0][r, bi], qs[1][r, bj]], 1)
        P = np.stack([poses[0][r, bi], poses[1][r, bj]], 1)
        g = np.stack([gs[0][r, bi], gs[1][r, bj]], 1)
        return success, k, q, P, g

    def plan_single(self, arm_index, points, directions, pull, distance):
        """One arm per world (``arm_index`` (n,) 0/1), the other at home; least |k| first.

        Returns ``(success (n,), k (n,), q (n, 6), poses (n, 7, 4, 4), g (n, 3))``.
        """
        ks = self.offsets()
        angles = ks * self.params.d_interval
        n = len(points)
        order = np.argsort(np.abs(ks), kind="stable")
        q_out = np.full((n, 6), np.nan)
        P_out = np.full((n, 7, 4, 4), np.nan)
        g_out = np.full((n, 3), np.nan)
        k_out = np.zeros(n, int)
        success = np.zeros(n, bool)
        requests = []  # (arm index, worlds, poses, directions)
        for a in range(len(ARMS)):
            sel = np.nonzero(np.asarray(arm_index) == a)[0]
            if len(sel):
                P, g = self.poses(points[sel], directions[sel], pull[sel], distance[sel], angles)
                requests.append((a, sel, P, g))
        solved = self.reach([(a, P[:, :, 2]) for a, _, P, _ in requests])
        for (a, sel, P, g), (q, ok) in zip(requests, solved):
            free = np.zeros_like(ok)
            free[ok] = self.alone_free(a, q[ok])
            planable = ok & free
            for r, world in enumerate(sel):
                for idx in order:
                    if planable[r, idx]:
                        success[world] = True
                        k_out[world] = ks[idx]
                        q_out[world] = q[r, idx]
                        P_out[world] = P[r, idx]
                        g_out[world] = g[r, idx]
                        break
        return success, k_out, q_out, P_out, g_out

    def lands_on_table(self, points, pull, distance) -> np.ndarray:
        """``(n, k)`` whether each pull from grasp ``points`` ``(n, k, 3)`` along ``pull``
        ``(n, 3)`` by ``distance`` ``(n,)`` (world, m) ends at least ``params.table_margin``
        inside the front table top's edge (all True with no margin)."""
        points = np.asarray(points, float)
        if self.params.table_margin is None:
            return np.ones(points.shape[:2], bool)
        step = np.asarray(distance, float)[:, None, None] * np.asarray(pull, float)[:, None, :2]
        return self._inside_table(points[..., :2] + step)

    def _inside_table(self, xy) -> np.ndarray:
        """``(...)`` whether world points ``xy`` ``(..., 2)`` lie ``params.table_margin`` inside the
        front table top's edge."""
        half = np.asarray(self.cell.table_size, float) / 2 - self.params.table_margin
        return np.all(np.abs(xy - np.asarray(self.cell.table_centre, float)) <= half, axis=-1)

    def _pull_points(self, plan, arms):
        """The grasp points :meth:`plan` may use for each world's pull, as a list of ``(n, k, 3)``
        arrays (the single arm's point, ``k`` = 1, and with ``arms="dual"`` the two dual-arm
        points, ``k`` = 2), and ``(n, 3)``, ``(n,)`` the pull direction and distance."""
        n = np.atleast_1d(np.asarray(plan.done)).shape[0]
        pts = [np.asarray(plan.single_point, float).reshape(n, 1, 3)]
        if arms == "dual":
            pts.append(np.asarray(plan.dual_points, float).reshape(n, 2, 3))
        pull = np.asarray(plan.pull_direction, float).reshape(n, 3)
        return pts, pull, np.asarray(plan.distance, float).reshape(n)

    def on_table(self, plan, arms: str = "dual") -> np.ndarray:
        """``(n,)`` whether some grasp of each world's pull (the single arm's point, or both
        dual-arm points) lands on the table (:meth:`lands_on_table`)."""
        pts, pull, dist = self._pull_points(plan, arms)
        return np.any([self.lands_on_table(p, pull, dist).all(1) for p in pts], axis=0)

    def table_reach(self, plan, arms: str = "dual") -> np.ndarray:
        """``(n,)`` m: the longest pull, along each world's pull direction, whose end lies
        ``params.table_margin`` inside the table's edge from every grasp point :meth:`plan` may
        use (≤ 0 where a point already lies outside; inf with no margin)."""
        pts, pull, _ = self._pull_points(plan, arms)
        if self.params.table_margin is None:
            return np.full(len(pull), np.inf)
        p = np.concatenate(pts, 1)[..., :2]  # (n, k, 2)
        u = pull[:, None, :2]
        half = np.asarray(self.cell.table_size, float) / 2 - self.params.table_margin
        bound = np.asarray(self.cell.table_centre, float) + np.sign(u) * half
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(np.abs(u) > 1e-12, (bound - p) / u, np.inf)
        reach = np.where(self._inside_table(p), t.min(-1), -np.inf).min(-1)
        return reach * (1 - 1e-9) - 1e-9  # just inside, against rounding

    def plan(self, plan, arms: str = "dual") -> ActionPlan:
        """Plan the actions of a batch of :class:`~jaxcloth.policy.flatten.FlattenPlan` (leading
        axis = worlds): dual arm with Algorithm 2 and the single-arm fallback, or single arm.
        A pull that would end off the table (:meth:`lands_on_table`) is not planable with
        those grasp points."""
        if arms not in ("dual", "single"):
            raise ValueError(f"arms must be 'dual' or 'single', got {arms!r}")
        done = np.atleast_1d(np.asarray(plan.done))
        n = len(done)
        pull = np.asarray(plan.pull_direction, float).reshape(n, 3)
        dist = np.asarray(plan.distance, float).reshape(n)
        act = ~done
        out = ActionPlan(
            mode=np.zeros(n, int),
            dual_success=np.zeros(n, bool),
            arms=np.zeros((n, 2), bool),
            poses=np.full((n, 2, 7, 4, 4), np.nan),
            q_grasp=np.full((n, 2, 6), np.nan),
            offsets=np.zeros((n, 2), int),
            grasp_directions=np.full((n, 2, 3), np.nan),
            done=done,
        )
        todo = np.nonzero(act)[0]
        single = todo
        if arms == "dual" and len(todo):
            pts = np.asarray(plan.dual_points, float).reshape(n, 2, 3)
            both = todo[self.lands_on_table(pts[todo], pull[todo], dist[todo]).all(1)]
            ok = np.zeros(len(both), bool)
            if len(both):
                dirs = np.asarray(plan.dual_grasp_directions, float).reshape(n, 2, 3)[both]
                ok, k, q, P, g = self.plan_dual(pts[both], dirs, pull[both], dist[both])
                w = both[ok]
                out.mode[w] = 2
                out.dual_success[w] = True
                out.arms[w] = True
                out.poses[w], out.q_grasp[w] = P[ok], q[ok]
                out.offsets[w], out.grasp_directions[w] = k[ok], g[ok]
            single = np.setdiff1d(todo, both[ok])
        point = np.asarray(plan.single_point, float).reshape(n, 1, 3)
        single = single[self.lands_on_table(point[single], pull[single], dist[single])[:, 0]]
        if len(single):
            # the arm the pull direction prefers, then (where it cannot) the other one
            arm = np.asarray(plan.single_arm).reshape(n)[single].astype(int)
            pts = np.asarray(plan.single_point, float).reshape(n, 3)[single]
            dirs = np.asarray(plan.single_grasp_direction, float).reshape(n, 3)[single]
            tries = (arm, 1 - arm) if self.params.other_arm else (arm,)
            left = np.ones(len(single), bool)
            for choice in tries:
                r = np.nonzero(left)[0]
                if not len(r):
                    break
                ok, k, q, P, g = self.plan_single(
                    choice[r], pts[r], dirs[r], pull[single[r]], dist[single[r]]
                )
                for j, world in enumerate(single[r]):
                    if ok[j]:
                        a = choice[r[j]]
                        out.mode[world] = 1
                        out.arms[world, a] = True
                        out.poses[world, a], out.q_grasp[world, a] = P[j], q[j]
                        out.offsets[world, a], out.grasp_directions[world, a] = k[j], g[j]
                left[r[ok]] = False
        return out

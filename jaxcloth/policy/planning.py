"""Planability for the dual-arm cell: IK, collision checks, Algorithm 2 and the single-arm fallback.

**IK** (:class:`ArmIK`): pytorch-kinematics ``PseudoInverseIK`` on the arm's chain generated from
the cell table (:func:`~jaxcloth.policy.cell.arm_urdf`, root at the arm's mount, turntable at 0),
one torch thread, joint limits enforced, a fixed set of restart configurations (the home pose
first, then seeded uniform samples: the same problem gives the same answer). Every solution is
re-checked by forward kinematics in float64: within ``pos_tol`` (1 mm) and ``rot_tol``
(0.01 rad) and inside the limits, or it is rejected. Both arms are MA1400s with the same chain
in their mount frames, so the planner solves both arms' poses in one batched call (a left-arm
pose is moved to the pose that puts the right arm's tool in the same place relative to the
right mount). That costs less than two calls: at the 1–50 poses per arm of one planning step,
a call's time grows slowly with its size.

**Collisions** (:class:`CollisionChecker`): MuJoCo's ``mj_collision`` on a capsule/box model of the
cell built from the same table, both arms movable; arm–arm and arm–world (table, turntable) pairs
count, an arm never collides with itself (its joint limits keep it apart) and the gripper box
stops 5 cm short of the fingertip, so that touching the table to grasp is not a collision. Many
configurations are checked at once on ``mujoco.batch`` threads.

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

import mujoco
import numpy as np

from jaxcloth.policy.cell import (
    CELL,
    HOME,
    MA1400_JOINTS,
    CellSpec,
    add_cell,
    arm_urdf,
    mount_transform,
    rpy_matrix,
    tool_chain,
)
from jaxcloth.policy.poses import PoseParams, seven_poses

__all__ = ["ArmIK", "CollisionChecker", "Planner", "PlannerParams", "ActionPlan", "rotate_z", "select_pair"]

ARMS = ("r1", "r2")  # right, left


def rotate_z(v: np.ndarray, angle) -> np.ndarray:
    """Rotate ``(…, 3)`` vectors by ``angle`` (rad, broadcastable) about world z."""
    v = np.asarray(v, float)
    c, s = np.cos(angle), np.sin(angle)
    x = c * v[..., 0] - s * v[..., 1]
    y = s * v[..., 0] + c * v[..., 1]
    z = np.broadcast_to(v[..., 2], x.shape)
    return np.stack([x, y, z], -1)


def _rot_err(Ra, Rb):
    """Angle (rad) between rotation matrices ``(…, 3, 3)``."""
    tr = np.einsum("...ij,...ij->...", Ra, Rb)
    return np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0))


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


def _reach_shell(cell: CellSpec):
    """``(circle_r, circle_z, max_dist, tool)`` of the MA1400 chain in its mount frame: the L
    joint's origin sweeps a circle (radius, height) about S; the T joint's origin lies at most
    ``max_dist`` from the L origin (|L→U| + the largest |U→B| over R's angle + |B→T|); the TCP is
    ``tool`` m beyond T along the tool axis."""
    s_, l_, u_, r_, b_, t_ = MA1400_JOINTS
    circle_r = math.hypot(l_.xyz[0], l_.xyz[1])
    circle_z = s_.xyz[2] + l_.xyz[2]
    ang = np.linspace(-math.pi, math.pi, 3601)
    c, sn = np.cos(ang), np.sin(ang)
    bx, by, bz = b_.xyz
    rot_b = np.stack([c * bx - sn * by, sn * bx + c * by, np.full_like(c, bz)], 1)  # Rz(q_R) xyz_B
    u_to_b = np.linalg.norm(np.asarray(r_.xyz) + rot_b @ rpy_matrix(*r_.rpy).T, axis=1).max()
    max_dist = float(np.linalg.norm(u_.xyz) + u_to_b + np.linalg.norm(t_.xyz))
    tool = float(sum(xyz[2] for _, xyz, _ in tool_chain(cell)))
    return circle_r, circle_z, max_dist, tool


#: λ² of the IK's damped least squares where the default's step is exactly singular (m², rad²)
_FALLBACK_DAMPING = 1e-6


class ArmIK:
    """Batched numerical IK of one arm (see the module docstring).

    Args:
      arm: ``"r1"`` (right) or ``"r2"`` (left).
      cell: the cell table.
      restarts: restart configurations per problem (the home pose and seeded samples).
      iterations: IK iterations.
      seed: seed of the restart samples.
      pos_tol, rot_tol: acceptance, m and rad.
      limit_refinement: clamped refinement steps after the solve (pytorch-kinematics'
        ``num_limit_refinement_iterations``, default 10 there), which bring solutions that left
        the joint limits back inside them.

    The defaults (20 restarts, 2 refinement steps) solve what 10 refinement steps solve, on
    random configurations and on the planner's own problems, in less time
    (``experiments/bench_planning.py`` measures it).
    """

    def __init__(
        self,
        arm: str,
        cell: CellSpec = CELL,
        *,
        restarts: int = 20,
        iterations: int = 30,
        seed: int = 0,
        pos_tol: float = 1e-3,
        rot_tol: float = 1e-2,
        limit_refinement: int = 2,
    ):
        import torch

        torch.set_num_threads(1)
        import pytorch_kinematics as pk

        self._torch, self._pk = torch, pk
        self.arm = arm
        self.T_mount = mount_transform(arm, cell)
        self.T_mount_inv = np.linalg.inv(self.T_mount)
        urdf = arm_urdf(arm, cell).encode()
        self.chain = pk.build_serial_chain_from_urdf(urdf, f"{arm}_tcp").to(dtype=torch.float32)
        self.chain64 = pk.build_serial_chain_from_urdf(urdf, f"{arm}_tcp").to(dtype=torch.float64)
        self.limits = np.array([[j.lower, j.upper] for j in MA1400_JOINTS])
        rng = np.random.default_rng(seed)
        cfg = self.limits[:, 0] + (self.limits[:, 1] - self.limits[:, 0]) * rng.random((restarts, 6))
        cfg[0] = HOME
        self.retry = torch.tensor(cfg, dtype=torch.float32)
        settings = dict(
            retry_configs=self.retry,
            joint_limits=torch.tensor(self.limits, dtype=torch.float32),
            max_iterations=iterations,
            early_stopping_any_converged=True,
            pos_tolerance=pos_tol,
            rot_tolerance=rot_tol,
            enforce_joint_limits=True,
            num_limit_refinement_iterations=limit_refinement,
        )
        self.ik = pk.PseudoInverseIK(self.chain, **settings)
        # pytorch-kinematics' damped least-squares step solves (J Jᵀ + λ² + μ) x = e with LU,
        # which raises on an exactly singular matrix: a restart that has converged (μ ∝ |e|²
        # vanishes) at a singular configuration, where the default λ² = 1e-9 is below float32's
        # resolution. Such a batch is solved again with λ² = 1e-6 (0.1 % of the step length at
        # the reach's scale); every other solve is unchanged.
        self.ik_damped = pk.PseudoInverseIK(self.chain, regularlization=_FALLBACK_DAMPING, **settings)
        self.fallback_solves = 0
        self.pos_tol, self.rot_tol = pos_tol, rot_tol
        self._reach = _reach_shell(cell)

    def reachable(self, poses: np.ndarray) -> np.ndarray:
        """``(N,)`` whether world TCP poses ``(N, 4, 4)`` pass the arm's reach test: the T joint's
        origin (the TCP moved back along the tool axis by the tool length) lies within the
        longest L-to-T distance of the circle the L joint's origin sweeps about S. A necessary
        condition for any IK solution (exact for this chain, 5 mm slack), so :meth:`solve` skips
        the poses that fail it."""
        circle_r, circle_z, max_dist, tool = self._reach
        local = self.T_mount_inv @ np.asarray(poses, float).reshape(-1, 4, 4)
        t = local[:, :3, 3] - tool * local[:, :3, 2]
        d = np.hypot(np.hypot(t[:, 0], t[:, 1]) - circle_r, t[:, 2] - circle_z)
        return d <= max_dist + 5e-3

    def fk(self, q: np.ndarray) -> np.ndarray:
        """World TCP poses ``(N, 4, 4)`` of joint angles ``(N, 6)`` (float64)."""
        torch = self._torch
        T = self.chain64.forward_kinematics(torch.as_tensor(np.asarray(q, float))).get_matrix().numpy()
        return self.T_mount @ T

    def solve(self, poses: np.ndarray):
        """IK of world TCP poses ``(N, 4, 4)``.

        Returns:
          ``(q (N, 6), ok (N,) bool, pos_err (N,) m, rot_err (N,) rad)``; ``q`` is the accepted
          solution nearest the home pose (NaN where none); poses beyond reach
          (:meth:`reachable`) get ``pos_err`` inf and ``rot_err`` NaN without an IK run.
        """
        poses = np.asarray(poses, float).reshape(-1, 4, 4)
        n = len(poses)
        q = np.full((n, 6), np.nan)
        ok = np.zeros(n, bool)
        pe, re = np.full(n, np.inf), np.full(n, np.nan)
        sel = np.nonzero(self.reachable(poses))[0]  # poses beyond reach have no solution
        if len(sel):
            q[sel], ok[sel], pe[sel], re[sel] = self._solve(poses[sel])
        return q, ok, pe, re

    def _solve(self, poses):
        torch, pk = self._torch, self._pk
        n = len(poses)
        local = self.T_mount_inv @ poses
        target = pk.Transform3d(matrix=torch.tensor(local, dtype=torch.float32))
        try:
            sol = self.ik.solve(target)
        except torch.linalg.LinAlgError:  # an exactly singular step (see __init__)
            self.fallback_solves += 1
            sol = self.ik_damped.solve(target)
        cand = sol.solutions.detach().numpy().astype(float)  # (N, R, 6)
        conv = sol.converged.detach().numpy()
        r = cand.shape[1]
        T = self.fk(cand.reshape(-1, 6)).reshape(n, r, 4, 4)
        pe = np.linalg.norm(T[..., :3, 3] - poses[:, None, :3, 3], axis=-1)
        re = _rot_err(T[..., :3, :3], poses[:, None, :3, :3])
        inside = np.all((cand >= self.limits[:, 0] - 1e-6) & (cand <= self.limits[:, 1] + 1e-6), -1)
        good = conv & (pe <= self.pos_tol) & (re <= self.rot_tol) & inside
        dist = np.where(good, np.linalg.norm(cand - HOME, axis=-1), np.inf)
        best = np.argmin(dist, 1)
        ok = np.isfinite(dist[np.arange(n), best])
        q = np.where(ok[:, None], cand[np.arange(n), best], np.nan)
        return q, ok, pe[np.arange(n), best], re[np.arange(n), best]


class CollisionChecker:
    """Collision checks of both arms' configurations on the cell model (see the module docstring)."""

    def __init__(self, cell: CellSpec = CELL, *, nthread: int = 2, chunk: int = 4096):
        import mujoco.batch as mjb

        spec = mujoco.MjSpec()
        add_cell(spec, cell, movable=True, collide=True)
        self.model = spec.compile()
        self.chunk = chunk
        self.batch = mjb.Batch(self.model, nsim=chunk, nthread=nthread)
        self.qpos = self.batch.bind("qpos")
        self.ncon = self.batch.bind("ncon")
        self.data = mujoco.MjData(self.model)

    def in_collision(self, q_right: np.ndarray, q_left: np.ndarray) -> np.ndarray:
        """``(M,)`` whether the arms at ``q_right`` / ``q_left`` ``(M, 6)`` touch each other or the world."""
        q = np.concatenate([np.asarray(q_right, float), np.asarray(q_left, float)], 1)
        out = np.zeros(len(q), bool)
        for s in range(0, len(q), self.chunk):
            part = q[s : s + self.chunk]
            ids = np.arange(len(part))
            qp = self.qpos[ids]
            qp[:, :12] = part
            self.qpos[ids] = qp
            self.batch.forward(ids, stage=mujoco.mjtStage.mjSTAGE_POS)
            out[s : s + len(part)] = self.ncon[ids].reshape(-1) > 0
        return out

    def path_free(self, q_right: np.ndarray, q_left: np.ndarray, points: int = 12) -> np.ndarray:
        """``(M,)`` whether the straight joint paths from home to the given configurations (both
        arms moving together) are collision-free at ``points`` points."""
        q_right, q_left = np.asarray(q_right, float), np.asarray(q_left, float)
        t = np.linspace(0.0, 1.0, points)[:, None, None]
        qr = HOME + t * (q_right[None] - HOME)
        ql = HOME + t * (q_left[None] - HOME)
        hit = self.in_collision(qr.reshape(-1, 6), ql.reshape(-1, 6)).reshape(points, -1)
        return ~hit.any(0)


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
      seed: IK restart seed.
      poses: :class:`PoseParams`.
    """

    d_interval: float = math.radians(10.0)
    n_explore: int = 6
    error: str = "offset"
    path_points: int = 12
    other_arm: bool = True
    restarts: int = 20
    iterations: int = 30
    limit_refinement: int = 2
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

    def _poses(self, points, directions, pull, distance, angles):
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
        per_arm = [self._poses(points[:, a], directions[:, a], pull, distance, angles) for a in (0, 1)]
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
                P, g = self._poses(points[sel], directions[sel], pull[sel], distance[sel], angles)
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

    def plan(self, plan, arms: str = "dual") -> ActionPlan:
        """Plan the actions of a batch of :class:`~jaxcloth.policy.flatten.FlattenPlan` (leading
        axis = worlds): dual arm with Algorithm 2 and the single-arm fallback, or single arm."""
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
            pts = np.asarray(plan.dual_points, float).reshape(n, 2, 3)[todo]
            dirs = np.asarray(plan.dual_grasp_directions, float).reshape(n, 2, 3)[todo]
            ok, k, q, P, g = self.plan_dual(pts, dirs, pull[todo], dist[todo])
            w = todo[ok]
            out.mode[w] = 2
            out.dual_success[w] = True
            out.arms[w] = True
            out.poses[w], out.q_grasp[w], out.offsets[w], out.grasp_directions[w] = P[ok], q[ok], k[ok], g[ok]
            single = todo[~ok]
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

"""Batched numerical inverse kinematics of one MA1400 arm of the cell.

**IK** (:class:`ArmIK`): pytorch-kinematics ``PseudoInverseIK`` on the arm's chain generated from
the cell table (:func:`~jaxcloth.policy.cell.arm_urdf`, root at the arm's mount, turntable at 0),
one torch thread, joint limits enforced, a fixed set of restart configurations (the home pose
first, then seeded uniform samples). Every solution is re-checked by forward kinematics in
float64: within ``pos_tol`` (1 mm) and ``rot_tol`` (0.01 rad) and inside the limits, or it is
rejected.

**A pose's answer depends on that pose alone**, bit for bit, whatever else is solved with it.
Every restart runs the same fixed number of iterations (``iterations``); each restart keeps the
configuration at which it first converged, and the accepted one nearest the home pose is the
answer. pytorch-kinematics' early stops (a batch ends when every problem has a converged
restart, or when none improves) are off: with them, which restarts had converged when a batch
ended depended on the other poses of the batch, and a pose solved alone could get another
answer than in a batch. ``experiments/bench_planning.py`` measures how many iterations the
planner's problems need (the README gives the figures).

Both arms are MA1400s with the same chain
in their mount frames, so the planner solves both arms' poses in one batched call (a left-arm
pose is moved to the pose that puts the right arm's tool in the same place relative to the
right mount). That costs less than two calls: at the 1–50 poses per arm of one planning step,
a call's time grows slowly with its size.
"""

from __future__ import annotations

import math

import numpy as np

from jaxcloth.policy.cell import (
    CELL,
    HOME,
    MA1400_JOINTS,
    CellSpec,
    arm_urdf,
    mount_transform,
    rpy_matrix,
    tool_chain,
)

__all__ = ["ArmIK", "rotation_error", "reach_shell"]


def rotation_error(Ra, Rb):
    """Angle (rad) between rotation matrices ``(…, 3, 3)``."""
    tr = np.einsum("...ij,...ij->...", Ra, Rb)
    return np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0))


def reach_shell(cell: CellSpec):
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
      iterations: IK iterations, every restart of every pose (no early stop: the module
        docstring).
      seed: seed of the restart samples.
      pos_tol, rot_tol: acceptance, m and rad.
      limit_refinement: clamped refinement steps after the solve (pytorch-kinematics'
        ``num_limit_refinement_iterations``, default 10 there), which bring solutions that left
        the joint limits back inside them.

    The default restarts and refinement steps were chosen with ``experiments/bench_planning.py``
    (its figures are in the README).
    """

    def __init__(
        self,
        arm: str,
        cell: CellSpec = CELL,
        *,
        restarts: int = 20,
        iterations: int = 12,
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
            early_stopping_any_converged=False,  # no early stop: a pose's answer is its own
            early_stopping_no_improvement=None,
            pos_tolerance=pos_tol,
            rot_tolerance=rot_tol,
            enforce_joint_limits=True,
            num_limit_refinement_iterations=limit_refinement,
        )
        self.ik = pk.PseudoInverseIK(self.chain, **settings)
        # pytorch-kinematics' damped least-squares step solves (J Jᵀ + λ² + μ) x = e with LU,
        # which raises on an exactly singular matrix: a restart that has converged (μ ∝ |e|²
        # vanishes) at a singular configuration, where the default λ² = 1e-9 is below float32's
        # resolution. Such a batch is split in halves until each pose that raises is alone, and
        # that pose alone is solved with λ² = 1e-6 (0.1 % of the step length at the reach's
        # scale): every other pose keeps its own answer.
        self.ik_damped = pk.PseudoInverseIK(self.chain, regularlization=_FALLBACK_DAMPING, **settings)
        self.fallback_solves = 0
        self.pos_tol, self.rot_tol = pos_tol, rot_tol
        #: ``(circle_r, circle_z, max_dist, tool)``: the chain's reach (:func:`reach_shell`)
        self.shell = reach_shell(cell)

    def reachable(self, poses: np.ndarray) -> np.ndarray:
        """``(N,)`` whether world TCP poses ``(N, 4, 4)`` pass the arm's reach test: the T joint's
        origin (the TCP moved back along the tool axis by the tool length) lies within the
        longest L-to-T distance of the circle the L joint's origin sweeps about S. A necessary
        condition for any IK solution (exact for this chain, 5 mm slack), so :meth:`solve` skips
        the poses that fail it."""
        circle_r, circle_z, max_dist, tool = self.shell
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
        torch = self._torch
        n = len(poses)
        local = self.T_mount_inv @ poses
        cand, conv = self._candidates(torch.tensor(local, dtype=torch.float32))
        r = cand.shape[1]
        T = self.fk(cand.reshape(-1, 6)).reshape(n, r, 4, 4)
        pe = np.linalg.norm(T[..., :3, 3] - poses[:, None, :3, 3], axis=-1)
        re = rotation_error(T[..., :3, :3], poses[:, None, :3, :3])
        inside = np.all((cand >= self.limits[:, 0] - 1e-6) & (cand <= self.limits[:, 1] + 1e-6), -1)
        good = conv & (pe <= self.pos_tol) & (re <= self.rot_tol) & inside
        dist = np.where(good, np.linalg.norm(cand - HOME, axis=-1), np.inf)
        best = np.argmin(dist, 1)
        ok = np.isfinite(dist[np.arange(n), best])
        q = np.where(ok[:, None], cand[np.arange(n), best], np.nan)
        return q, ok, pe[np.arange(n), best], re[np.arange(n), best]

    def _candidates(self, local):
        """``(solutions (N, R, 6), converged (N, R))`` of mount-frame poses ``local`` (N, 4, 4)
        (a float32 tensor): every restart's result (see ``__init__`` for the singular steps)."""
        torch, pk = self._torch, self._pk
        try:
            sol = self.ik.solve(pk.Transform3d(matrix=local))
        except torch.linalg.LinAlgError:  # an exactly singular step (see __init__)
            if len(local) > 1:
                h = len(local) // 2
                parts = [self._candidates(local[:h]), self._candidates(local[h:])]
                return tuple(np.concatenate(x) for x in zip(*parts))
            self.fallback_solves += 1
            sol = self.ik_damped.solve(pk.Transform3d(matrix=local))
        return sol.solutions.detach().numpy().astype(float), sol.converged.detach().numpy()

"""Collision checks of both arms of the cell on a MuJoCo capsule/box model.

**Collisions** (:class:`CollisionChecker`): MuJoCo's ``mj_collision`` on a capsule/box model of the
cell built from the same table, both arms movable; arm–arm and arm–world (table, turntable) pairs
count, an arm never collides with itself (its joint limits keep it apart) and the gripper box
stops 5 cm short of the fingertip, so that touching the table to grasp is not a collision. Many
configurations are checked at once on ``mujoco.batch`` threads.
"""

from __future__ import annotations

import mujoco
import numpy as np

from jaxcloth.policy.cell import CELL, HOME, CellSpec, add_cell

__all__ = ["CollisionChecker"]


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

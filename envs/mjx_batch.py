"""The MJX backend of the batched simulator (``impl="warp"``, the worlds under ``jax.vmap``): for
GPUs and parity tests against :class:`envs.batch.NativeBatch` (see :mod:`envs.batch`)."""

from __future__ import annotations

import numpy as np

from envs.scene import Scene
from envs.simulator import BatchSimulator, world_ids

__all__ = ["MjxBatch"]


class MjxBatch(BatchSimulator):
    """MJX backend (``impl="warp"``), the worlds stepped under ``jax.vmap``.

    The worlds share one model, so a gripper holds the same vertex in every world that grasps
    with it (``eq_obj2id`` is a model field; the native backend gives each world its own). Flex
    plasticity is ignored by MJX's warp backend (DESIGN §3): compare with native runs of
    plasticity-off scenes.
    """

    def __init__(self, scene: Scene, nworld: int, *, naconmax: int | None = None, njmax: int | None = None):
        import jax
        import jax.numpy as jnp
        import warp as wp
        from mujoco import mjx

        wp.config.quiet = True
        self._init_common(scene, nworld)
        self._jax, self._jnp = jax, jnp
        m = scene.model
        self.mx = mjx.put_model(m, impl="warp")
        naconmax = naconmax or 64 * scene.nvert * nworld
        # constraint rows per world: the cloth's edge equalities, contacts (pyramidal: 4 each)
        njmax = njmax or int(m.nflexedge + 16 * scene.nvert + 64)
        d0 = mjx.make_data(m, impl="warp", naconmax=naconmax, njmax=njmax)
        self._d0 = d0
        # batch by vmapping a field replacement: the warp backend's own buffers stay unbatched
        self.data = jax.vmap(lambda q: d0.replace(qpos=q))(jnp.tile(jnp.asarray(m.qpos0)[None], (nworld, 1)))
        self.obj2id = np.array(m.eq_obj2id)
        self._step = jax.jit(jax.vmap(mjx.step, in_axes=(None, 0)))
        self.state_fields = ("qpos", "qvel", "mocap_pos", "eq_active", "held")
        self.state_sizes = (m.nq, m.nq, 3 * m.nmocap, m.neq, 2)
        self.state_size = sum(self.state_sizes)

    def _get(self, name):
        return np.asarray(getattr(self.data, name))

    def _set(self, **fields):
        self.data = self.data.replace(**{k: self._jnp.asarray(v) for k, v in fields.items()})

    def reset(self, ids=None):
        ids = world_ids(ids, self.nworld)
        m = self.model
        qpos, qvel = self._get("qpos").copy(), self._get("qvel").copy()
        mocap, eq = self._get("mocap_pos").copy(), self._get("eq_active").copy()
        qpos[ids], qvel[ids] = m.qpos0, 0.0
        mocap[ids] = m.body_pos[m.body_mocapid >= 0][np.argsort(m.body_mocapid[m.body_mocapid >= 0])]
        eq[ids] = m.eq_active0
        self._set(qpos=qpos, qvel=qvel, mocap_pos=mocap, eq_active=eq)
        self.held[ids] = -1
        self.failed[ids] = False
        self._steps[ids] = 0

    def get_state(self, ids=None):
        ids = world_ids(ids, self.nworld)
        return np.concatenate(
            [
                self._get("qpos")[ids],
                self._get("qvel")[ids],
                self._get("mocap_pos")[ids].reshape(len(ids), -1),
                self._get("eq_active")[ids].astype(float),
                self.held[ids].astype(float),
            ],
            1,
        )

    def set_state(self, states, ids=None):
        ids = world_ids(ids, self.nworld)
        m = self.model
        s = np.asarray(states, np.float64).reshape(len(ids), self.state_size)
        qpos, qvel = self._get("qpos").copy(), self._get("qvel").copy()
        mocap, eq = self._get("mocap_pos").copy(), self._get("eq_active").copy()
        o = 0
        qpos[ids] = s[:, o : o + m.nq]
        o += m.nq
        qvel[ids] = s[:, o : o + m.nq]
        o += m.nq
        mocap[ids] = s[:, o : o + 3 * m.nmocap].reshape(len(ids), m.nmocap, 3)
        o += 3 * m.nmocap
        eq[ids] = s[:, o : o + m.neq] > 0.5
        o += m.neq
        self.held[ids] = s[:, o : o + 2].astype(int)
        self._set(qpos=qpos, qvel=qvel, mocap_pos=mocap, eq_active=eq)
        self.failed[ids] = False

    def qpos_rows(self, ids=None):
        return self._get("qpos")[world_ids(ids, self.nworld)].copy()

    def vertices(self, ids=None):
        ids = world_ids(ids, self.nworld)
        return self._get("qpos")[ids][:, self._qadr] + self._body_pos

    def set_vertices(self, positions, ids=None, *, zero_velocity=True):
        ids = world_ids(ids, self.nworld)
        qpos, qvel = self._get("qpos").copy(), self._get("qvel").copy()
        q = qpos[ids]
        q[:, self._qadr] = np.asarray(positions) - self._body_pos
        qpos[ids] = q
        if zero_velocity:
            v = qvel[ids]
            v[:, self._dadr] = 0.0
            qvel[ids] = v
        self._set(qpos=qpos, qvel=qvel)

    def vertex_speeds(self, ids=None):
        ids = world_ids(ids, self.nworld)
        v = self._get("qvel")[ids][:, self._dadr]
        return np.sqrt(np.max(np.sum(v * v, -1), 1))

    def set_grippers(self, positions, ids=None):
        ids = world_ids(ids, self.nworld)
        mp = self._get("mocap_pos").copy()
        sub = mp[ids]
        sub[:, self.scene.grip_mocap] = positions
        mp[ids] = sub
        self._set(mocap_pos=mp)

    def grippers(self, ids=None):
        ids = world_ids(ids, self.nworld)
        return self._get("mocap_pos")[ids][:, self.scene.grip_mocap]

    def grasp(self, gripper, vertices, ids=None):
        ids = world_ids(ids, self.nworld)
        vertices = np.broadcast_to(np.asarray(vertices, int), ids.shape)
        eq, mid = self.scene.grip_eq[gripper], self.scene.grip_mocap[gripper]
        others = np.setdiff1d(np.nonzero(self.held[:, gripper] >= 0)[0], ids)
        wanted = set(vertices.tolist()) | set(self.held[others, gripper].tolist())
        if len(wanted) > 1:
            raise ValueError(
                f"the mjx backend shares one model across worlds: gripper {gripper} must hold the same "
                f"vertex everywhere, got {sorted(wanted)}"
            )
        self.obj2id[eq] = self.scene.vertex_bodies[vertices[0]]
        self.mx = self.mx.replace(eq_obj2id=self.obj2id.copy())
        pos = self.vertices(ids)[np.arange(len(ids)), vertices]
        mp, ea = self._get("mocap_pos").copy(), self._get("eq_active").copy()
        sub = mp[ids]
        sub[:, mid] = pos
        mp[ids] = sub
        ea[ids, eq] = True
        self._set(mocap_pos=mp, eq_active=ea)
        self.held[ids, gripper] = vertices

    def release(self, gripper, ids=None):
        ids = world_ids(ids, self.nworld)
        ea = self._get("eq_active").copy()
        ea[ids, self.scene.grip_eq[gripper]] = False
        self._set(eq_active=ea)
        self.held[ids, gripper] = -1

    def step(self, nstep=1, ids=None):
        """Steps all worlds (vmapped) and keeps the new state for ``ids`` only."""
        ids = world_ids(ids, self.nworld)
        ids = ids[~self.failed[ids]]
        if ids.size == 0 or nstep <= 0:
            return
        before = self.data
        d = before
        t0 = np.asarray(before.time)[ids]
        for _ in range(nstep):
            d = self._step(self.mx, d)
        keep = np.zeros(self.nworld, bool)
        keep[ids] = True
        k = self._jnp.asarray(keep)
        self.data = self._jax.tree.map(
            lambda new, old: (
                self._jnp.where(k.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)
                if hasattr(new, "ndim") and new.ndim >= 1 and new.shape[0] == self.nworld
                else new
            ),
            d,
            before,
        )
        self._steps[ids] += nstep
        self._check(
            ids,
            self._get("qpos")[ids],
            self._get("qvel")[ids],
            self._get("qacc")[ids],
            t0,
            self._get("time")[ids],
        )

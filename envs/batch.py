"""Batched cloth simulation behind one small interface, with two backends.

``make_simulator(scene, nworld, backend="native" | "mjx")`` returns an object with

* ``reset(ids=None)`` / ``get_state(ids=None)`` / ``set_state(states, ids=None)``: worlds back to
  the flat garment, or to saved states (``(n, state_size)`` float64 rows: the integration state's
  fields named by ``state_fields`` with ``state_sizes`` numbers each, the last two the vertices
  the grippers hold); ``steps`` ``(nworld,)`` and ``set_steps(counts, ids)``;
* ``vertices(ids=None)`` ``(n, V, 3)`` and ``vertex_speeds(ids=None)`` ``(n,)`` (max over vertices);
  ``set_vertices(positions, ids=None)``;
* ``set_grippers(positions, ids=None)`` ``(n, 2, 3)`` mocap targets; ``grasp(gripper, vertices, ids)``
  and ``release(gripper, ids)``;
* ``step(nstep=1, ids=None)``: advance the given (not failed) worlds; a world that goes unstable
  (NaN, huge velocity or acceleration, vertices escaping, MuJoCo resetting it) is flagged in
  ``failed`` and never stepped again, while the others go on;
* ``settle(max_steps, ids=None, speed=..., chunk=...)``: step until every world's cloth is at rest
  (max vertex speed below ``speed``), each world stopping on its own.

``native`` (default) is ``mujoco.batch.Batch``: many simulations of one model on MuJoCo's C thread
pool, bit-identical at any thread count. ``mjx`` is MJX with ``impl="warp"`` under ``jax.vmap``: on
a CPU it is much slower (``experiments/bench_sim.py``) and ignores flex plasticity (DESIGN §3); it
exists for GPUs and parity tests.
"""

from __future__ import annotations

import os

import mujoco
import numpy as np

from envs.scene import Scene
from envs.simulator import BatchSimulator, world_ids

__all__ = ["NativeBatch", "make_simulator"]

class NativeBatch(BatchSimulator):
    """``mujoco.batch.Batch`` backend (many MjData rows on a C thread pool)."""

    def __init__(self, scene: Scene, nworld: int, *, nthread: int | None = None):
        import mujoco.batch as mjb

        self._mjb = mjb
        self._init_common(scene, nworld)
        nthread = nthread or os.cpu_count() or 1
        self.batch = mjb.Batch(scene.model, nsim=nworld, nthread=nthread)
        b = self.batch
        self.qpos = b.bind("qpos")
        self.qvel = b.bind("qvel")
        self.qacc = b.bind("qacc")
        self.time = b.bind("time")
        self.mocap_pos = b.bind("mocap_pos")
        self.eq_active = b.bind("eq_active")
        self.eq_obj2id = b.expand("eq_obj2id")
        self._fields = (
            "qpos",
            "qvel",
            "plastic",
            "qacc_warmstart",
            "time",
            "mocap_pos",
            "mocap_quat",
            "eq_active",
        )
        self._views = {f: b.bind(f) for f in self._fields}
        self._sizes = [int(np.prod(self._views[f].shape[1:])) for f in self._fields]
        #: the state rows' layout: these MjData fields, then the two held vertex indices
        self.state_fields = self._fields + ("held",)
        self.state_sizes = tuple(self._sizes) + (2,)
        self.state_size = sum(self._sizes) + 2

    # ------------------------------------------------------------------ state
    def reset(self, ids=None):
        ids = world_ids(ids, self.nworld)
        self.batch.reset(ids)
        self.eq_active[ids] = self.model.eq_active0  # not zeros: the cloth's own edge constraint
        self.held[ids] = -1
        self.failed[ids] = False
        for w in ids:
            self.fail_reason[w] = ""
        self._steps[ids] = 0

    def get_state(self, ids=None) -> np.ndarray:
        ids = world_ids(ids, self.nworld)
        parts = [self._views[f][ids].reshape(len(ids), -1) for f in self._fields]
        return np.concatenate(parts + [self.held[ids].astype(float)], 1)

    def copy_state_into(self, batch) -> None:
        """Copy every world's MjData state fields (:attr:`state_fields` but the held vertices)
        into a ``mujoco.batch.Batch`` of a model with the same layout, so that it steps the same
        states (a raw replay)."""
        for f in self._fields:
            batch.bind(f)[:] = self._views[f]

    def set_state(self, states: np.ndarray, ids=None):
        ids = world_ids(ids, self.nworld)
        states = np.asarray(states, np.float64).reshape(len(ids), self.state_size)
        off = 0
        for f, n in zip(self._fields, self._sizes):
            view = self._views[f]
            view[ids] = states[:, off : off + n].reshape((len(ids),) + view.shape[1:])
            off += n
        held = states[:, off : off + 2].astype(int)
        self.held[ids] = held
        for g in range(2):
            has = held[:, g] >= 0
            self.eq_obj2id[ids[has], self.scene.grip_eq[g]] = self.scene.vertex_bodies[held[has, g]]
        self.failed[ids] = False
        self.batch.forward(ids)

    # ------------------------------------------------------------------ cloth
    def vertices(self, ids=None) -> np.ndarray:
        ids = world_ids(ids, self.nworld)
        return self.qpos[ids][:, self._qadr] + self._body_pos

    def set_vertices(self, positions: np.ndarray, ids=None, *, zero_velocity: bool = True):
        ids = world_ids(ids, self.nworld)
        q = self.qpos[ids]
        q[:, self._qadr] = np.asarray(positions) - self._body_pos
        self.qpos[ids] = q
        if zero_velocity:
            v = self.qvel[ids]
            v[:, self._dadr] = 0.0
            self.qvel[ids] = v
        self.batch.forward(ids)

    def vertex_speeds(self, ids=None) -> np.ndarray:
        ids = world_ids(ids, self.nworld)
        v = self.qvel[ids][:, self._dadr]
        return np.sqrt(np.max(np.sum(v * v, -1), 1))

    # ------------------------------------------------------------------ grippers
    def set_grippers(self, positions: np.ndarray, ids=None):
        ids = world_ids(ids, self.nworld)
        mp = self.mocap_pos[ids]
        mp[:, self.scene.grip_mocap] = positions
        self.mocap_pos[ids] = mp

    def grippers(self, ids=None) -> np.ndarray:
        ids = world_ids(ids, self.nworld)
        return self.mocap_pos[ids][:, self.scene.grip_mocap]

    def grasp(self, gripper: int, vertices, ids=None):
        """Gripper ``gripper`` (0: r1, 1: l/r2) takes vertex ``vertices`` (n,) in worlds ``ids``:
        the mocap moves onto the vertex and the connect equality switches on."""
        ids = world_ids(ids, self.nworld)
        vertices = np.broadcast_to(np.asarray(vertices, int), ids.shape)
        eq, mid = self.scene.grip_eq[gripper], self.scene.grip_mocap[gripper]
        self.eq_obj2id[ids, eq] = self.scene.vertex_bodies[vertices]
        pos = self.vertices(ids)[np.arange(len(ids)), vertices]
        mp = self.mocap_pos[ids]
        mp[:, mid] = pos
        self.mocap_pos[ids] = mp
        ea = self.eq_active[ids]
        ea[:, eq] = 1.0
        self.eq_active[ids] = ea
        self.held[ids, gripper] = vertices

    def release(self, gripper: int, ids=None):
        ids = world_ids(ids, self.nworld)
        ea = self.eq_active[ids]
        ea[:, self.scene.grip_eq[gripper]] = 0.0
        self.eq_active[ids] = ea
        self.held[ids, gripper] = -1

    # ------------------------------------------------------------------ stepping
    def step(self, nstep: int = 1, ids=None):
        ids = world_ids(ids, self.nworld)
        ids = ids[~self.failed[ids]]
        if ids.size == 0 or nstep <= 0:
            return
        t0 = self.time[ids].copy()
        try:
            # all worlds: let the pool schedule the whole batch (the ids path is for subsets)
            self.batch.step(None if ids.size == self.nworld else ids, nstep=nstep)
        except self._mjb.SimulationError as e:
            for w in np.atleast_1d(e.ids):
                self.failed[w] = True
                self.fail_reason[w] = f"MuJoCo error: {self.batch.error(int(w))}"
        self._steps[ids] += nstep
        self._check(ids, self.qpos[ids], self.qvel[ids], self.qacc[ids], t0, self.time[ids])

    def qpos_rows(self, ids=None) -> np.ndarray:
        """``(n, nq)`` qpos of worlds ``ids``."""
        return self.qpos[world_ids(ids, self.nworld)].copy()

    def mj_data(self, world: int) -> mujoco.MjData:
        """Simulation ``world`` as an MjData (kinematics computed), e.g. to render it."""
        d = self.batch.get_data(world)
        m = self.batch.get_model(world)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_flex(m, d)
        return d


def make_simulator(scene: Scene, nworld: int, backend: str = "native", **kw):
    """A batched simulator of ``nworld`` copies of ``scene`` ("native" or "mjx")."""
    if backend == "native":
        return NativeBatch(scene, nworld, **kw)
    if backend == "mjx":
        from envs.mjx_batch import MjxBatch

        return MjxBatch(scene, nworld, **kw)
    raise ValueError(f"backend must be 'native' or 'mjx', got {backend!r}")

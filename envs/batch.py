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

__all__ = ["NativeBatch", "MjxBatch", "make_simulator", "STATE_SPEC"]

STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION

#: instability limits: vertex speed (m/s), acceleration (m/s²), distance below the table (m)
MAX_SPEED = 20.0
MAX_ACCEL = 1e5
FALL_DEPTH = 0.5


def _ids(ids, n) -> np.ndarray:
    return np.arange(n) if ids is None else np.atleast_1d(np.asarray(ids, dtype=int))


class _Common:
    """Vertex bookkeeping shared by the backends."""

    def _init_common(self, scene: Scene, nworld: int):
        self.scene = scene
        self.model = scene.model
        self.nworld = nworld
        self.failed = np.zeros(nworld, bool)
        self.fail_reason = [""] * nworld
        self.held = -np.ones((nworld, 2), int)  # vertex index held by each gripper, -1 none
        m = scene.model
        self._body_pos = m.body_pos[scene.vertex_bodies].copy()  # (V, 3)
        self._qadr = scene.vertex_qpos  # (V, 3)
        self._dadr = scene.vertex_dof
        self._steps = np.zeros(nworld, np.int64)

    @property
    def steps(self) -> np.ndarray:
        """``(nworld,)`` simulation steps each world has taken."""
        return self._steps

    def set_steps(self, counts, ids=None):
        """Set the step counts of the worlds ``ids`` (with a restored state: the steps behind it)."""
        self._steps[_ids(ids, self.nworld)] = np.asarray(counts, np.int64)

    def _check(self, ids, qpos, qvel, qacc, time_before, time_after):
        """Flag worlds of ``ids`` that went unstable (arrays are rows of those ids)."""
        z = qpos[:, self._qadr[:, 2]] + self._body_pos[:, 2]
        bad_num = ~(np.all(np.isfinite(qpos), 1) & np.all(np.isfinite(qvel), 1))
        v = qvel[:, self._dadr]
        speed = np.sqrt(np.max(np.nan_to_num(np.sum(v * v, -1), nan=np.inf), 1))
        acc = qacc[:, self._dadr] if qacc is not None else np.zeros_like(v)
        accel = np.sqrt(np.max(np.nan_to_num(np.sum(acc * acc, -1), nan=np.inf), 1))
        fell = np.nan_to_num(np.min(z, 1), nan=-np.inf) < self.scene.table_z - FALL_DEPTH
        reset = time_after < time_before  # MuJoCo resets a simulation whose qacc goes bad
        for k, why in (
            (bad_num, "non-finite state"),
            (speed > MAX_SPEED, "vertex speed over limit"),
            (accel > MAX_ACCEL, "acceleration over limit"),
            (fell, "vertices escaped below the table"),
            (reset, "MuJoCo reset the simulation (bad acceleration)"),
        ):
            for w in ids[k & ~self.failed[ids]]:
                self.failed[w] = True
                self.fail_reason[w] = why

    def settle(self, max_steps: int, ids=None, *, speed: float = 0.05, chunk: int = 10, min_steps: int = 10):
        """Step until the cloth is at rest in each world (max vertex speed below ``speed`` m/s).

        The default sits above the contact jitter that a few vertices of a resting crumpled towel
        keep (the README gives the figures), which a lower threshold would wait out to the step
        cap.

        Returns ``(nworld,)`` steps taken in this call (0 for worlds not in ``ids``).
        """
        ids = _ids(ids, self.nworld)
        taken = np.zeros(self.nworld, np.int64)
        active = ids[~self.failed[ids]]
        while active.size and taken[active].max() < max_steps:
            n = int(min(chunk, max_steps - taken[active].max()))
            self.step(n, active)
            taken[active] += n
            active = active[~self.failed[active]]
            if taken[active].min(initial=max_steps) >= min_steps:
                active = active[self.vertex_speeds(active) >= speed]
        return taken


class NativeBatch(_Common):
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
        ids = _ids(ids, self.nworld)
        self.batch.reset(ids)
        self.eq_active[ids] = self.model.eq_active0  # not zeros: the cloth's own edge constraint
        self.held[ids] = -1
        self.failed[ids] = False
        for w in ids:
            self.fail_reason[w] = ""
        self._steps[ids] = 0

    def get_state(self, ids=None) -> np.ndarray:
        ids = _ids(ids, self.nworld)
        parts = [self._views[f][ids].reshape(len(ids), -1) for f in self._fields]
        return np.concatenate(parts + [self.held[ids].astype(float)], 1)

    def copy_state_into(self, batch) -> None:
        """Copy every world's MjData state fields (:attr:`state_fields` but the held vertices)
        into a ``mujoco.batch.Batch`` of a model with the same layout, so that it steps the same
        states (a raw replay)."""
        for f in self._fields:
            batch.bind(f)[:] = self._views[f]

    def set_state(self, states: np.ndarray, ids=None):
        ids = _ids(ids, self.nworld)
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
        ids = _ids(ids, self.nworld)
        return self.qpos[ids][:, self._qadr] + self._body_pos

    def set_vertices(self, positions: np.ndarray, ids=None, *, zero_velocity: bool = True):
        ids = _ids(ids, self.nworld)
        q = self.qpos[ids]
        q[:, self._qadr] = np.asarray(positions) - self._body_pos
        self.qpos[ids] = q
        if zero_velocity:
            v = self.qvel[ids]
            v[:, self._dadr] = 0.0
            self.qvel[ids] = v
        self.batch.forward(ids)

    def vertex_speeds(self, ids=None) -> np.ndarray:
        ids = _ids(ids, self.nworld)
        v = self.qvel[ids][:, self._dadr]
        return np.sqrt(np.max(np.sum(v * v, -1), 1))

    # ------------------------------------------------------------------ grippers
    def set_grippers(self, positions: np.ndarray, ids=None):
        ids = _ids(ids, self.nworld)
        mp = self.mocap_pos[ids]
        mp[:, self.scene.grip_mocap] = positions
        self.mocap_pos[ids] = mp

    def grippers(self, ids=None) -> np.ndarray:
        ids = _ids(ids, self.nworld)
        return self.mocap_pos[ids][:, self.scene.grip_mocap]

    def grasp(self, gripper: int, vertices, ids=None):
        """Gripper ``gripper`` (0: r1, 1: l/r2) takes vertex ``vertices`` (n,) in worlds ``ids``:
        the mocap moves onto the vertex and the connect equality switches on."""
        ids = _ids(ids, self.nworld)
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
        ids = _ids(ids, self.nworld)
        ea = self.eq_active[ids]
        ea[:, self.scene.grip_eq[gripper]] = 0.0
        self.eq_active[ids] = ea
        self.held[ids, gripper] = -1

    # ------------------------------------------------------------------ stepping
    def step(self, nstep: int = 1, ids=None):
        ids = _ids(ids, self.nworld)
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
        return self.qpos[_ids(ids, self.nworld)].copy()

    def mj_data(self, world: int) -> mujoco.MjData:
        """Simulation ``world`` as an MjData (kinematics computed), e.g. to render it."""
        d = self.batch.get_data(world)
        m = self.batch.get_model(world)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_flex(m, d)
        return d


class MjxBatch(_Common):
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
        ids = _ids(ids, self.nworld)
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
        ids = _ids(ids, self.nworld)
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
        ids = _ids(ids, self.nworld)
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
        return self._get("qpos")[_ids(ids, self.nworld)].copy()

    def vertices(self, ids=None):
        ids = _ids(ids, self.nworld)
        return self._get("qpos")[ids][:, self._qadr] + self._body_pos

    def set_vertices(self, positions, ids=None, *, zero_velocity=True):
        ids = _ids(ids, self.nworld)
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
        ids = _ids(ids, self.nworld)
        v = self._get("qvel")[ids][:, self._dadr]
        return np.sqrt(np.max(np.sum(v * v, -1), 1))

    def set_grippers(self, positions, ids=None):
        ids = _ids(ids, self.nworld)
        mp = self._get("mocap_pos").copy()
        sub = mp[ids]
        sub[:, self.scene.grip_mocap] = positions
        mp[ids] = sub
        self._set(mocap_pos=mp)

    def grippers(self, ids=None):
        ids = _ids(ids, self.nworld)
        return self._get("mocap_pos")[ids][:, self.scene.grip_mocap]

    def grasp(self, gripper, vertices, ids=None):
        ids = _ids(ids, self.nworld)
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
        ids = _ids(ids, self.nworld)
        ea = self._get("eq_active").copy()
        ea[ids, self.scene.grip_eq[gripper]] = False
        self._set(eq_active=ea)
        self.held[ids, gripper] = -1

    def step(self, nstep=1, ids=None):
        """Steps all worlds (vmapped) and keeps the new state for ``ids`` only."""
        ids = _ids(ids, self.nworld)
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


def make_simulator(scene: Scene, nworld: int, backend: str = "native", **kw):
    """A batched simulator of ``nworld`` copies of ``scene`` ("native" or "mjx")."""
    if backend == "native":
        return NativeBatch(scene, nworld, **kw)
    if backend == "mjx":
        return MjxBatch(scene, nworld, **kw)
    raise ValueError(f"backend must be 'native' or 'mjx', got {backend!r}")

"""The interface of the batched simulators (:mod:`envs.batch`, :mod:`envs.mjx_batch`): vertex
bookkeeping, step counts, the instability checks that fail one world, and settling."""

from __future__ import annotations

import mujoco
import numpy as np

from envs.scene import Scene

__all__ = ["BatchSimulator", "world_ids", "STATE_SPEC", "MAX_SPEED", "MAX_ACCEL", "FALL_DEPTH"]

#: the MuJoCo state a restore needs (integration state)
STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION

#: instability limits: vertex speed (m/s), acceleration (m/s²), distance below the table (m)
MAX_SPEED = 20.0
MAX_ACCEL = 1e5
FALL_DEPTH = 0.5


def world_ids(ids, n: int) -> np.ndarray:
    """``ids`` as an int array of world indices; all ``n`` worlds when None."""
    return np.arange(n) if ids is None else np.atleast_1d(np.asarray(ids, dtype=int))


class BatchSimulator:
    """What the backends share: vertex bookkeeping, step counts, instability checks, settling.

    A backend calls ``_init_common`` from its constructor and provides ``step``,
    ``vertex_speeds`` and the state accessors (:mod:`envs.batch`)."""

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
        self._steps[world_ids(ids, self.nworld)] = np.asarray(counts, np.int64)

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
        ids = world_ids(ids, self.nworld)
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

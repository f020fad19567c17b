"""Frames with their truth for calibrating a sensor's perception (``jaxcloth calibrate``).

Two kinds of frames, rendered by one sensor of the episodes (:func:`envs.loop.sensor_for`):

* **placed wrinkles** (:func:`placed_frames`): one wrinkle laid on the flat towel by
  :func:`envs.initial_states.single_wrinkle` at a known angle, crest height and footprint, drawn
  from a seed (angle uniform in [0, π), crest 1.5–4 cm, footprint 6–14 cm, the crest's centre
  within 3 cm of the garment's), and settled: their crest lines are known;
* **states** (:func:`state_frames`): starts from a bank (:class:`envs.starts.StartBank`), each
  also drawn towards the flat garment (every vertex moved to ``flat + α (v − flat)`` for each
  ``α`` of ``alphas``, then settled), so that the set spans highly wrinkled to flat cloth (``α``
  = 0: the garment laid flat where it started) and holds both sides of the halting decision.

For every frame :class:`CalibrationData` keeps the mesh (vertices), the true height map and
garment mask on the perception's grid (:func:`envs.frame_truth.surface_heights`), and whether
the cloth is truly flat (:func:`envs.flatness.truly_flat`). Every random choice comes from the
seed; a frame's sensor noise from its key.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from envs.flatness import flatness_measures, truly_flat
from envs.frame_truth import surface_heights
from envs.scene import FLEX_RADIUS

__all__ = [
    "CalibrationData",
    "placed_frames",
    "placed_at",
    "state_frames",
    "concat",
    "ALPHAS",
    "SETTLE_STEPS",
]

#: the states' shrink factors towards the flat garment
ALPHAS = (1.0, 0.4, 0.15, 0.05, 0.0)
#: steps each drawn-in state settles for (at most)
SETTLE_STEPS = 100


@dataclasses.dataclass
class CalibrationData:
    """``B`` frames of one sensor and their truth (NumPy, leading axis B).

    Attributes:
      frames: the :class:`~jaxcloth.geometry.DepthFrame` batch.
      vertices: ``(B, V, 3)`` the meshes, world m.
      placed: ``(B,)`` bool, a placed wrinkle (its crest known).
      angle: ``(B,)`` the placed crest's direction (rad from world +x; NaN for states).
      centre: ``(B, 2)`` a world ``(x, y)`` on the placed crest (NaN for states).
      truly_flat: ``(B,)`` bool.
      rest: the true height of cloth lying on the table (m, twice the flex radius).
      names: ``(B,)`` what each frame is (``"placed 3"``, ``"seed 5 alpha 0.4"``).
    """

    frames: object
    vertices: np.ndarray
    placed: np.ndarray
    angle: np.ndarray
    centre: np.ndarray
    truly_flat: np.ndarray
    rest: float
    names: list

    def __len__(self) -> int:
        return len(self.placed)

    def truth_maps(self, height_maps, triangles) -> tuple[np.ndarray, np.ndarray]:
        """``(true_height, true_mask)``, each ``(B, H, W)``, on the grids of ``height_maps`` (a
        :class:`~jaxcloth.geometry.HeightMap` batch): metres above the table (0 off the cloth)
        and the cells the cloth covers."""
        hs, ms = [], []
        for i in range(len(self)):
            hm = jax.tree.map(lambda x, i=i: np.asarray(x[i]), height_maps)
            z = surface_heights(hm, self.vertices[i], triangles, FLEX_RADIUS)
            ms.append(np.isfinite(z))
            hs.append(np.nan_to_num(z, nan=0.0))
        return np.stack(hs), np.stack(ms)


def _flat_flags(grid, vertices) -> np.ndarray:
    return np.asarray(truly_flat(flatness_measures(grid, vertices)), bool)


def placed_frames(world, n: int, seed: int, *, key_base: int = 0) -> CalibrationData:
    """``n`` placed wrinkles drawn from ``seed`` (module docstring) in ``world`` (an
    :class:`envs.loop.Setup` of the flat start with at least ``n`` worlds), rendered by its sensor."""
    rng = np.random.default_rng([seed, 1])
    angle = rng.uniform(0.0, np.pi, n)
    height = rng.uniform(0.015, 0.04, n)
    footprint = rng.uniform(0.06, 0.14, n)
    offset = rng.uniform(-0.03, 0.03, (n, 2))
    return placed_at(world, angle, height, footprint, offset=offset, key_base=key_base)


def placed_at(world, angle, height, footprint, *, offset=None, key_base: int = 0) -> CalibrationData:
    """Wrinkles placed at given crest directions ``angle`` (rad, ``(n,)``), crest heights and
    footprints (m, scalars or ``(n,)``), their centres ``offset`` (m, ``(n, 2)``, default 0) from
    the garment's centre, in the first ``n`` worlds of ``world``, settled and rendered."""
    from envs.initial_states import single_wrinkle

    sim, scene = world.sim, world.sim.scene
    angle = np.asarray(angle, float)
    n = len(angle)
    if sim.nworld < n:
        raise ValueError(f"placing {n} wrinkles needs {n} worlds, the simulator has {sim.nworld}")
    height, footprint = (np.broadcast_to(np.asarray(x, float), (n,)) for x in (height, footprint))
    centre = scene.flat_positions[:, :2].mean(0) + (
        np.zeros((n, 2)) if offset is None else np.asarray(offset)
    )
    ids = np.arange(n)
    single_wrinkle(sim, angle, height, footprint, ids, center=centre)
    return _collect(
        world,
        ids,
        placed=True,
        angle=angle,
        centre=centre,
        keys=key_base + ids,
        names=[f"placed {np.rad2deg(a):.0f} deg" for a in angle],
    )


def state_frames(world, bank, seeds, alphas=ALPHAS, *, key_base: int = 0) -> CalibrationData:
    """The bank's starts of ``seeds``, each drawn in by every ``alpha`` (module docstring), in
    ``world`` (an :class:`envs.loop.Setup` of the bank's start config, at least ``len(seeds)``
    worlds), rendered by its sensor."""
    sim, scene = world.sim, world.sim.scene
    seeds = [int(s) for s in seeds]
    n = len(seeds)
    if sim.nworld < n:
        raise ValueError(f"state_frames needs {n} worlds, the simulator has {sim.nworld}")
    missing = [s for s in seeds if s not in bank]
    if missing:
        raise ValueError(f"the bank {bank.path} has no start for seeds {missing}")
    states = np.stack([bank.start(s)[0] for s in seeds])
    ids = np.arange(n)
    flat = scene.flat_positions
    parts = []
    for a in alphas:
        sim.set_state(states, ids)
        if a != 1.0:
            v = sim.vertices(ids)
            sim.set_vertices(flat + a * (v - flat), ids)
            sim.settle(SETTLE_STEPS, ids)
        keys = key_base + np.asarray(seeds) * 16 + len(parts)
        parts.append(
            _collect(
                world,
                ids,
                placed=False,
                angle=np.full(n, np.nan),
                centre=np.full((n, 2), np.nan),
                keys=keys,
                names=[f"seed {s} alpha {a:g}" for s in seeds],
            )
        )
    return concat(parts)


def _collect(world, ids, *, placed, angle, centre, keys, names) -> CalibrationData:
    sim = world.sim
    frames = world.sensor.frames(sim, ids, keys=np.asarray(keys), frame_index=0)
    v = sim.vertices(ids)
    return CalibrationData(
        frames=jax.tree.map(np.asarray, frames),
        vertices=v,
        placed=np.full(len(ids), placed),
        angle=np.asarray(angle, float),
        centre=np.asarray(centre, float),
        truly_flat=_flat_flags(world.grid, v),
        rest=2 * FLEX_RADIUS,
        names=list(names),
    )


def concat(parts: list[CalibrationData]) -> CalibrationData:
    """One :class:`CalibrationData` of several (same sensor and scene)."""
    return CalibrationData(
        frames=jax.tree.map(lambda *x: np.concatenate(x), *(p.frames for p in parts)),
        vertices=np.concatenate([p.vertices for p in parts]),
        placed=np.concatenate([p.placed for p in parts]),
        angle=np.concatenate([p.angle for p in parts]),
        centre=np.concatenate([p.centre for p in parts]),
        truly_flat=np.concatenate([p.truly_flat for p in parts]),
        rest=parts[0].rest,
        names=sum((p.names for p in parts), []),
    )

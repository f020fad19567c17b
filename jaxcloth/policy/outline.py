"""Outline pulls: an optional action for a raised or curled garment edge, beyond the paper.

The paper's heuristic pulls wrinkles, and its perception drops ridges on the garment's outline
(``PerceptionParams.edge_margin``): a corner that curls up or a flap folded back at the edge is
never acted on, and the perception halts on it. With outline pulls on
(``EpisodeConfig.outline_pulls``), a world is checked for such an edge where perception halts,
where the wrinkle pulls have stalled, and where no wrinkle pull is planable
(:func:`~jaxcloth.policy.decide_iteration`):

* the **peak**: the highest garment cell of the height map within ``band`` of the garment's
  outline (the garment mask eroded by ``band``), measured above the garment's resting level
  (the median height of its cells: most of a nearly flat garment rests on the table);
* the **excess**: the cloth's excess length along the line from the garment's centroid through
  the peak, its surface length on the height map less its length on the table, from the peak
  inwards to where the cloth rests again (within ``contact`` of the level) and outwards to the
  outline: what a pull along that line must remove;
* the **grasp**: where that line leaves the garment beyond the peak (the outline point; the
  peak itself where it lies on the outline);
* if the peak stands more than ``height`` above that level, and the episode has made fewer
  than ``max_pulls`` outline pulls, one arm grasps the cloth at the grasp point and pulls it
  outwards along that line by ``gain`` times the excess, and at least ``min_distance`` (a
  steep curl holds little excess along a single line of the height map). As with the paper's
  grasp on a wrinkle's contour, the cloth beyond the raise is pulled away from it: a tent or
  ruck just inside the edge is stretched out (grasped at its top, it would only move), and a
  curled corner is unrolled along its diagonal. A raised edge holds about half its height in
  excess length (a straight ramp from the table ``(√2 − 1) h`` at 45°, a quarter roll
  ``(π/2 − 1) h``), so the default ``height``, 10 mm, is where it holds the paper's 5 mm
  halting distance: the :mod:`envs.flatness` threshold of a truly flat garment.

Where perception does not halt but the paper's wrinkle pulls no longer change what it sees,
they have **stalled** (:func:`stalled`): the largest perceived pull distance fell by less than
``stall_tolerance`` over the last ``stall_pulls`` wrinkle pulls. The cloth then holds a wrinkle
the pulls do not reach, and an outline pull is tried first.

:func:`outline_plans` gives those pulls as :class:`~jaxcloth.policy.flatten.FlattenPlan` rows
(single arm; no dual-arm points), so :meth:`~jaxcloth.policy.Planner.plan` plans them like any
wrinkle's, the table check included. Everything is NumPy on the host: one peak per world asked.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from scipy import ndimage

from jaxcloth.policy.flatten import FlattenPlan

__all__ = ["OutlineParams", "OutlinePeaks", "outline_peaks", "outline_plans", "stalled"]


@dataclasses.dataclass(frozen=True)
class OutlineParams:
    """Parameters of the outline pull (SI units).

    Attributes:
      height: the least height of the peak above the garment's resting level, m.
      min_distance: the shortest pull, m.
      band: the width of the outline band searched for the peak, m.
      contact: cloth within this of the resting level rests on the table, m.
      gain: pull distance per metre of excess length.
      max_run: the longest run sampled inwards from the peak, m.
      max_pulls: the most outline pulls an episode makes; after them the halt stands
        (:func:`~jaxcloth.policy.outline_step`).
      stall_tolerance: the wrinkle pulls have stalled when the largest perceived pull distance
        fell by less than this over the last ``stall_pulls`` of them (:func:`stalled`), m.
      stall_pulls: how many wrinkle pulls :func:`stalled` looks back over (at least 1).
    """

    height: float = 0.010
    min_distance: float = 0.01
    band: float = 0.03
    contact: float = 0.001
    gain: float = 1.0
    max_run: float = 0.15
    max_pulls: int = 3
    stall_tolerance: float = 0.001
    stall_pulls: int = 2

    def __post_init__(self):
        for name, least in (("max_pulls", 0), ("stall_pulls", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                raise ValueError(f"OutlineParams.{name} must be an int >= {least}, got {v!r}")
        for name in ("height", "min_distance", "band", "contact", "gain", "max_run", "stall_tolerance"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"OutlineParams.{name} must be a positive number, got {v!r}")


@dataclasses.dataclass
class OutlinePeaks:
    """Each world's outline peak (NumPy, leading axis n).

    Attributes:
      found: ``(n,)`` bool, a peak higher than ``params.height`` above the resting level.
      rc: ``(n, 2)`` its grid ``(row, col)``.
      height: ``(n,)`` its height above the resting level, m.
      point: ``(n, 3)`` world point of the peak on the cloth, m.
      grasp: ``(n, 3)`` world point of the grasp on the cloth (module docstring), m.
      outward: ``(n, 3)`` unit world direction from the garment's centroid through it (table plane).
      excess: ``(n,)`` the cloth's excess length along that line, m (module docstring).
    """

    found: np.ndarray
    rc: np.ndarray
    height: np.ndarray
    point: np.ndarray
    grasp: np.ndarray
    outward: np.ndarray
    excess: np.ndarray


def _one(h, g, spacing, p: OutlineParams):
    """(found, rc, height, outward_rc (unit, rows/cols), excess, level, grasp (rc, height)) of
    one height map."""
    dy, dx = spacing
    none = (False, np.zeros(2), 0.0, np.zeros(2), 0.0, 0.0, None)
    if g.sum() < 16:
        return none
    level = float(np.median(h[g]))
    band_px = max(1, int(round(p.band / min(dy, dx))))
    inner = ndimage.binary_erosion(g, iterations=band_px, border_value=0)
    band = g & ~inner
    if not band.any():
        return none
    z = np.where(band, h - level, -np.inf)
    r, c = np.unravel_index(int(np.argmax(z)), z.shape)
    top = float(z[r, c])
    if top <= p.height:
        return (False, np.array([r, c], float), top, np.zeros(2), 0.0, level, None)
    rows, cols = np.nonzero(g)
    centre = np.array([rows.mean(), cols.mean()])
    out_m = (np.array([r, c], float) - centre) * np.array([dy, dx])  # metric (row, col)
    norm = np.linalg.norm(out_m)
    if norm <= 0:
        return (False, np.array([r, c], float), top, np.zeros(2), 0.0, level, None)
    out_m /= norm
    step_m = 0.5 * min(dy, dx)
    step_rc = out_m * step_m / np.array([dy, dx])  # half a cell per step, in grid units
    hh, ww = h.shape

    def on_cloth(q):  # every cell the bilinear sample at q reads is garment
        r0, c0 = int(np.floor(q[0])), int(np.floor(q[1]))
        if not (0 <= r0 and r0 + 1 < hh and 0 <= c0 and c0 + 1 < ww):
            return False
        return bool(g[r0 : r0 + 2, c0 : c0 + 2].all())

    def walk(sign, stop_at_rest):
        pts = [np.array([r, c], float)]
        for _ in range(int(p.max_run / step_m)):
            q = pts[-1] + sign * step_rc
            if not on_cloth(q):
                break
            pts.append(q)
            if stop_at_rest and ndimage.map_coordinates(h, q[:, None], order=1)[0] - level <= p.contact:
                break
        return np.array(pts)

    run = np.concatenate([walk(-1.0, True)[::-1], walk(1.0, False)[1:]])
    zr = ndimage.map_coordinates(h, run.T, order=1, mode="nearest")
    flat = np.linalg.norm(np.diff(run, axis=0) * np.array([dy, dx]), axis=1)
    excess = float(np.sum(np.sqrt(flat**2 + np.diff(zr) ** 2) - flat))
    return (True, np.array([r, c], float), top, out_m, excess, level, (run[-1], float(zr[-1])))


def outline_peaks(features, worlds, params: OutlineParams | None = None) -> OutlinePeaks:
    """The outline peaks (module docstring) of the batch rows ``worlds`` of ``features``
    (batched :class:`~jaxcloth.geometry.Features`)."""
    p = params or OutlineParams()
    worlds = np.asarray(worlds, int)
    n = len(worlds)
    out = OutlinePeaks(
        found=np.zeros(n, bool),
        rc=np.zeros((n, 2)),
        height=np.zeros(n),
        point=np.full((n, 3), np.nan),
        grasp=np.full((n, 3), np.nan),
        outward=np.full((n, 3), np.nan),
        excess=np.zeros(n),
    )
    if not n:
        return out
    hm = jax.tree.map(np.asarray, features.height_map)
    garment = np.asarray(features.garment)
    spacing = tuple(float(s) for s in hm.spacing)
    for i, w in enumerate(worlds):
        found, rc, top, out_rc, excess, level, grasp = _one(hm.height[w], garment[w], spacing, p)
        out.found[i], out.rc[i], out.height[i], out.excess[i] = found, rc, top, excess
        if found:
            one = jax.tree.map(lambda x, w=w: x[w], hm)
            out.point[i] = np.asarray(one.to_world(rc[0], rc[1], level + top), float)
            out.grasp[i] = np.asarray(one.to_world(grasp[0][0], grasp[0][1], grasp[1]), float)
            # a grid (row, col) direction in metres is v along rows, u along columns
            v = out_rc[1] * np.asarray(one.u_axis, float) + out_rc[0] * np.asarray(one.v_axis, float)
            v[2] = 0.0
            out.outward[i] = v / np.linalg.norm(v)
    return out


def outline_plans(peaks: OutlinePeaks, params: OutlineParams | None = None) -> FlattenPlan:
    """Single-arm pulls of the found ``peaks`` as :class:`FlattenPlan` rows (NumPy; ``done``
    where no peak was found): grasp at the grasp point (on the outline beyond the peak), grasp
    direction inwards, pull outwards by
    ``gain × excess``, at least ``min_distance``; the arm the pull direction prefers (the
    paper's rule: a pull towards world +x uses the left arm)."""
    p = params or OutlineParams()
    n = len(peaks.found)
    dist = np.where(peaks.found, np.maximum(p.gain * peaks.excess, p.min_distance), 0.0)
    nan3 = np.full((n, 3), np.nan)
    return FlattenPlan(
        done=~peaks.found,
        valid=peaks.found.copy(),
        wrinkle=np.full(n, -1, np.int32),
        wrinkle_direction=nan3.copy(),
        distance=dist.astype(np.float32),
        pull_direction=peaks.outward.copy(),
        single_point=peaks.grasp.copy(),
        single_grasp_direction=-peaks.outward,
        single_arm=(np.nan_to_num(peaks.outward[:, 0]) > 0).astype(np.int32),
        dual_points=np.full((n, 2, 3), np.nan),
        dual_grasp_directions=np.full((n, 2, 3), np.nan),
        start_points=np.repeat(peaks.point[:, None, :], 3, axis=1),  # the ray starts at the peak
    )


def stalled(history, current: float, params: OutlineParams | None = None) -> bool:
    """Whether an episode's wrinkle pulls have stalled (module docstring).

    Args:
      history: the largest perceived pull distance (``Features.max_pull``, m) at the decision of
        each wrinkle pull since the episode's last outline pull, oldest first.
      current: the largest perceived pull distance now, m.
      params: :class:`OutlineParams` (``stall_tolerance``, ``stall_pulls``).

    Returns:
      True where at least ``stall_pulls`` wrinkle pulls were made and ``current`` is not lower
      than the value ``stall_pulls`` of them ago by more than ``stall_tolerance``.
    """
    p = params or OutlineParams()
    history = list(history)
    if len(history) < p.stall_pulls:
        return False
    return bool(float(current) > float(history[-p.stall_pulls]) - p.stall_tolerance)

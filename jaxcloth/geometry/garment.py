"""The garment mask from depth: height above the table, a noise-set threshold, morphology and
connected components (jit/vmap kernels on the height-map grid).

    garment = fill_holes(components(open(smoothed height > threshold)))

* **threshold**: the table's level plus ``max(min_height, noise_factor × spread)``, the spread
  the table's measured one (:func:`table_level`: below its level, where no garment is), so a
  Kinect-class frame's quantisation steps, speckle and warped table stay table; the test runs
  on the height under a light (1.5-cell) Gaussian, which quiets the noise and keeps the
  outline within a cell, or on the raw height when its white noise (:func:`height_noise`)
  times ``noise_factor`` is within that margin (ideal depth: the outline exact).
* **morphology**: an opening (erosion then dilation by a square of ``radius`` cells a side)
  removes specks and thin slivers along table edges; a closing three times as wide fills cracks
  and the pin holes where flat cloth dips into the noise; unmeasured bands up
  to ``gap`` wide between garment cells (occlusion shadows behind a crest) become garment.
* **components**: 4-connected components of the opened mask, labelled on a 4 × 4-cell coarse grid
  by min-label propagation along whole runs with pointer jumping (a few rounds); components of at
  least ``min_area`` m² and ``min_fraction`` of the largest one are kept, and background
  components that do not touch the grid's border (holes in the garment: occlusion shadows,
  dropouts) are filled.

Everything is traceable: thresholds are arrays, sizes static. The mask is what the perception
calls garment: ridges, contours, triplets, wrinkles and grasp candidates live on it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxcloth.geometry.filters import box_sum, gaussian_derivatives

__all__ = [
    "GarmentMask",
    "height_noise",
    "table_level",
    "garment_mask",
    "garment_threshold",
    "label_components",
    "mask_extent",
]

_BINS = 736  # log-spaced |residual| bins, 1e-7 … 1 m
_LO, _HI = -7.0, 0.0
_COARSE = 4  # cells per coarse block (each axis) for the components
_SMOOTH_PX = 1.5  # the light smoothing of the thresholded height, cells


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GarmentMask:
    """A garment mask on the height-map grid.

    Attributes:
      mask: ``(H, W)`` bool, True on the garment.
      threshold: scalar, the height (m) above which a cell was garment.
      noise: scalar, the table's spread (m) the threshold came from (:func:`table_level`).
      area: scalar, the mask's area, m².
      bbox: ``(4,)`` int32 ``(row0, col0, row1, col1)``, inclusive, of the mask (all −1 if empty).
    """

    mask: jnp.ndarray
    threshold: jnp.ndarray
    noise: jnp.ndarray
    area: jnp.ndarray
    bbox: jnp.ndarray


def height_noise(height: jnp.ndarray, valid: jnp.ndarray) -> jnp.ndarray:
    """White-noise standard deviation (m, scalar) of a height map ``(H, W)``.

    The 5-point Laplacian residual ``r`` on cells whose four neighbours are ``valid``, without
    its largest 1 % (edges and folds; a log-spaced histogram of ``|r|`` with 2.2 % bins finds
    the cut), gives ``sqrt(mean(r²) / 20)`` (white noise of variance σ² gives ``E r² = 20 σ²``).
    0 when fewer than 100 cells qualify.
    """
    h, v = height, valid
    r = h[:-2, 1:-1] + h[2:, 1:-1] + h[1:-1, :-2] + h[1:-1, 2:] - 4 * h[1:-1, 1:-1]
    ok = v[1:-1, 1:-1] & v[:-2, 1:-1] & v[2:, 1:-1] & v[1:-1, :-2] & v[1:-1, 2:]
    n = jnp.sum(ok)
    logs = jnp.log10(jnp.maximum(jnp.abs(r), 10.0**_LO))
    bins = jnp.clip(((logs - _LO) / (_HI - _LO) * _BINS).astype(jnp.int32), 0, _BINS - 1)
    hist = jax.ops.segment_sum(ok.reshape(-1).astype(jnp.int32), bins.reshape(-1), num_segments=_BINS)
    top = jnp.argmax(jnp.cumsum(hist) >= jnp.ceil(0.99 * n))
    keep = ok & (bins <= top)
    m = jnp.sum(jnp.where(keep, r * r, 0.0)) / jnp.maximum(jnp.sum(keep), 1)
    return jnp.where(n >= 100, jnp.sqrt(m / 20.0), 0.0)


def table_level(height: jnp.ndarray, valid: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The table's height and its spread (m, scalars) in a table-relative height map.

    A histogram of the heights within ±3 cm (0.25 mm bins, lightly smoothed); the table is the
    lowest peak holding at least 30 % of the highest (cloth lying flat forms a second layer a
    few millimetres up, and may cover more of the view than the table does), and its spread is
    the RMS distance of the cells below that level (no garment lies under the table). On a
    real table the spread takes in its warp and the sensor's low-frequency noise, which the
    Laplacian residual of :func:`height_noise` does not see.
    """
    nb, lo, hi = 240, -0.03, 0.03
    bw = (hi - lo) / nb
    inside = valid & (height > lo) & (height < hi)
    bins = jnp.clip(((height - lo) / bw).astype(jnp.int32), 0, nb - 1)
    hist = jax.ops.segment_sum(inside.reshape(-1).astype(jnp.float32), bins.reshape(-1), num_segments=nb)
    hs = jnp.convolve(jnp.pad(hist, 2), jnp.array([1.0, 2.0, 3.0, 2.0, 1.0]) / 9.0, mode="valid")
    peak = (hs >= jnp.roll(hs, 1).at[0].set(-1.0)) & (hs >= jnp.roll(hs, -1).at[-1].set(-1.0))
    peak = peak & (hs >= 0.3 * jnp.max(hs)) & (hs > 0)
    level = jnp.where(jnp.any(peak), lo + (jnp.argmax(peak) + 0.5) * bw, 0.0)
    below = inside & (height < level)
    spread = jnp.sqrt(jnp.sum(jnp.where(below, (height - level) ** 2, 0.0)) / jnp.maximum(jnp.sum(below), 1))
    return level, spread


def _erode(m, size):
    return box_sum(~m, size) == 0


def _dilate(m, size):
    return box_sum(m, size) > 0


def _run_ids(cls: jnp.ndarray, axis: int) -> jnp.ndarray:
    """``(H, W)`` int32: the run of equal ``cls`` along ``axis`` that each cell belongs to, the
    runs numbered in raster order of that axis (per-row prefix counts of run starts, an
    associative scan, plus row offsets)."""
    if axis == 0:
        return _run_ids(cls.T, 1).T
    h, w = cls.shape
    first = jnp.ones((h, w), bool).at[:, 1:].set(cls[:, 1:] != cls[:, :-1])
    row = jax.lax.associative_scan(jnp.add, first.astype(jnp.int32), axis=1)
    offset = jnp.cumsum(row[:, -1]) - row[:, -1]
    return row + offset[:, None] - 1


def label_components(cls: jnp.ndarray) -> jnp.ndarray:
    """4-connected components of equal values of the integer grid ``cls`` ``(H, W)``.

    Returns ``(H, W)`` int32 labels: each component's smallest flat index (row-major). Each round
    gives every cell the smallest label of its whole run of equal ``cls`` along the rows, then
    along the columns (a segment minimum over runs found once), and then jumps pointers
    (``l = l[l]``); rounds repeat until no label changes (about as many as the components have
    turns, not their length).
    """
    h, w = cls.shape
    n = h * w
    if n >= 2**31:
        raise ValueError(f"label_components: a {h} x {w} grid is too large for int32 labels")
    runs = [_run_ids(cls, 1).reshape(-1), _run_ids(cls, 0).reshape(-1)]

    def body(state):
        lab, _ = state
        flat = lab.reshape(-1)
        for run in runs:
            flat = jax.ops.segment_min(flat, run, num_segments=n)[run]
        for _ in range(2):
            flat = flat[flat]
        new = flat.reshape(h, w)
        return new, jnp.any(new != lab)

    idx = jnp.arange(n, dtype=jnp.int32).reshape(h, w)
    lab, _ = jax.lax.while_loop(lambda s: s[1], body, (idx, jnp.bool_(True)))
    return lab


def _coarse_any(m, b):
    h, w = m.shape
    ph, pw = (-h) % b, (-w) % b
    mp = jnp.pad(m, ((0, ph), (0, pw)))
    return mp.reshape((h + ph) // b, b, (w + pw) // b, b).any(axis=(1, 3))


def garment_threshold(
    height: jnp.ndarray, valid: jnp.ndarray, *, smoothed=None, noise=None, min_height=0.001, noise_factor=3.0
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """The first stage of :func:`garment_mask`: ``(tested, level, spread)``, the ``(H, W)``
    height it tests (m) and the table's level and height spread (scalars, m). The garment is
    where ``tested > level + max(min_height, noise_factor spread)`` on valid cells, before the
    morphology. Arguments as :func:`garment_mask`'s (they choose, per cell, whether the raw or
    the lightly smoothed height is tested)."""
    if smoothed is None:
        (smoothed,) = gaussian_derivatives(height, _SMOOTH_PX, orders=((0, 0),))
    level, spread = table_level(smoothed, valid)
    margin = jnp.maximum(min_height, noise_factor * spread)
    # where the raw height is quiet enough for the same threshold, test it instead: smoothing
    # moves a garment's outline out by about a cell
    noise = height_noise(height, valid) if noise is None else noise
    quiet = noise_factor * noise <= margin
    return jnp.where(quiet, height, smoothed), level, spread


def garment_mask(
    height: jnp.ndarray,
    valid: jnp.ndarray,
    spacing: tuple[float, float],
    *,
    smoothed: jnp.ndarray | None = None,
    noise=None,
    min_height=0.001,
    noise_factor=3.0,
    min_area=0.002,
    min_fraction=0.05,
    radius: float = 0.004,
    gap: float = 0.015,
) -> GarmentMask:
    """The garment mask of a table-relative height map (module docstring).

    Args:
      height: ``(H, W)`` raw height above the table, m (filled where not ``valid``).
      valid: ``(H, W)`` bool, measured cells.
      spacing: static ``(dy, dx)`` m per cell.
      smoothed: ``(H, W)`` height to threshold (default ``height`` under a Gaussian of 1.5
        cells: enough to quiet sensor noise, little enough to keep the outline within a cell).
      noise: the raw height's :func:`height_noise` (m), if already measured.
      min_height: the lowest threshold, m (the garment's thickness on ideal depth).
      noise_factor: the threshold is at least this many noise standard deviations.
      min_area: m², smaller components are dropped.
      min_fraction: components smaller than this fraction of the largest are dropped.
      radius: static opening/closing half-size, m (a square of ``2 round(radius / d) + 1`` cells).
      gap: static width, m, of the unmeasured gaps between garment cells that are garment
        (occlusion shadows, dropout bands; the closing acts on unmeasured cells only).

    Returns:
      :class:`GarmentMask`.
    """
    dy, dx = spacing
    tested, level, spread = garment_threshold(
        height, valid, smoothed=smoothed, noise=noise, min_height=min_height, noise_factor=noise_factor
    )
    thr = level + jnp.maximum(min_height, noise_factor * spread)
    raw = valid & (tested > thr)
    r = max(0, int(round(radius / min(dy, dx))))
    m = raw
    if r > 0:
        size = 2 * r + 1
        m = _dilate(_erode(m, size), size)  # opening
        big = 2 * 3 * r + 1  # closing three times wider: fills pin holes where flat cloth is noisy
        m = _erode(_dilate(m, big), big)
    # unmeasured gaps inside the garment (an occlusion shadow behind a crest, a dropout band)
    # are garment: a closing over ``gap`` restricted to unmeasured cells, which bridges them
    # without moving a measured outline
    g = int(round(gap / min(dy, dx)))
    if g > 0:
        size = 2 * g + 1
        m = m | (~valid & _erode(_dilate(m, size), size))
    # components on the coarse grid; a block is garment if any of its cells is
    h, w = m.shape
    b = _COARSE
    cm = _coarse_any(m, b)
    lab = label_components(cm.astype(jnp.int32))
    n = cm.size
    flat_lab = lab.reshape(-1)
    cell_area = dy * dx
    # fine-cell area of each coarse component
    fine_block = jnp.pad(m, ((0, (-h) % b), (0, (-w) % b)))
    fine_count = fine_block.reshape(cm.shape[0], b, cm.shape[1], b).sum(axis=(1, 3))
    area = jax.ops.segment_sum(jnp.where(cm, fine_count, 0).reshape(-1), flat_lab, num_segments=n)
    area = area * cell_area
    kept = cm & ((area >= min_area) & (area >= min_fraction * jnp.max(area)))[lab]
    # holes: components of the rest that do not touch the border
    lab2 = label_components(kept.astype(jnp.int32)).reshape(-1)
    border = jnp.zeros(cm.shape, bool).at[0, :].set(True).at[-1, :].set(True)
    border = border.at[:, 0].set(True).at[:, -1].set(True)
    touches = jax.ops.segment_max((border & ~kept).reshape(-1).astype(jnp.int32), lab2, num_segments=n)
    hole = ~kept & (touches[lab2] <= 0).reshape(cm.shape)
    up = jnp.repeat(jnp.repeat(kept, b, 0), b, 1)[:h, :w]
    up_hole = jnp.repeat(jnp.repeat(hole, b, 0), b, 1)[:h, :w]
    mask = (m & up) | up_hole
    return GarmentMask(mask=mask, threshold=thr, noise=spread, **mask_extent(mask, spacing))


def mask_extent(mask: jnp.ndarray, spacing: tuple[float, float]) -> dict:
    """``area`` (m², scalar) and ``bbox`` (``(4,)`` int32 ``(row0, col0, row1, col1)``,
    inclusive; all −1 if empty) of a grid mask ``(H, W)`` of ``spacing`` ``(dy, dx)`` m."""
    h, w = mask.shape
    rows = jnp.any(mask, axis=1)
    cols = jnp.any(mask, axis=0)
    ri = jnp.arange(h)
    ci = jnp.arange(w)
    bbox = jnp.where(
        jnp.any(rows),
        jnp.stack(
            [
                jnp.min(jnp.where(rows, ri, h)),
                jnp.min(jnp.where(cols, ci, w)),
                jnp.max(jnp.where(rows, ri, -1)),
                jnp.max(jnp.where(cols, ci, -1)),
            ]
        ),
        -1,
    ).astype(jnp.int32)
    return dict(area=jnp.sum(mask) * spacing[0] * spacing[1], bbox=bbox)

"""The truth of calibration frames on the perception's grid, and the loss's fixed inputs.

:class:`FrameTruths` holds, once per set of frames (it does not depend on the parameters), the
true height map and garment mask (:mod:`envs.frame_truth`), the cells of truly flat cloth, the
placed crests' samples, and the loss's grid: the garments' box with :data:`_MARGIN` of table,
in blocks of :data:`LOSS_CELL` or more. :func:`loss_batch` turns the hard pipeline's features at
some parameters into the :class:`~jaxcloth.geometry.calibration_loss.CalibrationBatch` of
:func:`~jaxcloth.geometry.calibration_loss.calibration_loss`: what the gradient does not reach
(the triplets, the detected wrinkles' ``G − E`` with the true excess across each, the largest
``G − E``) fixed from those features.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.frame_truth import crest_samples, cross_excess
from jaxcloth.geometry import garment_threshold, height_noise, perceive_batch, surface_curvatures
from jaxcloth.geometry.calibration_loss import CalibrationBatch
from jaxcloth.geometry.params import PerceptionParams

__all__ = ["LOSS_CELL", "MIN_EXCESS", "FrameTruths", "frame_truths", "wrinkle_excess", "wrinkle_excesses",
           "loss_batch"]  # fmt: skip

_TRIPLETS = 64  # triplets per frame in the triplet-height term
_WRINKLES = 8  # wrinkles per frame in the pull term
_CREST = 24  # samples per placed crest
_MARGIN = 0.04  # m of table kept around the garments' union in the loss's crop
#: the loss's cells are blocks of the grid's at least this large (m): a finer grid (the stereo
#: head's) is averaged in blocks for the smoothing terms and sampled for the mask term, so that
#: the loss of a frame stays cheap; the curvatures are at 2 mm or more, many blocks wide
LOSS_CELL = 0.0019
_FLAT_DISTANCE = 0.02  # m: "flat" cells lie this far from raised cloth and the outline
MIN_EXCESS = 0.001  # m: detected wrinkles with less true excess are false (no pull truth)


def _box(mask: np.ndarray, r: int) -> np.ndarray:
    from scipy.ndimage import maximum_filter

    return maximum_filter(mask, size=2 * r + 1) if r > 0 else mask


def _crop(true_mask: np.ndarray, spacing, factor: int) -> tuple[slice, slice]:
    """The garments' box with :data:`_MARGIN` of table, a whole number of ``factor`` cells a side."""
    any_m = true_mask.any(0)
    rows, cols = np.flatnonzero(any_m.any(1)), np.flatnonzero(any_m.any(0))
    m = int(np.ceil(_MARGIN / min(spacing)))
    out = []
    for idx, n in ((rows, any_m.shape[0]), (cols, any_m.shape[1])):
        a, b = max(idx[0] - m, 0), min(idx[-1] + m + 1, n)
        b = a + (b - a) // factor * factor
        out.append(slice(int(a), int(b)))
    return out[0], out[1]


def _block_mean(x: np.ndarray, valid: np.ndarray, f: int) -> tuple[np.ndarray, np.ndarray]:
    """``(B, H, W)`` → ``(B, H/f, W/f)``: the mean of each ``f × f`` block's valid cells (0 where
    none) and whether it has any."""
    if f == 1:
        return np.where(valid, x, 0.0), valid
    b, h, w = x.shape
    shape = (b, h // f, f, w // f, f)
    n = valid.reshape(shape).sum((2, 4))
    tot = np.where(valid, x, 0.0).reshape(shape).sum((2, 4))
    return tot / np.maximum(n, 1), n > 0


def _sub(x: np.ndarray, f: int) -> np.ndarray:
    """Every ``f``-th cell from each block's centre (the cell a block stands for)."""
    return x[:, f // 2 :: f, f // 2 :: f]


class FrameTruths:
    """The truth of ``data``'s frames on the perception's grid (once; independent of params):
    ``height``, ``mask`` (true height map and garment, ``(B, H, W)``), ``flat_cells``, ``crest``
    (per placed frame the crest samples, the direction across and which samples lie inside), the
    grids (``hm``, ``spacing``), and the loss's crop (``rows``, ``cols``) and grid (blocks of
    ``factor`` cells, ``loss_spacing``) with the true height on it (``loss_height``) and, with a
    ``reference_sigma`` (m) given, its curvature at that fixed scale (``loss_k_max``; None: the
    loss takes the truth's curvature at the perception's own sigma)."""

    def __init__(self, data, height_maps, scene, reference_sigma: float | None = None):
        self.hm = jax.tree.map(np.asarray, height_maps)
        self.spacing = tuple(float(s) for s in height_maps.spacing)
        self.height, self.mask = data.truth_maps(height_maps, scene.mesh.triangles)
        d = min(self.spacing)
        self.factor = max(1, int(LOSS_CELL / d + 1e-6))
        self.rows, self.cols = _crop(self.mask, self.spacing, self.factor)
        self.loss_spacing = tuple(s * self.factor for s in self.spacing)
        crop = (slice(None), self.rows, self.cols)
        self.loss_height = _block_mean(self.height[crop], np.ones_like(self.mask[crop]), self.factor)[0]
        self.loss_k_max = None
        if reference_sigma is not None:
            k = []
            for z in self.loss_height:
                c = surface_curvatures(jnp.asarray(z, jnp.float32), self.loss_spacing, sigma=reference_sigma)
                k.append(np.asarray(c.k_max))
            self.loss_k_max = np.stack(k)
        r = int(round(_FLAT_DISTANCE / d))
        raised = self.height > data.rest + 0.001
        inner = ~_box(~self.mask, r)
        self.flat_cells = self.mask & inner & ~np.stack([_box(x, r) for x in raised])
        self.crest = []
        for i in range(len(data)):
            if not data.placed[i]:
                self.crest.append(None)
                continue
            rc, across = crest_samples(self.frame_hm(i), data.centre[i], data.angle[i], 0.12, _CREST)
            ok = inner[i][
                np.clip(np.round(rc[:, 0]).astype(int), 0, inner.shape[1] - 1),
                np.clip(np.round(rc[:, 1]).astype(int), 0, inner.shape[2] - 1),
            ]
            self.crest.append((rc, across, ok))

    def frame_hm(self, i: int):
        """Frame ``i``'s :class:`~jaxcloth.geometry.HeightMap` grid (NumPy leaves)."""
        return jax.tree.map(lambda x: x[i], self.hm)


def frame_truths(data, params: PerceptionParams, scene, reference_sigma: float | None = None) -> FrameTruths:
    """The truth of ``data``'s frames on the grids ``params`` perceives them on."""
    feats = perceive_batch(data.frames, params)
    return FrameTruths(data, feats.height_map, scene, reference_sigma)


def wrinkle_excess(truth: FrameTruths, i: int, feats_i, data) -> tuple[np.ndarray, np.ndarray]:
    """``(k_valid, excess)``: the indices of frame ``i``'s valid wrinkles in ``feats_i`` and each
    one's true excess across it (m, the median at up to 5 of its triplets; NaN: no triplet)."""
    w = feats_i.wrinkles
    k_valid = np.flatnonzero(np.asarray(w.valid))
    tw = np.asarray(feats_i.triplet_wrinkle)
    ridge = np.asarray(feats_i.triplets.ridge)
    direc = np.asarray(feats_i.triplets.direction)
    out = []
    for k in k_valid:
        idx = np.flatnonzero(tw == k)
        if idx.size == 0:
            out.append(np.nan)
            continue
        pick = idx[np.linspace(0, idx.size - 1, min(5, idx.size)).astype(int)]
        e = [
            cross_excess(truth.height[i], truth.spacing, ridge[j], direc[j], rest=data.rest)[0] for j in pick
        ]
        out.append(float(np.median(e)))
    return k_valid, np.asarray(out)


def wrinkle_excesses(data, feats, truth: FrameTruths) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`wrinkle_excess` of every frame of ``data`` perceived as ``feats`` (the slow part of
    scoring features against the truth: compute it once per set of features and pass it on)."""
    return [
        wrinkle_excess(truth, i, jax.tree.map(lambda x, i=i: x[i], feats), data) for i in range(len(data))
    ]


def loss_batch(data, feats, params: PerceptionParams, truth: FrameTruths, excess=None) -> CalibrationBatch:
    """The fixed inputs of the loss for ``data``'s frames perceived as ``feats`` (the hard
    pipeline at ``params``), cropped to the garments' box, on the loss's grid
    (``truth.loss_spacing``: blocks of ``truth.factor`` cells, :data:`LOSS_CELL`). ``excess``:
    :func:`wrinkle_excesses` of ``feats`` if already computed."""
    b = len(data)
    excess = wrinkle_excesses(data, feats, truth) if excess is None else excess
    rs, cs = truth.rows, truth.cols
    f = truth.factor
    off = np.array([rs.start, cs.start], float) + (f - 1) / 2  # a block's centre, in grid cells
    hm = feats.height_map
    h = np.asarray(hm.height)
    valid = np.asarray(hm.valid)
    noise = np.asarray(jax.vmap(height_noise)(hm.height, hm.valid))

    def thr(h, v, n):
        return garment_threshold(
            h, v, noise=n, min_height=params.garment_height, noise_factor=params.garment_noise_factor
        )

    tested, level, spread = (np.asarray(x) for x in jax.vmap(thr)(hm.height, hm.valid, noise))
    cs_now = float(params.coeff_spring)
    crest_rc = np.zeros((b, _CREST, 2), np.float32)
    crest_step = np.zeros((b, 2), np.float32)
    crest_w = np.zeros((b, _CREST), np.float32)
    trip_rc = np.zeros((b, _TRIPLETS, 3, 2), np.float32)
    trip_w = np.zeros((b, _TRIPLETS), np.float32)
    w_ge = np.zeros((b, _WRINKLES), np.float32)
    w_ex = np.ones((b, _WRINKLES), np.float32)
    w_w = np.zeros((b, _WRINKLES), np.float32)
    max_ge = np.zeros(b, np.float32)
    for i in range(b):
        fi = jax.tree.map(lambda x, i=i: x[i], feats)
        if truth.crest[i] is not None:
            rc, across, ok = truth.crest[i]
            crest_rc[i] = (rc - off) / f
            crest_step[i] = (across[1], across[0])
            crest_w[i] = ok
        tr = fi.triplets
        use = np.flatnonzero(np.asarray(tr.valid) & (np.asarray(fi.triplet_wrinkle) >= 0))
        if use.size:
            pick = use[np.linspace(0, use.size - 1, min(_TRIPLETS, use.size)).astype(int)]
            pts = np.stack(
                [np.asarray(tr.ridge)[pick], np.asarray(tr.left)[pick], np.asarray(tr.right)[pick]], 1
            )
            trip_rc[i, : len(pick)] = (pts - off) / f
            trip_w[i, : len(pick)] = 1.0
        k_valid, ex = excess[i]
        ge = np.asarray(fi.wrinkles.pull_distance)[k_valid] / cs_now
        if ge.size:
            max_ge[i] = ge.max()
        good = np.flatnonzero(np.isfinite(ex) & (ex >= MIN_EXCESS))[:_WRINKLES]
        w_ge[i, : len(good)] = ge[good]
        w_ex[i, : len(good)] = ex[good]
        w_w[i, : len(good)] = 1.0
    crop = (slice(None), rs, cs)
    h_b, valid_b = _block_mean(h[crop], valid[crop], f)
    return CalibrationBatch(
        height=jnp.asarray(h_b, jnp.float32),
        valid=jnp.asarray(valid_b),
        tested=jnp.asarray(_sub(tested[crop], f)),
        level=jnp.asarray(level),
        spread=jnp.asarray(spread),
        true_height=jnp.asarray(truth.loss_height, jnp.float32),
        true_mask=jnp.asarray(_sub(truth.mask[crop], f)),
        true_k_max=None if truth.loss_k_max is None else jnp.asarray(truth.loss_k_max, jnp.float32),
        flat_cells=jnp.asarray(_sub(truth.flat_cells[crop], f)),
        crest_rc=jnp.asarray(crest_rc),
        crest_step=jnp.asarray(crest_step),
        crest_w=jnp.asarray(crest_w),
        trip_rc=jnp.asarray(trip_rc),
        trip_w=jnp.asarray(trip_w),
        wrinkle_ge=jnp.asarray(w_ge),
        wrinkle_excess=jnp.asarray(w_ex),
        wrinkle_w=jnp.asarray(w_w),
        max_ge=jnp.asarray(max_ge),
        truly_flat=jnp.asarray(data.truly_flat, jnp.float32),
        halt_w=jnp.ones(b, jnp.float32),
    )

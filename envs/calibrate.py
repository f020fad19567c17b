"""Calibration of a sensor's perception parameters by their own gradients against the truth.

``calibrate(data, params)`` fits the array leaves :data:`CALIBRATED` of
:class:`~jaxcloth.geometry.PerceptionParams` to frames with known truth
(:mod:`envs.calibration_data`) by minimising :func:`jaxcloth.geometry.calibration_loss`:
``scipy.optimize.minimize`` (L-BFGS-B, bounds :data:`BOUNDS`, each within
:meth:`PerceptionParams.leaf_range`) on ``jax.value_and_grad`` of the loss, with every parameter
scaled to ``[0, 1]`` over its bounds. The loss holds fixed what the gradient does not reach (the
hard pipeline's points, triplets, matches and ``G − E``); so the fit runs in **rounds**: each
perceives the frames with the hard pipeline at the current parameters, builds the loss's batch
(:func:`loss_batch`), and runs L-BFGS-B from there. ``sigma`` is bounded by one static kernel
bound, :data:`SIGMA_MAX`, so that no round recompiles.

:func:`hard_scores` scores parameters on frames with the hard pipeline: placed wrinkles found
(recall, precision, pull against the true excess), the garment mask's IoU with the true mask,
and the halting decision against the cloth's true flatness (premature halts: halting on cloth
that is not truly flat). :func:`soft_scores` gives the same quantities from the loss's soft
stages, to check the soft loss against the hard pipeline.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from envs.frame_truth import crest_samples, cross_excess
from envs.perception_scores import found_wrinkles, summarise
from jaxcloth.geometry import garment_threshold, height_noise, perceive_batch, surface_curvatures
from jaxcloth.geometry.calibration_loss import (
    TERMS,
    CalibrationBatch,
    calibration_loss,
    smoothed_surface,
    soft_ridge,
)
from jaxcloth.geometry.params import PerceptionParams, sigma_ladder

__all__ = [
    "CALIBRATED",
    "BOUNDS",
    "SIGMA_MAX",
    "FrameTruths",
    "unit_params",
    "unit_vector",
    "frame_truths",
    "calibrate",
    "loss_batch",
    "placed_truth",
    "hard_scores",
    "soft_scores",
]

#: the leaves calibrated, each with its bounds (units: sigma, heights, distances m; curvatures 1/m)
BOUNDS = dict(
    sigma=(0.002, 0.016),
    min_k_max=(0.1, 20.0),
    plane_eps=(0.05, 5.0),
    garment_height=(0.0005, 0.01),
    garment_noise_factor=(1.0, 8.0),
    coeff_spring=(0.1, 6.0),
    halt_distance=(0.002, 0.01),
)
CALIBRATED = tuple(BOUNDS)
#: the kernels' static bound for every round (a step of :func:`sigma_ladder`; the episodes' own
#: bound for every sensor, so that the rounds' hard perception reuses their compiled program)
SIGMA_MAX = sigma_ladder(BOUNDS["sigma"][1])

_TRIPLETS = 64  # triplets per frame in the triplet-height term
_WRINKLES = 8  # wrinkles per frame in the pull term
_CREST = 24  # samples per placed crest
_MARGIN = 0.04  # m of table kept around the garments' union in the loss's crop
#: the loss's cells are blocks of the grid's at least this large (m): a finer grid (the stereo
#: head's) is averaged in blocks for the smoothing terms and sampled for the mask term, so that
#: the loss of a frame stays cheap; the curvatures are at 2 mm or more, many blocks wide
LOSS_CELL = 0.0019
_FLAT_DISTANCE = 0.02  # m: "flat" cells lie this far from raised cloth and the outline
_MIN_EXCESS = 0.001  # m: detected wrinkles with less true excess are false (no pull truth)


def _check_bounds():
    for name, (lo, hi) in BOUNDS.items():
        a, b = PerceptionParams.leaf_range(name)
        assert a <= lo < hi <= b, name


_check_bounds()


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
    ``factor`` cells, ``loss_spacing``) with the true height and its curvature at the reference
    scale on it (``loss_height``, ``loss_k_max``)."""

    def __init__(self, data, height_maps, scene, reference_sigma: float):
        self.hm = jax.tree.map(np.asarray, height_maps)
        self.spacing = tuple(float(s) for s in height_maps.spacing)
        self.height, self.mask = data.truth_maps(height_maps, scene.mesh.triangles)
        d = min(self.spacing)
        self.factor = max(1, int(LOSS_CELL / d + 1e-6))
        self.rows, self.cols = _crop(self.mask, self.spacing, self.factor)
        self.loss_spacing = tuple(s * self.factor for s in self.spacing)
        crop = (slice(None), self.rows, self.cols)
        self.loss_height = _block_mean(self.height[crop], np.ones_like(self.mask[crop]), self.factor)[0]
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
            hm = jax.tree.map(lambda x, i=i: x[i], self.hm)
            rc, across = crest_samples(hm, data.centre[i], data.angle[i], 0.12, _CREST)
            ok = inner[i][
                np.clip(np.round(rc[:, 0]).astype(int), 0, inner.shape[1] - 1),
                np.clip(np.round(rc[:, 1]).astype(int), 0, inner.shape[2] - 1),
            ]
            self.crest.append((rc, across, ok))

    def frame_hm(self, i):
        return jax.tree.map(lambda x: x[i], self.hm)


def frame_truths(data, params: PerceptionParams, scene, reference_sigma: float) -> FrameTruths:
    """The truth of ``data``'s frames on the grids ``params`` perceives them on."""
    feats = perceive_batch(data.frames, params)
    return FrameTruths(data, feats.height_map, scene, reference_sigma)


def _wrinkle_excess(truth: FrameTruths, i: int, feats_i, data) -> tuple[np.ndarray, np.ndarray]:
    """Each valid wrinkle's true excess (m; NaN: none) at up to 5 of its triplets, and its ``G − E``."""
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


def loss_batch(data, feats, params: PerceptionParams, truth: FrameTruths) -> CalibrationBatch:
    """The fixed inputs of the loss for ``data``'s frames perceived as ``feats`` (the hard
    pipeline at ``params``), cropped to the garments' box, on the loss's grid
    (``truth.loss_spacing``: blocks of ``truth.factor`` cells, :data:`LOSS_CELL`)."""
    b = len(data)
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
        k_valid, excess = _wrinkle_excess(truth, i, fi, data)
        ge = np.asarray(fi.wrinkles.pull_distance)[k_valid] / cs_now
        if ge.size:
            max_ge[i] = ge.max()
        good = np.flatnonzero(np.isfinite(excess) & (excess >= _MIN_EXCESS))[:_WRINKLES]
        w_ge[i, : len(good)] = ge[good]
        w_ex[i, : len(good)] = excess[good]
        w_w[i, : len(good)] = 1.0
    crop = (slice(None), rs, cs)
    h_b, valid_b = _block_mean(h[crop], valid[crop], f)
    return CalibrationBatch(
        height=jnp.asarray(h_b, jnp.float32),
        valid=jnp.asarray(valid_b),
        tested=jnp.asarray(_sub(tested[crop], f)),
        noise=jnp.asarray(noise),
        level=jnp.asarray(level),
        spread=jnp.asarray(spread),
        true_height=jnp.asarray(truth.loss_height, jnp.float32),
        true_mask=jnp.asarray(_sub(truth.mask[crop], f)),
        true_k_max=jnp.asarray(truth.loss_k_max, jnp.float32),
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


def unit_params(base: PerceptionParams, x, names=CALIBRATED) -> PerceptionParams:
    """``base`` with ``names`` set from ``x`` in ``[0, 1]`` each (0: the low bound of
    :data:`BOUNDS`, 1: the high; traced ``x`` stays traced)."""
    lo = np.array([BOUNDS[n][0] for n in names])
    hi = np.array([BOUNDS[n][1] for n in names])
    vals = lo + jnp.clip(x, 0.0, 1.0) * (hi - lo)
    return base.replace(**{n: vals[j] for j, n in enumerate(names)}, sigma_max=base.sigma_max)


def unit_vector(params: PerceptionParams, names=CALIBRATED) -> np.ndarray:
    """``params``' ``names`` as a point of ``[0, 1]`` each over :data:`BOUNDS` (clipped)."""
    out = []
    for n in names:
        lo, hi = BOUNDS[n]
        out.append(np.clip((float(getattr(params, n)) - lo) / (hi - lo), 0.0, 1.0))
    return np.array(out)


def calibrate(
    data,
    params: PerceptionParams,
    scene,
    *,
    rounds: int = 3,
    maxiter: int = 15,
    reference_sigma: float,
    weights=None,
    keep=(),
    progress=None,
):
    """Fit :data:`CALIBRATED` of ``params`` to ``data`` (module docstring).

    Args:
      data: :class:`envs.calibration_data.CalibrationData` of one sensor.
      params: the starting parameters (with the grid's static ``spacing`` and ``shape``).
      scene: the scene whose mesh ``data.vertices`` are.
      rounds: hard-pipeline rounds; maxiter: L-BFGS-B iterations per round.
      reference_sigma: the scale (m) of the truth's curvature (the ideal sensor's sigma).
      weights: terms' weights replacing :data:`jaxcloth.geometry.calibration_loss.WEIGHTS`.
      keep: names of :data:`CALIBRATED` held at ``params``' values (e.g. ``coeff_spring``, a
        policy gain as much as a measurement's scale).
      progress: optional callable ``(round, evaluation, loss)`` called after each evaluation.

    Returns:
      dict with ``params`` (the calibrated :class:`PerceptionParams`), ``curve`` (one row per
      loss evaluation: round, loss, terms, seconds), ``rounds`` (per round: the start and end loss
      and the parameters), ``truth`` (for :func:`hard_scores` and :func:`soft_scores`).
    """
    from scipy.optimize import minimize

    unknown = sorted(set(keep) - set(CALIBRATED))
    if unknown:
        raise ValueError(f"cannot keep {unknown}: the calibrated parameters are {', '.join(CALIBRATED)}")
    names = tuple(n for n in CALIBRATED if n not in keep)
    params = params.replace(sigma_max=SIGMA_MAX)
    t0 = time.perf_counter()
    feats = perceive_batch(data.frames, params)
    truth = FrameTruths(data, feats.height_map, scene, reference_sigma)
    spacing = truth.loss_spacing
    curve, summary = [], []
    x = unit_vector(params, names)
    for r in range(rounds):
        if r:
            feats = perceive_batch(data.frames, params)
        batch = loss_batch(data, feats, params, truth)

        @jax.jit
        def value_grad(x, batch=batch, base=params):
            def f(x):
                loss, terms = calibration_loss(unit_params(base, x, names), batch, spacing, weights=weights)
                return loss, terms

            (loss, terms), g = jax.value_and_grad(f, has_aux=True)(x)
            return loss, terms, g

        def fun(x, r=r):
            loss, terms, g = value_grad(jnp.asarray(x, jnp.float32))
            row = dict(
                round=r,
                loss=float(loss),
                terms={k: float(v) for k, v in terms.items()},
                seconds=round(time.perf_counter() - t0, 2),
            )
            curve.append(row)
            if progress is not None:
                progress(r, len(curve), row["loss"])
            return float(loss), np.asarray(g, np.float64)

        start_loss = fun(x)[0]
        res = minimize(
            fun, x, jac=True, method="L-BFGS-B", bounds=[(0.0, 1.0)] * len(x), options=dict(maxiter=maxiter)
        )
        x = np.asarray(res.x)
        params = unit_params(params, jnp.asarray(x, jnp.float32), names)
        params = params.replace(**{n: float(getattr(params, n)) for n in CALIBRATED}, sigma_max=SIGMA_MAX)
        summary.append(
            dict(
                round=r,
                start_loss=start_loss,
                end_loss=float(res.fun),
                iterations=int(res.nit),
                params={n: float(getattr(params, n)) for n in CALIBRATED},
            )
        )
    return dict(params=params, curve=curve, rounds=summary, truth=truth, seconds=time.perf_counter() - t0)


def placed_truth(data, truth: FrameTruths, i: int, *, width=None, excess=None) -> dict:
    """The truth of placed frame ``i`` for :func:`envs.perception_scores.summarise`: the crest
    segment (±0.2 m along the placed line), direction, half the crest's settled height, the
    width (default: the true profile's half width at the crest's centre), ``excess`` (default
    half the true excess) and ``pull_excess``: the true excess across the crest (from the mesh:
    :func:`~envs.frame_truth.cross_excess`, the median over the crest's central samples)."""
    rc, across, _ = truth.crest[i]
    d = np.array([np.cos(data.angle[i]), np.sin(data.angle[i])])
    mid = rc[len(rc) // 2 - 4 : len(rc) // 2 + 4]
    ex = np.array([cross_excess(truth.height[i], truth.spacing, p, across, rest=data.rest) for p in mid])
    crest_h = float(truth.height[i].max() - data.rest)
    e = float(np.median(ex[:, 0]))
    return dict(
        ends=np.stack([data.centre[i] - 0.2 * d, data.centre[i] + 0.2 * d]),
        direction=float(data.angle[i]),
        height=crest_h / 2,
        width=float(np.median(ex[:, 1])) / 2 if width is None else width,
        excess=e / 2 if excess is None else excess,
        pull_excess=e,
    )


def hard_scores(data, params: PerceptionParams, truth: FrameTruths, feats=None) -> dict:
    """The hard pipeline's scores of ``params`` on ``data`` (module docstring)."""
    feats = perceive_batch(data.frames, params) if feats is None else feats
    cases, ious, halts, pull_err = [], [], [], []
    cs = float(params.coeff_spring)
    for i in range(len(data)):
        fi = jax.tree.map(lambda x, i=i: x[i], feats)
        g, t = np.asarray(fi.garment), truth.mask[i]
        ious.append((g & t).sum() / max((g | t).sum(), 1))
        halts.append(bool(fi.halt))
        k_valid, excess = _wrinkle_excess(truth, i, fi, data)
        pulls = np.asarray(fi.wrinkles.pull_distance)[k_valid]
        ok = np.isfinite(excess) & (excess >= _MIN_EXCESS)
        pull_err += list(np.abs(pulls[ok] - excess[ok]) / excess[ok])
        if data.placed[i]:
            cases.append(([placed_truth(data, truth, i)], found_wrinkles(fi, cs)))
    halts = np.asarray(halts)
    flat = np.asarray(data.truly_flat, bool)
    out = dict(
        mask_iou=float(np.mean(ious)),
        halts=float(halts.mean()),
        premature_halts=float((halts & ~flat).sum() / max((~flat).sum(), 1)),
        missed_halts=float((~halts & flat).sum() / max(flat.sum(), 1)),
        truly_flat_frames=int(flat.sum()),
        pull_vs_excess_median=float(np.median(pull_err)) if pull_err else None,
    )
    if cases:
        s = summarise(cases)
        out.update(
            placed_recall=s["recall"],
            placed_precision=s["precision"],
            placed_pull_rel_median=s["pull_rel_median"],
            placed_direction_deg_median=s["direction_deg_median"],
        )
    return out


def soft_scores(data, params: PerceptionParams, truth: FrameTruths, feats=None) -> dict:
    """The loss's soft stages at ``params`` on ``data``: the soft mask's IoU, the soft halt's mean
    and the crest samples' soft ridge membership (mean of the largest across each), to compare
    with :func:`hard_scores`."""
    feats = perceive_batch(data.frames, params) if feats is None else feats
    batch = loss_batch(data, feats, params, truth)
    loss, terms = jax.jit(calibration_loss, static_argnums=2)(params, batch, truth.loss_spacing)
    hard_halt = np.asarray(feats.halt, float)
    ge = np.asarray(batch.max_ge)
    p_halt = jax.nn.sigmoid((float(params.halt_distance) - float(params.coeff_spring) * ge) / 0.0005)
    return dict(
        loss=float(loss),
        terms={k: float(terms[k]) for k in TERMS},
        soft_mask_iou=1.0 - float(terms["mask"]),
        soft_halts=float(np.mean(p_halt)),
        hard_halts=float(hard_halt.mean()),
    ) | _soft_crest(batch, params, truth.loss_spacing)


def _soft_crest(batch, params, spacing) -> dict:
    from jaxcloth.geometry.triplets import bilinear

    w = np.asarray(batch.crest_w)
    if w.sum() == 0:
        return {}

    @jax.jit
    def membership(h, valid, rc, step, params):
        _, k_max, k_min = smoothed_surface(h, valid, spacing, params.sigma, params.sigma_max)
        r = soft_ridge(k_max, k_min, params)
        offs = jnp.arange(-3, 4, dtype=jnp.float32)
        pts = rc[:, None] + offs[None, :, None] * step[None, None]
        return bilinear(r, pts[..., 0], pts[..., 1]).max(-1)

    vals = []
    for i in np.flatnonzero(w.sum(1) > 0):
        args = (batch.height[i], batch.valid[i], batch.crest_rc[i], batch.crest_step[i])
        m = np.asarray(membership(*args, params))
        vals.append(float((m * w[i]).sum() / w[i].sum()))
    return dict(soft_crest_membership=float(np.mean(vals)))

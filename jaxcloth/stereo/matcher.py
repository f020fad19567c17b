"""Coarse-to-fine stereo matching with horizontal and vertical disparity (the paper's C3D, in JAX).

The robot head's matcher (C3D) correlates image pyramids coarse to fine and finds a 2-D
disparity per pixel, so it also works on pairs that are not exactly rectified. This is its JAX
counterpart:

1. Gaussian pyramids of both images (``levels`` halvings, 5-tap binomial blur).
2. Coarsest level: exhaustive search over horizontal disparities ``[min, max] / 2^L`` and
   vertical disparities ``±max_vertical / 2^L``.
3. Each finer level: the field is upsampled ×2 (values ×2) and a residual ``±radius`` (x) ×
   ``±radius_y`` (y) is searched around it per pixel (the right image gathered at the
   propagated offsets).
4. The matching cost of a candidate is the census-transform Hamming distance averaged over an
   ``aggregate`` × ``aggregate`` box (``cost="census"``, the default), or ``1 − ZNCC`` over a
   ``window`` × ``window`` box (``cost="zncc"``, C3D's correlation). For a 2-D search each
   horizontal candidate takes its best vertical one.
5. Semi-global smoothing (Hirschmüller's SGM, four paths: left, right, up, down) of the cost
   volume on the levels from ``sgm_from`` up (default: all but the finest): a neighbour's
   disparity one pixel away costs ``P1``, farther ``P2``. On a residual level the candidates
   of neighbouring pixels sit around different propagated disparities, so each path compares
   absolute disparities, and the smoothing is exact SGM restricted to the searched candidates.
6. Between levels the field is smoothed with a ``median`` × ``median`` median filter; at the
   finest level a fit through the costs one pixel either side refines x and y to sub-pixel
   (census: two lines of opposite slope, as its costs grow linearly with the shift; ZNCC: a
   parabola), and the field is median-filtered once more.
7. Valid: textured (``min_texture``), inside the right image, and consistent with the same
   search run from the right image (left-right check; rejects occlusions and mismatches), or,
   without that second search, not occluded (``occlusion_check``: no larger disparity claims
   the same right pixel).

With ``stripes`` > 1 the image is matched in overlapping bands of rows (like StereoSGBM's 3WAY
mode), which run on the caller's threads (``executor``) when ``match`` is called eagerly.

Convention (the CLI's and the data's): left pixel ``(x, y)`` matches right pixel
``(x − d, y − d_y)``; ``d`` is channel 0, ``d_y`` channel 1 of :attr:`Disparity.field`.

Census with SGM is the default: it measured the most accurate of the costs and smoothings
tried on the benchmark's primary pairs (``experiments/bench_stereo.py``; the figures, against
OpenCV's StereoSGBM, are in the README). Census SGM runs in exact int16 arithmetic where the
costs and penalties allow it (:func:`jaxcloth.stereo.sgm.int16_scale`).

Every size is static (``MatchParams`` is hashable): ``match`` jits once per image size and
``jax.vmap`` runs it over a batch of pairs.

This module is the driver (parameters, the coarse-to-fine search, sub-pixel fits, checks,
bands and threads); the stages are :mod:`jaxcloth.stereo.pyramid` (halving, upsampling,
median), :mod:`jaxcloth.stereo.costs` (census, ZNCC, cost volumes) and
:mod:`jaxcloth.stereo.sgm` (semi-global aggregation).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.geometry.filters import box_sum
from jaxcloth.stereo.costs import cost_model, cost_volume
from jaxcloth.stereo.match_params import MatchParams
from jaxcloth.stereo.pyramid import median_filter, pyramid_down, upsample_field
from jaxcloth.stereo.sgm import int16_scale, sgm
from jaxcloth.xla_fusion import compute_once

__all__ = ["Disparity", "match", "to_gray", "row_bands"]

@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Disparity:
    """A 2-D disparity field of the left image.

    Attributes:
      dx: ``(H, W)`` horizontal disparity ``d``, px (left x matches right x − d); NaN invalid.
      dy: ``(H, W)`` vertical disparity ``d_y``, px (left y matches right y − d_y); NaN invalid.
      cost: ``(H, W)`` matching cost of the chosen disparity before smoothing (census: mean
        Hamming distance in bits; ZNCC: ``zncc_weight · (1 − ZNCC)``); lower is better.
      valid: ``(H, W)`` bool.
    """

    dx: jnp.ndarray
    dy: jnp.ndarray
    cost: jnp.ndarray
    valid: jnp.ndarray

    @property
    def field(self) -> jnp.ndarray:
        """``(H, W, 2)`` float32: channel 0 ``d``, channel 1 ``d_y``, NaN where invalid."""
        return jnp.stack([self.dx, self.dy], -1)


def to_gray(image) -> np.ndarray:
    """``(H, W)`` float32 luminance of an ``(H, W)`` or ``(H, W, 3)`` RGB image (any dtype)."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[-1] in (3, 4):
        a = a[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    if a.ndim != 2:
        raise ValueError(f"image must be (H, W) or (H, W, 3), got shape {np.shape(image)}")
    return np.asarray(a, np.float32)  # no copy when already float32


def _equiangular(sm, s0, sp):
    """Sub-pixel offset of the minimum of a V (two lines of opposite slope) through the costs
    at −1, 0, +1: unbiased for costs that grow linearly with the shift (census, SAD), where a
    parabola pulls the estimate towards the integer."""
    den = 2.0 * (jnp.maximum(sm, sp) - s0)
    off = jnp.where(den > 1e-6, (sm - sp) / den, 0.0)
    return jnp.clip(off, -0.5, 0.5)


def _parabola(sm, s0, sp):
    den = sm - 2.0 * s0 + sp
    off = jnp.where(den > 1e-6, 0.5 * (sm - sp) / den, 0.0)
    return jnp.clip(off, -0.5, 0.5)


def _pick(S, k):
    return jnp.take_along_axis(S, k[None], 0)[0]


def _one_way(left, right, p: MatchParams):
    """Coarse-to-fine search from ``left`` to ``right``: (dx, dy, cost)."""
    pyr_l, pyr_r = [left], [right]
    for _ in range(p.levels):
        pyr_l.append(pyramid_down(pyr_l[-1]))
        pyr_r.append(pyramid_down(pyr_r[-1]))
    ry = p.radius_y if p.max_vertical > 0 else 0
    dx = dy = None
    for level in range(p.levels, -1, -1):
        L, R = pyr_l[level], pyr_r[level]
        s_l = 2.0**level  # full-resolution pixels per pixel of this level
        if dx is None:  # coarsest: the whole range
            lo = int(np.floor(p.min_disparity / s_l))
            hi = int(np.ceil(p.max_disparity / s_l))
            vy = int(np.ceil(p.max_vertical / s_l))
            bx, by = lo, 0  # the same candidates everywhere: shifts, not gathers
            nx, oy = hi - lo + 1, range(-vy, vy + 1)
        else:
            dx = jnp.clip(upsample_field(dx, L.shape), p.min_disparity / s_l, p.max_disparity / s_l)
            dy = jnp.clip(upsample_field(dy, L.shape), -p.max_vertical / s_l, p.max_vertical / s_l)
            bx = jnp.round(dx).astype(jnp.int32) - p.radius
            by = jnp.round(dy).astype(jnp.int32)
            nx, oy = 2 * p.radius + 1, range(-ry, ry + 1)
        # each stage materialised once (XLA:CPU would recompute the census codes in every
        # gather, and the gathers in every consumer)
        cost = compute_once(functools.partial(cost_model, p=p))(L, R)
        if dx is None:
            C, ky = compute_once(functools.partial(cost_volume, base_x=bx, base_y=by, n=nx, offsets_y=oy))(
                cost
            )
        else:
            C, ky = compute_once(functools.partial(cost_volume, n=nx, offsets_y=oy))(
                cost, bx, by
            )  # (K, h, w)
        K = C.shape[0]
        if level >= p.sgm_from:
            base = jnp.zeros(L.shape, jnp.int32) if dx is None else bx  # the coarsest: unshifted
            smooth = functools.partial(sgm, P1=p.P1, P2=p.P2, shifted=dx is not None, scale=int16_scale(p))
            S = compute_once(smooth)(C, base)
        else:
            S = C
        k = jnp.argmin(S, 0)
        fx = bx + k
        if len(oy) == 1:  # one vertical offset (a rectified search): nothing to pick
            fy = jnp.full(k.shape, by + oy[0], jnp.int32)
        else:
            fy = by + jnp.asarray(list(oy), jnp.int32)[_pick(ky, k)]
        if level > 0:
            dx = median_filter(fx.astype(jnp.float32), p.median)
            dy = (
                median_filter(fy.astype(jnp.float32), p.median)
                if p.max_vertical > 0
                else fy.astype(jnp.float32)
            )
            continue
        inner = (k > 0) & (k < K - 1)
        fit = _equiangular if p.cost == "census" else _parabola
        if K == 3:  # inner only where k = 1: the three costs are the volume's planes, no gathers
            sub = fit(S[0], S[1], S[2])
        else:
            sub = fit(_pick(S, jnp.maximum(k - 1, 0)), _pick(S, k), _pick(S, jnp.minimum(k + 1, K - 1)))
        dx = median_filter(fx + jnp.where(inner, sub, 0.0), p.median)
        dy = fy.astype(jnp.float32)
        if p.refine:
            dx = compute_once(functools.partial(_refine, p=p))(L, R, dx, fy)
        if ry > 0:  # vertical sub-pixel: the same fit through the costs one row either side
            cy = cost.aggregate(jnp.concatenate([cost.candidates(fx, fy + o, 1) for o in (-1, 0, 1)]))
            dy = dy + fit(cy[0], cy[1], cy[2])
        return (
            dx,
            (median_filter(dy, p.median) if p.max_vertical > 0 else dy),
            _pick(C, k),
        )  # d_y = 0: no median


def _refine(left, right, dx, rows_dy, p: MatchParams):
    """:attr:`MatchParams.refine` Gauss-Newton steps of the horizontal disparity ``dx (H, W)``
    on the images (the right image's rows ``y − rows_dy``, integer)."""
    H, W = left.shape
    xs = jnp.arange(W, dtype=jnp.float32)[None, :]
    rows = jnp.clip(jnp.arange(H)[:, None] - rows_dy, 0, H - 1)
    padded = jnp.pad(right, ((0, 0), (1, 1)), mode="edge")
    grad = 0.5 * (padded[:, 2:] - padded[:, :-2])  # ∂R/∂x, central

    def sample(img, x):  # img at (rows, x), linear along x, clamped at the edges
        x = jnp.clip(x, 0.0, W - 1.0)
        x0 = jnp.minimum(jnp.floor(x), W - 2).astype(jnp.int32)
        f = x - x0
        a = img[rows, x0]
        return a + f * (img[rows, x0 + 1] - a)

    for _ in range(p.refine):
        x = xs - dx
        g = sample(grad, x)
        r = sample(right, x) - left
        num, den = box_sum(r * g, p.window), box_sum(g * g, p.window)
        step = jnp.where(den > 1e-6, num / jnp.where(den > 1e-6, den, 1.0), 0.0)
        dx = dx + jnp.clip(step, -0.5, 0.5)
    return dx


def _check(left, dx, dy, cost, back, params: MatchParams) -> Disparity:
    """The valid mask (textured, inside the right image, left-right consistent); NaN where invalid."""
    H, W = dx.shape
    xs = jnp.arange(W)[None, :].astype(jnp.float32)
    ys = jnp.arange(H)[:, None].astype(jnp.float32)
    valid = (xs - dx >= 0) & (xs - dx <= W - 1) & (ys - dy >= 0) & (ys - dy <= H - 1)
    if params.min_texture > 0:
        n = float(params.window**2)
        s1 = box_sum(left, params.window)
        var = (box_sum(left * left, params.window) - s1 * s1 / n) / n
        valid &= var >= params.min_texture**2
    # the right pixel of each match (nearest, clipped)
    rx = jnp.clip(jnp.round(xs - dx).astype(jnp.int32), 0, W - 1)
    ry = jnp.clip(jnp.round(ys - dy).astype(jnp.int32), 0, H - 1)
    if params.occlusion_check:  # the largest disparity that claims each right pixel wins it
        claim = jnp.full((H, W), -jnp.inf, jnp.float32).at[ry, rx].max(jnp.where(valid, dx, -jnp.inf))
        valid &= dx >= claim[ry, rx] - params.lr_tolerance
    if back is not None:
        rdx, rdy = back[0][:, ::-1], back[1][:, ::-1]  # right x matches left x + rdx, y − rdy
        if params.max_vertical == 0:  # a rectified search: d_y = 0 both ways
            valid &= jnp.abs(jnp.take_along_axis(rdx, rx, 1) - dx) <= params.lr_tolerance
        else:
            valid &= (jnp.abs(rdx[ry, rx] - dx) <= params.lr_tolerance) & (
                jnp.abs(-rdy[ry, rx] - dy) <= params.lr_tolerance
            )
    nan = jnp.float32(jnp.nan)
    return Disparity(jnp.where(valid, dx, nan), jnp.where(valid, dy, nan), cost, valid)


def row_bands(H: int, p: MatchParams):
    """The row bands of ``p.stripes``: their height and ``(start, core_start, core_end)`` each
    (one band: the whole image)."""
    if p.stripes == 1:
        return H, [(0, 0, H)]
    margin = 2 * 2**p.levels if p.stripe_margin is None else p.stripe_margin
    core = -(-H // p.stripes)
    h = min(H, core + 2 * margin)
    cores = [(i * core, min(H, (i + 1) * core)) for i in range(p.stripes) if i * core < H]
    return h, [(max(0, min(c0 - margin, H - h)), c0, c1) for c0, c1 in cores]


def _join(parts, bands):
    """The core rows of each band's ``(..., h, W)`` result, stacked back into the image."""
    return jnp.concatenate([x[c0 - s0 : c1 - s0] for x, (s0, c0, c1) in zip(parts, bands)], 0)


def _check_size(shape, p: MatchParams):
    h, _ = row_bands(shape[0], p)
    min_side = max(p.window, p.aggregate, 5) * 2**p.levels
    if min(h, shape[1]) < min_side:
        what = f"bands of {h} rows" if p.stripes > 1 else f"image {tuple(shape)}"
        raise ValueError(
            f"{what} too small for {p.levels} levels and a {p.window}-px window "
            f"(needs >= {min_side} px a side)"
        )


@functools.partial(jax.jit, static_argnames=("params",))
def _match(left, right, params: MatchParams) -> Disparity:
    _check_size(left.shape, params)
    h, bands = row_bands(left.shape[0], params)

    def search(fn):  # each search its own XLA computation: fused, XLA:CPU recomputes the stages
        run = compute_once(functools.partial(fn, p=params))
        if len(bands) == 1:
            return run(left, right)
        out = jax.vmap(run)(*(jnp.stack([x[s0 : s0 + h] for s0, _, _ in bands]) for x in (left, right)))
        return tuple(_join(list(o), bands) for o in out)

    dx, dy, cost = search(_one_way)
    back = search(_back) if params.lr_check else None
    return _check(left, dx, dy, cost, back, params)


def _back(left, right, p: MatchParams):
    """The right image's search, run as a left search on the mirrored pair: (dx, dy) mirrored."""
    return _one_way(right[:, ::-1], left[:, ::-1], p)[:2]


_one_way_jit = jax.jit(_one_way, static_argnames=("p",))
_back_jit = jax.jit(_back, static_argnames=("p",))


@functools.partial(jax.jit, static_argnames=("params",))
def _finish(left, forward, back, params: MatchParams) -> Disparity:
    """Join the bands' results and check them, in one computation: ``forward`` holds one
    ``(dx, dy, cost)`` per band, ``back`` one ``(dx, dy)`` per band (or is None)."""
    _, bands = row_bands(left.shape[0], params)

    def joined(parts):
        return parts[0] if len(bands) == 1 else tuple(_join(list(p), bands) for p in zip(*parts))

    return _check(left, *joined(forward), None if back is None else joined(back), params)


def match(
    left, right, params: MatchParams | None = None, *, executor: concurrent.futures.Executor | None = None
) -> Disparity:
    """Match a stereo pair coarse to fine (module docstring).

    Args:
      left, right: ``(H, W)`` grey images (or ``(H, W, 3)`` RGB: converted with :func:`to_gray`),
        same size, any dtype (float32 inside); under ``jax.vmap`` / ``jax.jit`` pass ``(H, W)``
        float arrays.
      params: :class:`MatchParams`.
      executor: runs the searches of a concrete pair, a :class:`concurrent.futures.Executor`
        the caller owns (and shuts down), e.g. one thread pool for every frame of a camera
        loop; None: a pool of two threads for this call (``max_workers=1``: one after the
        other).

    Returns:
      :class:`Disparity` of the left image.

    Called on concrete arrays, the searches (the left-right check's two, times the
    ``stripes`` bands) run on the executor's threads, each its own computation (one search does
    not keep two cores busy, so two in flight overlap); traced, they are one computation (the
    bands under ``vmap``). Both give the same numbers.
    """
    params = MatchParams() if params is None else params
    if isinstance(left, jax.core.Tracer) or isinstance(right, jax.core.Tracer):
        return _match(left, right, params)
    left, right = to_gray(left), to_gray(right)
    if left.shape != right.shape:
        raise ValueError(f"left and right images differ in size: {left.shape} vs {right.shape}")
    if not (np.all(np.isfinite(left)) and np.all(np.isfinite(right))):
        raise ValueError("images contain NaN or inf")
    _check_size(left.shape, params)
    h, bands = row_bands(left.shape[0], params)
    searches = [_one_way_jit] + ([_back_jit] if params.lr_check else [])
    tasks = [(fn, s0) for fn in searches for s0, _, _ in bands]

    def run(task):
        fn, s0 = task
        return jax.block_until_ready(fn(left[s0 : s0 + h], right[s0 : s0 + h], p=params))

    if executor is None:
        with concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="jaxcloth-match") as pool:
            done = list(pool.map(run, tasks))
    else:
        done = list(executor.map(run, tasks))
    n = len(bands)
    return _finish(left, done[:n], done[n:] if params.lr_check else None, params=params)

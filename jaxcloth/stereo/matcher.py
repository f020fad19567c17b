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
mode), which run on two threads when ``match`` is called eagerly.

Convention (the CLI's and the data's): left pixel ``(x, y)`` matches right pixel
``(x − d, y − d_y)``; ``d`` is channel 0, ``d_y`` channel 1 of :attr:`Disparity.field`.

Census with SGM is the default because it measured best on the benchmark's 8 primary pairs
(``experiments/bench_stereo.py``, mean bad-2.0, each method given the pairs as stored, in
colour): 5.5 % with these defaults (9.3 Mpix/s on two cores) and 6.25 % with
``lr_check=False, occlusion_check=True, stripes=2`` (13.2 Mpix/s), against OpenCV's StereoSGBM
on the same colour pairs 6.4 % (HH, 2.9 Mpix/s) and 6.3 % (3WAY, 8.0 Mpix/s): 1.15× and 1.64×
the throughput of 3WAY, in one run (1.20× and 1.73× in a second). StereoSGBM on the grey images
is faster and less accurate (3WAY: 7.6 %, 12.2 Mpix/s; the two settings above are 0.76× and
1.08× of it, 0.70× and 1.01× in the second run). Measured earlier on the grey images: 5.4 % with
``radius=2`` (0.75× the speed, before the last speed-ups), 4.8 % with ``radius=2, sgm_from=0``
(a third of the speed, likewise), 8.1 % and 10.3 % for ZNCC (windows 5 and 7) with the same
smoothing, and 11.2 % for the ZNCC search without SGM that this module had before. The VM's
speed drifts from day to day; the ratios are what carries over.

Census SGM runs in exact int16 arithmetic where the costs and penalties allow it (the
defaults do: :func:`_int16_scale`), which made the default setting 1.26× and the fast one
1.09× faster (geometric means over the 8 pairs, the float32 paths in the same run).

Every size is static (``MatchParams`` is hashable): ``match`` jits once per image size and
``jax.vmap`` runs it over a batch of pairs.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxcloth._xla import compute_once
from jaxcloth.geometry.filters import box_sum

__all__ = ["MatchParams", "Disparity", "match", "to_gray"]

_BINOMIAL = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0
_COSTS = ("census", "zncc")


@dataclasses.dataclass(frozen=True)
class MatchParams:
    """Matcher settings (pixels of the full-resolution image; all static).

    Attributes:
      max_disparity: largest horizontal disparity searched, px.
      min_disparity: smallest, px (negative for verged heads).
      max_vertical: vertical disparity searched either way, px (0 for rectified pairs).
      levels: pyramid halvings (the coarsest level is 1 / 2^levels of the image).
      cost: ``"census"`` (Hamming distance of census transforms) or ``"zncc"`` (1 − ZNCC).
      window: census window side, or ZNCC window side, px at every level (odd; census ≤ 9).
      aggregate: box over which census costs are averaged, px (odd; 1: none).
      zncc_weight: ZNCC cost scale, ``zncc_weight · (1 − ZNCC)`` (cost units of ``P1``/``P2``).
      P1: SGM penalty for a 1-px disparity step between neighbours (census: bits).
      P2: SGM penalty for a larger step (a discontinuity).
      sgm_from: the finest level whose costs SGM smooths (0: every level; slower, more accurate).
      radius: horizontal residual searched at each finer level, px of that level.
      radius_y: vertical residual searched at each finer level (0 when ``max_vertical`` is 0).
      median: median filter side between levels and after the finest (1: none; 3 or 5).
      min_texture: smallest standard deviation of the left image over a ``window`` box (image
        units) of a valid match: on a flat patch every candidate costs the same.
      lr_tolerance: largest left-right disagreement of a valid match, px.
      lr_check: run the left-right check (a second search, from the right image).
      occlusion_check: reject a match whose right pixel is also the match of a larger
        disparity (the uniqueness constraint: it is occluded), within ``lr_tolerance``; no
        second search, so about half the work of the left-right check.
      stripes: match ``stripes`` bands of rows independently (each with ``stripe_margin`` rows
        of context either side; on two threads when called eagerly, like StereoSGBM's 3WAY
        mode), and join them. SGM's vertical paths end at a band's edge, inside the margin.
      stripe_margin: rows of context either side of a band, px; None: ``4 · 2^levels`` (four
        rows of the coarsest level; on the benchmark 2, 3, 4 and 8 coarsest rows gave the same
        mean bad-2.0 within 0.02 points).
    """

    max_disparity: int = 64
    min_disparity: int = 0
    max_vertical: int = 0
    levels: int = 2
    cost: str = "census"
    window: int = 7
    aggregate: int = 3
    zncc_weight: float = 14.0
    P1: float = 1.1
    P2: float = 13.0
    sgm_from: int = 1
    radius: int = 1
    radius_y: int = 1
    median: int = 3
    min_texture: float = 1.0
    lr_tolerance: float = 1.0
    lr_check: bool = True
    occlusion_check: bool = False
    stripes: int = 1
    stripe_margin: int | None = None

    def __post_init__(self):
        if self.max_disparity <= self.min_disparity:
            raise ValueError(
                f"max_disparity ({self.max_disparity}) must exceed min_disparity ({self.min_disparity})"
            )
        if self.cost not in _COSTS:
            raise ValueError(f"cost must be one of {_COSTS}, got {self.cost!r}")
        if self.window < 3 or self.window % 2 == 0 or (self.cost == "census" and self.window > 9):
            raise ValueError(f"window must be odd, >= 3 (and <= 9 for census), got {self.window}")
        if self.aggregate < 1 or self.aggregate % 2 == 0:
            raise ValueError(f"aggregate must be odd and >= 1, got {self.aggregate}")
        if self.levels < 0 or self.radius < 1 or self.radius_y < 0 or self.max_vertical < 0:
            raise ValueError("levels >= 0, radius >= 1, radius_y >= 0 and max_vertical >= 0 are required")
        if self.median not in (1, 3, 5):
            raise ValueError(f"median must be 1, 3 or 5, got {self.median}")
        if not (0 <= self.P1 <= self.P2):
            raise ValueError(f"0 <= P1 <= P2 is required, got P1={self.P1}, P2={self.P2}")
        if self.stripes < 1 or (self.stripe_margin is not None and self.stripe_margin < 0):
            raise ValueError(
                f"stripes >= 1 and stripe_margin >= 0 are required, got {self.stripes}, {self.stripe_margin}"
            )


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
    return a.astype(np.float32)


def _down(img):
    """Blur with the 5-tap binomial (edge-replicated) and keep the even pixels: the blur is
    computed at those pixels only (strided slices; equal to blurring, then decimating)."""
    H, W = img.shape[-2:]
    xp = jnp.pad(img, [(0, 0)] * (img.ndim - 2) + [(2, 2), (2, 2)], mode="edge")

    def blur(a, axis, n):  # outputs at the even pixels 0, 2, ..., 2(n − 1) of ``axis``
        def tap(k):
            return lax.slice_in_dim(a, 2 + k, 2 + k + 2 * n - 1, stride=2, axis=axis)

        w0, w1, w2 = (np.float32(w) for w in _BINOMIAL[2:])
        return tap(0) * w0 + (tap(1) + tap(-1)) * w1 + (tap(2) + tap(-2)) * w2

    return blur(blur(xp, -2, (H + 1) // 2), -1, (W + 1) // 2)


def _up(field, shape):
    """Sample a coarse field at (y / 2, x / 2) (the decimation keeps even pixels), values × 2:
    even pixels take the coarse value, odd ones the mean of their two neighbours (the last
    clipped), by slices (no gathers)."""

    def axis(f, n_out, ax):
        sl = functools.partial(lax.slice_in_dim, f, axis=ax)
        nxt = jnp.concatenate([sl(1, None), sl(-1, None)], ax)  # the next pixel (the last: itself)
        both = jnp.stack([f, 0.5 * (f + nxt)], ax + 1)  # (..., n, 2, ...): even, odd
        shape = list(f.shape)
        shape[ax] *= 2
        return lax.slice_in_dim(both.reshape(shape), 0, n_out, axis=ax)

    return 2.0 * axis(axis(field, shape[0], 0), shape[1], 1)


def _median(x, size):
    """``size`` × ``size`` median filter (edge-replicated). 3 × 3: each column's three values
    sorted once, then the median of the window is the median of (the largest of its three
    column minima, the median of its column medians, the smallest of its column maxima), an
    exact identity for 3 × 3 windows (no sort, which is slow on XLA:CPU)."""
    if size == 1:
        return x
    r = size // 2
    xp = jnp.pad(x, r, mode="edge")
    H, W = x.shape
    if size != 3:
        taps = [xp[i : i + H, j : j + W] for i in range(size) for j in range(size)]
        return jnp.median(jnp.stack(taps), axis=0)
    a, b, c = xp[:-2], xp[1:-1], xp[2:]  # (H, W + 2): the rows above, at and below
    lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
    lo, mid, hi = jnp.minimum(lo, c), jnp.minimum(hi, jnp.maximum(lo, c)), jnp.maximum(hi, c)
    cols = [slice(j, j + W) for j in range(3)]
    big_lo = jnp.maximum(jnp.maximum(lo[:, cols[0]], lo[:, cols[1]]), lo[:, cols[2]])
    small_hi = jnp.minimum(jnp.minimum(hi[:, cols[0]], hi[:, cols[1]]), hi[:, cols[2]])
    return _med3(big_lo, _med3(mid[:, cols[0]], mid[:, cols[1]], mid[:, cols[2]]), small_hi)


def _med3(a, b, c):
    return jnp.maximum(jnp.minimum(a, b), jnp.minimum(jnp.maximum(a, b), c))


def _census(img, window):
    """Census transform: ``(n_words, H, W)`` uint32, bit set where a neighbour is darker than
    the centre (edge-replicated), ``window² − 1`` bits in 32-bit words."""
    H, W = img.shape
    r = window // 2
    xp = jnp.pad(img, r, mode="edge")
    words, code, bit = [], jnp.zeros((H, W), jnp.uint32), 0
    for i in range(window):
        for j in range(window):
            if i == r and j == r:
                continue
            code = code | ((xp[i : i + H, j : j + W] < img).astype(jnp.uint32) << bit)
            bit += 1
            if bit == 32:
                words.append(code)
                code, bit = jnp.zeros((H, W), jnp.uint32), 0
    if bit:
        words.append(code)
    return jnp.stack(words)


def _gather(image, bx, by):
    """``image[..., y − by, x − bx]`` (clipped) and whether it lies inside ``(H, W)``; ``bx``, ``by``
    ``(H, W)`` int arrays, or Python ints (a shift: no gather)."""
    H, W = image.shape[-2:]
    if isinstance(bx, int) and isinstance(by, int):
        # edge-padded by the shift either side: pixel (y, x) of the cut holds image[y − by, x − bx]
        pad = jnp.pad(image, [(0, 0)] * (image.ndim - 2) + [(abs(by),) * 2, (abs(bx),) * 2], mode="edge")
        oy, ox = abs(by) - by, abs(bx) - bx
        cx, cy = np.arange(W)[None, :] - bx, np.arange(H)[:, None] - by
        inb = jnp.asarray((cx >= 0) & (cx < W) & (cy >= 0) & (cy < H))
        return pad[..., oy : oy + H, ox : ox + W], inb
    cx, cy = jnp.arange(W)[None, :] - bx, jnp.arange(H)[:, None] - by
    inb = (cx >= 0) & (cx < W) & (cy >= 0) & (cy < H)
    idx = (jnp.clip(cy, 0, H - 1) * W + jnp.clip(cx, 0, W - 1)).reshape(-1)
    flat = image.reshape(*image.shape[:-2], H * W)
    return flat[..., idx].reshape(image.shape), inb


def _gather_run(image, bx, by, n):
    """``image[..., y − by, x − bx − k]`` for ``k < n`` (clipped, like :func:`_gather`):
    ``(..., H, W, n)``, and whether each lies inside ``(H, W)``: ``(H, W, n)``. One gather of
    ``n`` neighbouring pixels per ``(y, x)`` from the image's runs ``runs[..., y, x', k] =
    image[..., y, x' − k]`` (``n`` edge-padded copies), instead of ``n`` gathers."""
    H, W = image.shape[-2:]
    lead = [(0, 0)] * (image.ndim - 1)
    runs = jnp.stack([jnp.pad(image, lead + [(k, n - 1 - k)], mode="edge") for k in range(n)], -1)
    Wp = W + n - 1
    cx, cy = jnp.arange(W)[None, :] - bx, jnp.arange(H)[:, None] - by
    idx = (jnp.clip(cy, 0, H - 1) * Wp + jnp.clip(cx, 0, Wp - 1)).reshape(-1)
    g = runs.reshape(*image.shape[:-2], H * Wp, n)[..., idx, :].reshape(*image.shape, n)
    k = np.arange(n)
    inb = (cx[..., None] - k >= 0) & (cx[..., None] - k < W) & ((cy >= 0) & (cy < H))[..., None]
    return g, inb


@jax.tree_util.register_pytree_node_class
class _CensusCost:
    """Census costs: the Hamming distance of ``window`` × ``window`` census codes, averaged over
    an ``aggregate`` box. A pytree (the codes are its leaves): computed once per level."""

    def __init__(self, cl, cr, window, aggregate):
        self.cl, self.cr, self.window, self.agg = cl, cr, window, aggregate
        self.bad = float(window * window - 1)  # outside the right image: every bit differs

    @classmethod
    def of(cls, left, right, p: MatchParams):
        return cls(_census(left, p.window), _census(right, p.window), p.window, p.aggregate)

    def tree_flatten(self):
        return (self.cl, self.cr), (self.window, self.agg)

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        return cls(*leaves, *aux)

    def candidates(self, bx, by, n):
        """Unaggregated costs ``(n, H, W)`` of the disparities ``bx + k`` (right x − bx − k, y − by)."""
        if not (isinstance(bx, int) and isinstance(by, int)):
            g, inb = _gather_run(self.cr, bx, by, n)  # (n_words, H, W, n)
            c = jnp.sum(lax.population_count(self.cl[..., None] ^ g), 0).astype(jnp.float32)
            return jnp.moveaxis(jnp.where(inb, c, self.bad), -1, 0)
        out = []
        for k in range(n):  # shifts
            g, inb = _gather(self.cr, bx + k, by)
            c = jnp.sum(lax.population_count(self.cl ^ g), 0).astype(jnp.float32)
            out.append(jnp.where(inb, c, self.bad))
        return jnp.stack(out)

    def aggregate(self, costs):
        return box_sum(costs, self.agg) / float(self.agg**2) if self.agg > 1 else costs


@jax.tree_util.register_pytree_node_class
class _ZNCCCost:
    """``zncc_weight · (1 − ZNCC)`` over a ``window`` box (box filters); a pytree like census."""

    def __init__(self, left, right, sl, vl, window, weight):
        self.left, self.right, self.sl, self.vl = left, right, sl, vl
        self.w, self.n, self.weight = window, float(window**2), weight

    @classmethod
    def of(cls, left, right, p: MatchParams):
        n = float(p.window**2)
        sl = box_sum(left, p.window)
        return cls(left, right, sl, box_sum(left * left, p.window) - sl * sl / n, p.window, p.zncc_weight)

    def tree_flatten(self):
        return (self.left, self.right, self.sl, self.vl), (self.w, self.weight)

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        return cls(*leaves, *aux)

    def candidates(self, bx, by, n):
        if isinstance(bx, int) and isinstance(by, int):  # shifts
            g, inb = zip(*(_gather(self.right, bx + k, by) for k in range(n)))
            g, inb = jnp.stack(g), jnp.stack(inb)  # (n, H, W)
        else:
            g, inb = (jnp.moveaxis(a, -1, 0) for a in _gather_run(self.right, bx, by, n))
        sr = box_sum(g, self.w)
        vr = box_sum(g * g, self.w) - sr * sr / self.n
        cov = box_sum(self.left * g, self.w) - self.sl * sr / self.n
        z = cov / jnp.sqrt(jnp.maximum(self.vl * vr, 1e-12))
        return jnp.where(inb, self.weight * (1.0 - z), 2.0 * self.weight)

    def aggregate(self, costs):
        return costs  # the ZNCC window is its aggregation


def _volume(cost, base_x, base_y, n, offsets_y):
    """Costs of the candidates ``base_x + k`` (``k < n``): ``(n, H, W)`` (each horizontal
    candidate at its best vertical offset ``base_y + offsets_y``) and the index of that offset."""
    vol = cost.aggregate(jnp.stack([cost.candidates(base_x, base_y + oy, n) for oy in offsets_y]))
    if len(offsets_y) == 1:
        return vol[0], jnp.zeros(vol.shape[1:], jnp.int32)
    return jnp.min(vol, 0), jnp.argmin(vol, 0)


def _cost_model(left, right, p: MatchParams):
    return (_CensusCost if p.cost == "census" else _ZNCCCost).of(left, right, p)


def _sgm_paths(C, base, P1, P2, shifted, axis):
    """Both SGM paths along ``axis`` (1: columns, 2: rows) of ``C (K, H, W)``, the costs of the
    candidates ``base + k`` (``base (H, W)`` int); returns the sum of the two path costs
    ``(K, H, W)``. The scan runs over the path's pixels, the forward and the backward path side
    by side in its lanes (``(K, 2M)`` a step), and starts from zero path costs with no step,
    so its first output is the cost itself."""
    K = C.shape[0]
    xs = jnp.moveaxis(C, axis, 0)  # (N, K, M)
    M = xs.shape[-1]
    xs = jnp.concatenate([xs, xs[::-1]], -1)  # (N, K, 2M): forward lanes, then backward
    dt = C.dtype
    P1, P2 = np.asarray(P1, dt), np.asarray(P2, dt)
    # the edge rows of the unshifted carry: never a minimum (integers: far above any path cost)
    big = np.inf if jnp.issubdtype(dt, jnp.floating) else jnp.iinfo(dt).max // 2
    if shifted:
        # This pixel's candidate i and the previous pixel's candidate j differ by db + i − j
        # in absolute disparity (db: the step of the base), so a step is a (K, K) min-plus
        # product with the penalties T[i, j] (0, P1 or P2) of those differences, made per step
        # from its 2K − 1 diagonals (cheaper than a precomputed (N, K, K, 2M) array). Any j may
        # be reached for P2, so min_j(prev_j + T[i, j]) ≤ min(prev) + P2.
        b = jnp.moveaxis(base, axis - 1, 0)
        b = jnp.concatenate([b, b[::-1]], -1)  # (N, 2M)
        db = jnp.concatenate([jnp.zeros_like(b[:1]), b[1:] - b[:-1]], 0)
        diag = jnp.arange(-(K - 1), K)[:, None]  # i − j
        pick = np.subtract.outer(np.arange(K), np.arange(K)) + K - 1  # (K, K) → its diagonal

        def step(prev, inp):
            cost, d = inp  # (K, 2M), (2M,)
            delta = jnp.abs(d[None] + diag)  # (2K − 1, 2M)
            t = jnp.where(delta == 0, np.asarray(0, dt), jnp.where(delta == 1, P1, P2))[pick]
            out = cost + jnp.min(prev[None] + t, 1) - jnp.min(prev, 0)
            return out, out

        _, Ls = lax.scan(step, jnp.zeros(xs.shape[1:], dt), (xs, db))
    else:
        edge = jnp.full((1, 2 * M), big, dt)

        def step(pad, cost):  # pad: the previous path costs between two edge rows, (K + 2, 2M)
            prev = pad[1:-1]
            m = jnp.min(prev, 0)
            out = cost + jnp.minimum(jnp.minimum(prev, jnp.minimum(pad[:-2], pad[2:]) + P1), m + P2) - m
            return jnp.concatenate([edge, out, edge], 0), out

        _, Ls = lax.scan(step, jnp.concatenate([edge, jnp.zeros(xs.shape[1:], dt), edge], 0), xs)
    S = Ls[..., :M] + Ls[::-1, :, M:]  # forward + backward at each pixel: (N, K, M)
    return jnp.moveaxis(S, 0, axis)


def _sgm(C, base, P1, P2, shifted, scale=None):
    """Four-path SGM of ``C (K, H, W)``: the summed path costs ``(K, H, W)`` float32.

    With an integer ``scale`` (:func:`_int16_scale`), the costs and penalties times ``scale``
    are integers, and the paths run in exact int16 arithmetic (twice the lanes of float32 in
    a vector register: 1.8-2.6x faster on the benchmark's larger volumes); the sums are
    returned divided by ``scale``."""
    if scale is not None:
        C = jnp.round(C * np.float32(scale)).astype(jnp.int16)
        P1, P2 = round(P1 * scale), round(P2 * scale)
    S = _sgm_paths(C, base, P1, P2, shifted, 2) + _sgm_paths(C, base, P1, P2, shifted, 1)
    return S if scale is None else S.astype(jnp.float32) / np.float32(scale)


def _int16_scale(p: MatchParams) -> int | None:
    """The smallest ``scale`` that makes census SGM exact in int16, or None (float32 SGM).

    A census cost is a mean of Hamming distances over the ``aggregate`` box, so ``aggregate²``
    times it is an integer; ``scale`` is ``aggregate²`` times the least of 1, 2, 5, 10, ..., 100
    that also makes ``P1`` and ``P2`` integers. A path's cost is at most the largest cost plus
    ``P2`` (each step subtracts the previous pixel's minimum), so the four paths' sum is at most
    ``4 (window² − 1 + P2) scale``, which must stay below 2^15."""
    if p.cost != "census":
        return None
    for q in (1, 2, 5, 10, 20, 50, 100):
        scale = p.aggregate**2 * q
        if all(abs(v * scale - round(v * scale)) < 1e-6 for v in (p.P1, p.P2)):
            return scale if 4 * (p.window**2 - 1 + p.P2) * scale < 2**15 else None
    return None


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
        pyr_l.append(_down(pyr_l[-1]))
        pyr_r.append(_down(pyr_r[-1]))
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
            dx = jnp.clip(_up(dx, L.shape), p.min_disparity / s_l, p.max_disparity / s_l)
            dy = jnp.clip(_up(dy, L.shape), -p.max_vertical / s_l, p.max_vertical / s_l)
            bx = jnp.round(dx).astype(jnp.int32) - p.radius
            by = jnp.round(dy).astype(jnp.int32)
            nx, oy = 2 * p.radius + 1, range(-ry, ry + 1)
        # each stage materialised once (XLA:CPU would recompute the census codes in every
        # gather, and the gathers in every consumer)
        cost = compute_once(functools.partial(_cost_model, p=p))(L, R)
        if dx is None:
            C, ky = compute_once(functools.partial(_volume, base_x=bx, base_y=by, n=nx, offsets_y=oy))(cost)
        else:
            C, ky = compute_once(functools.partial(_volume, n=nx, offsets_y=oy))(cost, bx, by)  # (K, h, w)
        K = C.shape[0]
        if level >= p.sgm_from:
            base = jnp.zeros(L.shape, jnp.int32) if dx is None else bx  # the coarsest: unshifted
            sgm = functools.partial(_sgm, P1=p.P1, P2=p.P2, shifted=dx is not None, scale=_int16_scale(p))
            S = compute_once(sgm)(C, base)
        else:
            S = C
        k = jnp.argmin(S, 0)
        fx = bx + k
        if len(oy) == 1:  # one vertical offset (a rectified search): nothing to pick
            fy = jnp.full(k.shape, by + oy[0], jnp.int32)
        else:
            fy = by + jnp.asarray(list(oy), jnp.int32)[_pick(ky, k)]
        if level > 0:
            dx = _median(fx.astype(jnp.float32), p.median)
            dy = _median(fy.astype(jnp.float32), p.median) if p.max_vertical > 0 else fy.astype(jnp.float32)
            continue
        inner = (k > 0) & (k < K - 1)
        fit = _equiangular if p.cost == "census" else _parabola
        sub = fit(_pick(S, jnp.maximum(k - 1, 0)), _pick(S, k), _pick(S, jnp.minimum(k + 1, K - 1)))
        dx = _median(fx + jnp.where(inner, sub, 0.0), p.median)
        dy = fy.astype(jnp.float32)
        if ry > 0:  # vertical sub-pixel: the same fit through the costs one row either side
            cy = cost.aggregate(jnp.concatenate([cost.candidates(fx, fy + o, 1) for o in (-1, 0, 1)]))
            dy = dy + fit(cy[0], cy[1], cy[2])
        return dx, (_median(dy, p.median) if p.max_vertical > 0 else dy), _pick(C, k)  # d_y = 0: no median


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


def _bands(H: int, p: MatchParams):
    """The row bands of ``p.stripes``: their height and ``(start, core_start, core_end)`` each
    (one band: the whole image)."""
    if p.stripes == 1:
        return H, [(0, 0, H)]
    margin = 4 * 2**p.levels if p.stripe_margin is None else p.stripe_margin
    core = -(-H // p.stripes)
    h = min(H, core + 2 * margin)
    cores = [(i * core, min(H, (i + 1) * core)) for i in range(p.stripes) if i * core < H]
    return h, [(max(0, min(c0 - margin, H - h)), c0, c1) for c0, c1 in cores]


def _join(parts, bands):
    """The core rows of each band's ``(..., h, W)`` result, stacked back into the image."""
    return jnp.concatenate([x[c0 - s0 : c1 - s0] for x, (s0, c0, c1) in zip(parts, bands)], 0)


def _check_size(shape, p: MatchParams):
    h, _ = _bands(shape[0], p)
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
    h, bands = _bands(left.shape[0], params)

    def search(fn):  # each search its own XLA computation (fused, XLA:CPU ran the pair 3x slower)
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
    _, bands = _bands(left.shape[0], params)

    def joined(parts):
        return parts[0] if len(bands) == 1 else tuple(_join(list(p), bands) for p in zip(*parts))

    return _check(left, *joined(forward), None if back is None else joined(back), params)


_POOL = concurrent.futures.ThreadPoolExecutor(2, thread_name_prefix="jaxcloth-match")


def match(left, right, params: MatchParams | None = None) -> Disparity:
    """Match a stereo pair coarse to fine (module docstring).

    Args:
      left, right: ``(H, W)`` grey images (or ``(H, W, 3)`` RGB: converted with :func:`to_gray`),
        same size, any dtype (float32 inside); under ``jax.vmap`` / ``jax.jit`` pass ``(H, W)``
        float arrays.
      params: :class:`MatchParams`.

    Returns:
      :class:`Disparity` of the left image.

    Called on concrete arrays, the searches (the left-right check's two, times the
    ``stripes`` bands) run on two threads, each its own computation (one search keeps about
    1.5 of this machine's two cores busy: measured 1.5x faster than on one core; the two
    searches together run 1.1-1.2x faster than one after the other); traced, they are one
    computation (the bands under ``vmap``). Both give the same numbers.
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
    h, bands = _bands(left.shape[0], params)
    searches = [_one_way_jit] + ([_back_jit] if params.lr_check else [])
    tasks = [(fn, s0) for fn in searches for s0, _, _ in bands]

    def run(task):
        fn, s0 = task
        return jax.block_until_ready(fn(left[s0 : s0 + h], right[s0 : s0 + h], p=params))

    done = list(_POOL.map(run, tasks))
    n = len(bands)
    return _finish(left, done[:n], done[n:] if params.lr_check else None, params=params)

"""Coarse-to-fine stereo matching with horizontal and vertical disparity (the paper's C3D, in JAX).

The robot head's matcher (C3D) correlates image pyramids coarse to fine and finds a 2-D
disparity per pixel, so it also works on pairs that are not exactly rectified. This is its JAX
counterpart:

1. Gaussian pyramids of both images (``levels`` halvings, 5-tap binomial blur).
2. Coarsest level: exhaustive search over horizontal disparities ``[min, max] / 2^L`` and
   vertical disparities ``±max_vertical / 2^L`` with zero-mean normalised cross-correlation
   (ZNCC) over a ``window`` × ``window`` window (box filters).
3. Each finer level: the field is upsampled ×2 (values ×2), rounded, and a residual ``±radius``
   (x) × ``±radius_y`` (y) is searched around it per pixel (the right image gathered at the
   propagated offsets), again by ZNCC.
4. Between levels the field is smoothed with a ``median`` × ``median`` median filter; at the
   finest level a parabola through the correlation scores refines x and y to sub-pixel.
5. A left-right check (the same search from the right image) rejects occlusions and
   mismatches; ``valid`` also needs a ZNCC score above ``min_score`` and image texture.

Convention (the CLI's and the data's): left pixel ``(x, y)`` matches right pixel
``(x − d, y − d_y)``; ``d`` is channel 0, ``d_y`` channel 1 of :attr:`Disparity.field`.

Every size is static (``MatchParams`` is hashable): ``match`` jits once per image size and
``jax.vmap`` runs it over a batch of pairs.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth._xla import compute_once
from jaxcloth.geometry.filters import box_sum, correlate1d

__all__ = ["MatchParams", "Disparity", "match", "to_gray"]

_BINOMIAL = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0


@dataclasses.dataclass(frozen=True)
class MatchParams:
    """Matcher settings (pixels of the full-resolution image; all static).

    Attributes:
      max_disparity: largest horizontal disparity searched, px.
      min_disparity: smallest, px (negative for verged heads).
      max_vertical: vertical disparity searched either way, px (0 for rectified pairs).
      levels: pyramid halvings (the coarsest level is 1 / 2^levels of the image).
      window: ZNCC window side, px at every level (odd).
      radius: horizontal residual searched at each finer level, px of that level.
      radius_y: vertical residual searched at each finer level (0 when ``max_vertical`` is 0).
      median: median filter side between levels (1: none).
      min_score: smallest ZNCC score of a valid match.
      min_texture: smallest standard deviation of the left window (image units) of a valid match.
      lr_tolerance: largest left-right disagreement of a valid match, px.
      lr_check: run the left-right check.
    """

    max_disparity: int = 64
    min_disparity: int = 0
    max_vertical: int = 0
    levels: int = 3
    window: int = 7
    radius: int = 2
    radius_y: int = 1
    median: int = 3
    min_score: float = 0.3
    min_texture: float = 1.0
    lr_tolerance: float = 1.0
    lr_check: bool = True

    def __post_init__(self):
        if self.max_disparity <= self.min_disparity:
            raise ValueError(
                f"max_disparity ({self.max_disparity}) must exceed min_disparity ({self.min_disparity})"
            )
        if self.window < 3 or self.window % 2 == 0:
            raise ValueError(f"window must be odd and >= 3, got {self.window}")
        if self.levels < 0 or self.radius < 1 or self.radius_y < 0 or self.max_vertical < 0:
            raise ValueError("levels >= 0, radius >= 1, radius_y >= 0 and max_vertical >= 0 are required")
        if self.median < 1 or self.median % 2 == 0:
            raise ValueError(f"median must be odd and >= 1, got {self.median}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Disparity:
    """A 2-D disparity field of the left image.

    Attributes:
      dx: ``(H, W)`` horizontal disparity ``d``, px (left x matches right x − d); NaN invalid.
      dy: ``(H, W)`` vertical disparity ``d_y``, px (left y matches right y − d_y); NaN invalid.
      score: ``(H, W)`` ZNCC score of the match in [-1, 1].
      valid: ``(H, W)`` bool.
    """

    dx: jnp.ndarray
    dy: jnp.ndarray
    score: jnp.ndarray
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
    b = correlate1d(correlate1d(img, _BINOMIAL, -2, "nearest"), _BINOMIAL, -1, "nearest")
    return b[..., ::2, ::2]


def _up(field, shape):
    """Sample a coarse field at (y / 2, x / 2) (the decimation keeps even pixels), values × 2."""
    h, w = field.shape
    H, W = shape

    def axis_weights(n_out, n_in):
        t = jnp.arange(n_out) / 2.0
        i0 = jnp.clip(jnp.floor(t).astype(jnp.int32), 0, n_in - 1)
        i1 = jnp.clip(i0 + 1, 0, n_in - 1)
        return i0, i1, t - jnp.floor(t)

    y0, y1, wy = axis_weights(H, h)
    x0, x1, wx = axis_weights(W, w)
    top = field[y0][:, x0] * (1 - wx) + field[y0][:, x1] * wx
    bot = field[y1][:, x0] * (1 - wx) + field[y1][:, x1] * wx
    return 2.0 * (top * (1 - wy[:, None]) + bot * wy[:, None])


# Paeth's 19-exchange network: the 5th of 9 values (a sort network; no sort on XLA:CPU)
_MED9 = ((1, 2), (4, 5), (7, 8), (0, 1), (3, 4), (6, 7), (1, 2), (4, 5), (7, 8), (0, 3), (5, 8), (4, 7),
         (3, 6), (1, 4), (2, 5), (4, 7), (4, 2), (6, 4), (4, 2))  # fmt: skip


def _median(x, size):
    """``size`` × ``size`` median filter (edge-replicated); 3 × 3 by a sorting network."""
    if size == 1:
        return x
    r = size // 2
    xp = jnp.pad(x, r, mode="edge")
    H, W = x.shape
    taps = [xp[i : i + H, j : j + W] for i in range(size) for j in range(size)]
    if size != 3:
        return jnp.median(jnp.stack(taps), axis=0)
    for a, b in _MED9:
        taps[a], taps[b] = jnp.minimum(taps[a], taps[b]), jnp.maximum(taps[a], taps[b])
    return taps[4]


class _Stats:
    """Window sums of the left image for ZNCC."""

    def __init__(self, left, window):
        self.n = float(window * window)
        self.w = window
        self.left = left
        self.sl = box_sum(left, window)
        self.vl = box_sum(left * left, window) - self.sl * self.sl / self.n

    def score(self, warped):
        sr = box_sum(warped, self.w)
        vr = box_sum(warped * warped, self.w) - sr * sr / self.n
        cov = box_sum(self.left * warped, self.w) - self.sl * sr / self.n
        return cov / jnp.sqrt(jnp.maximum(self.vl * vr, 1e-12))


def _gather(right, bx, by):
    """right[by, bx] with clipping; ``(H, W)`` integer index maps; also in-bounds."""
    H, W = right.shape
    inb = (bx >= 0) & (bx < W) & (by >= 0) & (by < H)
    idx = jnp.clip(by, 0, H - 1) * W + jnp.clip(bx, 0, W - 1)
    return right.reshape(-1)[idx.reshape(-1)].reshape(bx.shape), inb


def _search(stats, right, base_x, base_y, offsets_x, offsets_y):
    """ZNCC over integer offsets around integer base maps: scores ``(ny, nx, H, W)``."""
    H, W = right.shape
    xs = jnp.arange(W)[None, :]
    ys = jnp.arange(H)[:, None]

    def one(ox, oy):
        w, inb = _gather(right, xs - base_x - ox, ys - base_y - oy)
        s = stats.score(w)
        return jnp.where(inb, s, -2.0)

    return jax.vmap(lambda oy: jax.vmap(lambda ox: one(ox, oy))(offsets_x))(offsets_y)


def _parabola(sm, s0, sp):
    den = sm - 2.0 * s0 + sp
    off = jnp.where(den < -1e-6, 0.5 * (sm - sp) / den, 0.0)
    return jnp.clip(off, -0.5, 0.5)


def _one_way(left, right, p: MatchParams):
    """Coarse-to-fine search from ``left`` to ``right``: (dx, dy, score, texture_ok)."""
    pyr_l, pyr_r = [left], [right]
    for _ in range(p.levels):
        pyr_l.append(_down(pyr_l[-1]))
        pyr_r.append(_down(pyr_r[-1]))
    scale = 2**p.levels
    lo = int(np.floor(p.min_disparity / scale))
    hi = int(np.ceil(p.max_disparity / scale))
    vy = int(np.ceil(p.max_vertical / scale))
    L, R = pyr_l[-1], pyr_r[-1]
    stats = _Stats(L, p.window)
    zero = jnp.zeros(L.shape, jnp.int32)
    ox = jnp.arange(lo, hi + 1)
    oy = jnp.arange(-vy, vy + 1)
    scores = _search(stats, R, zero, zero, ox, oy)  # (ny, nx, h, w)
    flat = scores.reshape(-1, *L.shape)
    best = jnp.argmax(flat, 0)
    dx = ox[best % len(ox)].astype(jnp.float32)
    dy = oy[best // len(ox)].astype(jnp.float32)
    ry = p.radius_y if p.max_vertical > 0 else 0
    rx = jnp.arange(-p.radius, p.radius + 1)
    rys = jnp.arange(-ry, ry + 1)
    for level in range(p.levels - 1, -1, -1):
        dx, dy = _median(dx, p.median), _median(dy, p.median)
        L, R = pyr_l[level], pyr_r[level]
        s_l = 2.0**level  # this level's pixels per full-resolution pixel: 1 / s_l
        dx = jnp.clip(_up(dx, L.shape), p.min_disparity / s_l - p.radius, p.max_disparity / s_l + p.radius)
        dy = jnp.clip(_up(dy, L.shape), -p.max_vertical / s_l - ry, p.max_vertical / s_l + ry)
        bx = jnp.round(dx).astype(jnp.int32)
        by = jnp.round(dy).astype(jnp.int32)
        stats = _Stats(L, p.window)
        scores = _search(stats, R, bx, by, rx, rys)  # (2ry+1, 2r+1, H, W)
        flat = scores.reshape(-1, *L.shape)
        best = jnp.argmax(flat, 0)
        kx, ky = best % len(rx), best // len(rx)
        s0 = jnp.max(flat, 0)
        fx, fy = bx + rx[kx], by + rys[ky]
        if level == 0:  # sub-pixel: parabolas through the scores one pixel either side
            one = jnp.arange(-1, 2)
            sx = _search(stats, R, fx, fy, one, jnp.zeros(1, jnp.int32))[0]  # (3, H, W)
            dx = fx.astype(jnp.float32) + _parabola(sx[0], sx[1], sx[2])
            if p.max_vertical > 0:
                sy = _search(stats, R, fx, fy, jnp.zeros(1, jnp.int32), one)[:, 0]
                dy = fy.astype(jnp.float32) + _parabola(sy[0], sy[1], sy[2])
            else:
                dy = fy.astype(jnp.float32)
        else:
            dx, dy = fx.astype(jnp.float32), fy.astype(jnp.float32)
    texture = jnp.sqrt(jnp.maximum(stats.vl / stats.n, 0.0)) >= p.min_texture
    return dx, dy, s0, texture


@functools.partial(jax.jit, static_argnames=("params",))
def _match(left, right, params: MatchParams) -> Disparity:
    # each search its own XLA computation (fused into one, XLA:CPU ran the pair 3× slower)
    one_way = compute_once(functools.partial(_one_way, p=params))
    dx, dy, score, texture = one_way(left, right)
    H, W = left.shape
    xs = jnp.arange(W)[None, :].astype(jnp.float32)
    ys = jnp.arange(H)[:, None].astype(jnp.float32)
    inside = (xs - dx >= 0) & (xs - dx <= W - 1) & (ys - dy >= 0) & (ys - dy <= H - 1)
    valid = (score >= params.min_score) & texture & inside
    if params.lr_check:
        # the right image's search, run as a left search on the mirrored pair
        rdx, rdy, _, _ = one_way(right[:, ::-1], left[:, ::-1])
        rdx, rdy = rdx[:, ::-1], rdy[:, ::-1]  # right pixel x matches left x + rdx, y − rdy
        bx = jnp.clip(jnp.round(xs - dx).astype(jnp.int32), 0, W - 1)
        by = jnp.clip(jnp.round(ys - dy).astype(jnp.int32), 0, H - 1)
        back_x = rdx[by, bx]
        back_y = -rdy[by, bx]
        agree = (jnp.abs(back_x - dx) <= params.lr_tolerance) & (jnp.abs(back_y - dy) <= params.lr_tolerance)
        valid &= agree
    nan = jnp.float32(jnp.nan)
    return Disparity(jnp.where(valid, dx, nan), jnp.where(valid, dy, nan), score, valid)


def match(left, right, params: MatchParams | None = None) -> Disparity:
    """Match a stereo pair coarse to fine (module docstring).

    Args:
      left, right: ``(H, W)`` grey images (or ``(H, W, 3)`` RGB: converted with :func:`to_gray`),
        same size, any dtype (float32 inside); under ``jax.vmap`` pass ``(H, W)`` float arrays.
      params: :class:`MatchParams`.

    Returns:
      :class:`Disparity` of the left image.
    """
    params = MatchParams() if params is None else params
    if not isinstance(left, jax.core.Tracer):
        left, right = to_gray(left), to_gray(right)
        if left.shape != right.shape:
            raise ValueError(f"left and right images differ in size: {left.shape} vs {right.shape}")
        if not (np.all(np.isfinite(left)) and np.all(np.isfinite(right))):
            raise ValueError("images contain NaN or inf")
        min_side = params.window * 2**params.levels
        if min(left.shape) < min_side:
            raise ValueError(
                f"image {left.shape} too small for {params.levels} levels and a {params.window}-px window "
                f"(needs >= {min_side} px a side)"
            )
    return _match(jnp.asarray(left, jnp.float32), jnp.asarray(right, jnp.float32), params)

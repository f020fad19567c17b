"""Separable image filters on the trailing ``[..., H, W]`` axes.

Conventions (for the whole ``jaxcloth.geometry`` package):

* arrays are ``(..., H, W)``; axis -2 is the row (``y``, downwards), axis -1 the column (``x``,
  rightwards);
* filters are *correlations*: ``out[i] = sum_k w[k] * f[i + k]`` for offsets ``k = -r..r``;
* sizes (kernel radii, window widths) are static Python ints, so every function jits and vmaps;
  a Gaussian's scale may be traced when its radius is given (:func:`gaussian_derivatives`);
* border ``mode`` follows ``scipy.ndimage``: ``"reflect"`` (d c b a | a b c d), ``"nearest"``,
  ``"mirror"`` (d c b | a b c d) and ``"wrap"``.

The Gaussian derivative kernels are *corrected* (REFERENCE §2.3): a sampled, truncated second
derivative kernel neither sums to zero nor has the right second moment, and on raw depth (about 1 m)
that bias is larger than a wrinkle's curvature. Here every kernel is exact on polynomials up to
degree two: ``g`` sums to one, ``g1`` gives 1 on ``f(x) = x`` and ``g2`` gives 0 on constants and 1
on ``f(x) = x**2 / 2``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.xla_fusion import compute_once

_PAD_MODES = {"reflect": "symmetric", "nearest": "edge", "mirror": "reflect", "wrap": "wrap"}

__all__ = [
    "gaussian_kernels",
    "gaussian_kernels_traced",
    "kernel_radius",
    "correlate1d",
    "gaussian_derivatives",
    "gaussian_derivatives_banded",
    "box_sum",
    "fill_invalid",
    "pair_table",
]


@functools.lru_cache(maxsize=256)
def gaussian_kernels(sigma: float, truncate: float = 4.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corrected, sampled Gaussian correlation kernels of order 0, 1 and 2.

    Args:
      sigma: standard deviation in pixels, > 0.
      truncate: kernel radius in standard deviations; radius ``r = max(1, ceil(truncate*sigma))``.

    Returns:
      ``(g, g1, g2)``, each float64 of shape ``(2r + 1,)`` for offsets ``-r..r``, such that
      correlating with ``g1`` (``g2``) gives the first (second) derivative of the Gaussian-smoothed
      signal per pixel (per pixel squared). All three are exact on quadratics.
    """
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a positive number of pixels, got {sigma!r}")
    r = max(1, int(np.ceil(truncate * sigma)))
    x = np.arange(-r, r + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / sigma) ** 2)
    g /= g.sum()
    g1 = x / sigma**2 * g
    g1 /= np.sum(g1 * x)
    g2 = (x**2 / sigma**4 - 1.0 / sigma**2) * g
    g2 -= g * g2.sum()
    g2 /= np.sum(g2 * x**2 / 2.0)
    return g, g1, g2


def kernel_radius(sigma_max: float, truncate: float = 4.0) -> int:
    """The static radius (pixels) that holds a Gaussian of up to ``sigma_max`` pixels: the one
    :func:`gaussian_kernels` gives that Gaussian, ``max(1, ceil(truncate * sigma_max))``."""
    if not (np.isfinite(sigma_max) and sigma_max > 0):
        raise ValueError(f"sigma_max must be a positive number of pixels, got {sigma_max!r}")
    return max(1, int(np.ceil(truncate * sigma_max)))


def gaussian_kernels_traced(sigma, radius: int) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """:func:`gaussian_kernels` for a traced ``sigma`` (pixels) on a static ``radius``.

    The same corrected kernels (exact on quadratics), computed in the graph, so that ``sigma``
    can change, be vmapped or differentiated without recompiling. On ``radius =
    kernel_radius(sigma, truncate)`` they equal :func:`gaussian_kernels` (to float32 rounding);
    a larger radius only adds taps that the Gaussian has all but zeroed.

    Returns:
      ``(g, g1, g2)``, each ``(2 radius + 1,)`` in ``sigma``'s float dtype.
    """
    sigma = jnp.asarray(sigma)
    dt = sigma.dtype if jnp.issubdtype(sigma.dtype, jnp.floating) else jnp.float32
    s = sigma.astype(dt)
    x = jnp.arange(-radius, radius + 1, dtype=dt)
    g = jnp.exp(-0.5 * (x / s) ** 2)
    g = g / jnp.sum(g)
    g1 = x / s**2 * g
    g1 = g1 / jnp.sum(g1 * x)
    g2 = (x**2 / s**4 - 1.0 / s**2) * g
    g2 = g2 - g * jnp.sum(g2)
    g2 = g2 / jnp.sum(g2 * x**2 / 2.0)
    return g, g1, g2


def _check_mode(mode: str) -> str:
    try:
        return _PAD_MODES[mode]
    except KeyError:
        raise ValueError(f"mode must be one of {sorted(_PAD_MODES)}, got {mode!r}") from None


def _axis_slice(x: jnp.ndarray, axis: int, start: int, n: int) -> jnp.ndarray:
    sl = [slice(None)] * x.ndim
    sl[axis] = slice(start, start + n)
    return x[tuple(sl)]


def _valid_correlate(xp: jnp.ndarray, weights: np.ndarray, axis: int) -> jnp.ndarray:
    """'Valid' correlation: the output is ``2r`` shorter than ``xp`` along ``axis``.

    Symmetric and antisymmetric kernels (all Gaussian derivative kernels) pair their taps,
    ``w_k (x_{+k} ± x_{-k})``, which halves the multiplies.
    """
    r = weights.size // 2
    n = xp.shape[axis] - 2 * r
    dt = xp.dtype

    def tap(k):
        return _axis_slice(xp, axis, r + k, n)

    sym = np.allclose(weights, weights[::-1])
    anti = np.allclose(weights, -weights[::-1])
    terms = []
    if sym or anti:
        if weights[r] != 0.0:
            terms.append(tap(0) * np.asarray(weights[r], dt))
        for k in range(1, r + 1):
            w = weights[r + k]
            if w != 0.0:
                pair = tap(k) + tap(-k) if sym else tap(k) - tap(-k)
                terms.append(pair * np.asarray(w, dt))
    else:
        terms = [tap(k) * np.asarray(w, dt) for k, w in zip(range(-r, r + 1), weights) if w != 0.0]
    if not terms:
        shape = list(xp.shape)
        shape[axis] = n
        return jnp.zeros(shape, dt)
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def _traced_correlate(xp: jnp.ndarray, weights: jnp.ndarray, axis: int, parity: int) -> jnp.ndarray:
    """:func:`_valid_correlate` with traced weights of known parity (0: even, 1: odd)."""
    r = weights.shape[0] // 2
    n = xp.shape[axis] - 2 * r

    def tap(k):
        return _axis_slice(xp, axis, r + k, n)

    out = tap(0) * weights[r] if parity == 0 else None
    for k in range(1, r + 1):
        pair = tap(k) + tap(-k) if parity == 0 else tap(k) - tap(-k)
        term = pair * weights[r + k]
        out = term if out is None else out + term
    return out


def _check_weights(weights) -> np.ndarray:
    weights = np.asarray(weights, np.float64)
    if weights.ndim != 1 or weights.size % 2 != 1:
        raise ValueError(f"weights must be 1-D of odd length, got shape {weights.shape}")
    return weights


def correlate1d(x: jnp.ndarray, weights: np.ndarray, axis: int, mode: str = "reflect") -> jnp.ndarray:
    """Correlate ``x`` with the odd-length ``weights`` along ``axis`` (-1 or -2).

    A sum of shifted slices of the padded array (on a CPU, faster than
    ``lax.conv_general_dilated`` on single-channel images).

    Args:
      x: ``(..., H, W)`` array.
      weights: static ``(2r + 1,)`` NumPy weights for offsets ``-r..r``.
      axis: -1 (along columns, ``x``) or -2 (along rows, ``y``).
      mode: border mode, see the module docstring.

    Returns:
      Array of the shape and dtype of ``x``.
    """
    pad_mode = _check_mode(mode)
    weights = _check_weights(weights)
    if axis not in (-1, -2):
        raise ValueError(f"axis must be -1 or -2, got {axis}")
    r = weights.size // 2
    pad = [(0, 0)] * x.ndim
    pad[axis] = (r, r)
    return _valid_correlate(jnp.pad(x, pad, mode=pad_mode), weights, axis)


def gaussian_derivatives(
    z: jnp.ndarray,
    sigma: float | tuple[float, float],
    *,
    truncate: float = 4.0,
    mode: str = "reflect",
    orders: tuple[tuple[int, int], ...] = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)),
    radius: int | tuple[int, int] | None = None,
) -> tuple[jnp.ndarray, ...]:
    """Gaussian-smoothed derivatives per pixel, from corrected separable kernels.

    The input is padded once in both axes and every pass is a 'valid' sum of shifted slices; the
    result equals filtering axis by axis. The outputs are materialised once
    (:func:`jaxcloth.xla_fusion.compute_once`), so consumers never recompute the stencils.

    Args:
      z: ``(..., H, W)`` float array (subtract any large offset first: the kernels are exact on
        quadratics, but float32 rounding is not).
      sigma: standard deviation in pixels, a float or ``(sigma_y, sigma_x)``; with ``radius``
        given it may be traced (a JAX scalar or pair): no recompile when it changes.
      truncate: kernel radius in standard deviations (without ``radius``).
      mode: border mode.
      orders: static ``(order_x, order_y)`` pairs to return, each order 0–2. The default gives
        ``(f, f_x, f_y, f_xx, f_xy, f_yy)``.
      radius: static kernel radius in pixels, an int or ``(radius_y, radius_x)``; None: from
        ``sigma`` and ``truncate`` (then ``sigma`` must be a concrete number). Use
        :func:`kernel_radius` of the largest ``sigma`` to be passed.

    Returns:
      One ``(..., H, W)`` array per entry of ``orders``, derivatives per pixel (divide by the
      spacing in metres for metric derivatives).
    """
    pad_mode = _check_mode(mode)
    orders = tuple(tuple(o) for o in orders)
    if np.ndim(sigma) == 0:
        sy = sx = sigma
    else:
        sy, sx = sigma[0], sigma[1]
    if radius is None:
        if any(isinstance(s, jax.core.Tracer) for s in (sy, sx)):
            raise ValueError("a traced sigma needs a static kernel radius (radius=kernel_radius(...))")
        ky = gaussian_kernels(float(sy), truncate)
        kx = gaussian_kernels(float(sx), truncate)
        ry, rx = ky[0].size // 2, kx[0].size // 2

        def row_passes(z):
            zp = jnp.pad(z, [(0, 0)] * (z.ndim - 2) + [(ry, ry), (rx, rx)], mode=pad_mode)
            return {oy: _valid_correlate(zp, ky[oy], -2) for oy in sorted({o[1] for o in orders})}

        def passes(z):
            # materialised: else XLA fuses a small kernel's row pass into every column tap and
            # computes it 2 rx + 1 times (the traced kernels' passes are not fused so)
            rows = compute_once(row_passes)(z)
            return tuple(_valid_correlate(rows[oy], kx[ox], -1) for ox, oy in orders)

        return compute_once(passes)(z)

    ry, rx = (int(radius), int(radius)) if np.ndim(radius) == 0 else (int(radius[0]), int(radius[1]))
    if ry < 1 or rx < 1:
        raise ValueError(f"radius must be >= 1 pixel, got {radius!r}")

    def traced_passes(z, sy, sx):
        ky = gaussian_kernels_traced(sy.astype(z.dtype), ry)
        kx = gaussian_kernels_traced(sx.astype(z.dtype), rx)
        zp = jnp.pad(z, [(0, 0)] * (z.ndim - 2) + [(ry, ry), (rx, rx)], mode=pad_mode)
        rows = {oy: _traced_correlate(zp, ky[oy], -2, oy % 2) for oy in sorted({o[1] for o in orders})}
        return tuple(_traced_correlate(rows[oy], kx[ox], -1, ox % 2) for ox, oy in orders)

    return compute_once(traced_passes)(z, jnp.asarray(sy), jnp.asarray(sx))


def gaussian_derivatives_banded(z: jnp.ndarray, sigma, radius, *, mode: str = "reflect") -> tuple:
    """:func:`gaussian_derivatives` with a traced ``sigma`` (pixels, a scalar or ``(sigma_y,
    sigma_x)``), the same kernels (:func:`gaussian_kernels_traced` on the static ``radius``),
    applied as banded matrices: ``Ky @ pad(z) @ Kxᵀ``. Two matrix products per output instead of
    a shifted slice per tap, so its graph under ``jax.grad`` in ``sigma`` stays small whatever
    the radius (the README gives the compile and run times). ``z`` is ``(H, W)``.

    Returns:
      ``(f, fx, fy, fxx, fxy, fyy)``, each ``(H, W)``: per pixel (squared) derivatives, the
      default ``orders`` of :func:`gaussian_derivatives`.
    """
    pad_mode = _check_mode(mode)
    if np.ndim(sigma) == 0:
        sy = sx = sigma
    else:
        sy, sx = sigma[0], sigma[1]
    ry, rx = (int(radius), int(radius)) if np.ndim(radius) == 0 else (int(radius[0]), int(radius[1]))
    h, w = z.shape
    zp = jnp.pad(z, [(ry, ry), (rx, rx)], mode=pad_mode)

    def band(k, n, r):  # (n, n + 2r): row i holds k at columns i … i + 2r (a 'valid' correlation)
        d = jnp.arange(n + 2 * r)[None, :] - jnp.arange(n)[:, None]
        return jnp.where((d >= 0) & (d <= 2 * r), k[jnp.clip(d, 0, 2 * r)], 0.0)

    ky = [band(k, h, ry) for k in gaussian_kernels_traced(jnp.asarray(sy, z.dtype), ry)]
    kx = [band(k, w, rx) for k in gaussian_kernels_traced(jnp.asarray(sx, z.dtype), rx)]
    hi = jax.lax.Precision.HIGHEST
    rows = [jnp.matmul(ky[o], zp, precision=hi) for o in range(3)]
    orders = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))
    return tuple(jnp.matmul(rows[oy], kx[ox].T, precision=hi) for ox, oy in orders)


def box_sum(x: jnp.ndarray, size: int | tuple[int, int]) -> jnp.ndarray:
    """Sum over a ``size`` window centred on each pixel; outside the image counts as zero.

    Sums of shifted copies by doubling (windows of 2, 4, 8, … pixels, combined by the binary
    digits of ``size``): ``O(log size)`` adds per axis, no cumulative-sum round-off in float32,
    and integer sums wrap like C integers, so packed counters add exactly. For an even size the
    window extends one pixel further up/left, like ``scipy.ndimage`` and ``skimage`` footprints.

    Args:
      x: ``(..., H, W)`` array (bool is summed in int32).
      size: window size in pixels, an int or ``(size_y, size_x)``.

    Returns:
      ``(..., H, W)`` window sums.
    """
    sy, sx = (size, size) if np.isscalar(size) else size
    if int(sy) < 1 or int(sx) < 1:
        raise ValueError(f"window size must be >= 1, got {size!r}")
    if x.dtype == jnp.bool_:
        x = x.astype(jnp.int32)
    for axis, s in ((-2, int(sy)), (-1, int(sx))):
        lo = s // 2  # pixels before the centre
        n = x.shape[axis]
        pad = [(0, 0)] * x.ndim
        pad[axis] = (lo, s)
        win = jnp.pad(x, pad)
        m = win.shape[axis]
        width, acc, pos, bits = 1, None, 0, s
        while bits:
            if bits & 1:
                part = _axis_slice(win, axis, pos, n)
                acc = part if acc is None else acc + part
                pos += width
            bits >>= 1
            if bits:
                length = m - 2 * width + 1
                win = _axis_slice(win, axis, 0, length) + _axis_slice(win, axis, width, length)
                width *= 2
        x = acc
    return x


def _pull(x: jnp.ndarray) -> jnp.ndarray:
    """Sum over 2 × 2 blocks (edge-padding odd sizes)."""
    h, w = x.shape[-2:]
    pad = [(0, 0)] * (x.ndim - 2) + [(0, h % 2), (0, w % 2)]
    x = jnp.pad(x, pad, mode="edge")
    h2, w2 = x.shape[-2] // 2, x.shape[-1] // 2
    return x.reshape(x.shape[:-2] + (h2, 2, w2, 2)).sum(axis=(-3, -1))


def _upsample2(x: jnp.ndarray, axis: int) -> jnp.ndarray:
    """Linear ×2 upsampling along ``axis`` with cell centres aligned (edge-clamped)."""
    n = x.shape[axis]
    idx = jnp.arange(n)
    prev = jnp.take(x, jnp.clip(idx - 1, 0, n - 1), axis=axis)
    nxt = jnp.take(x, jnp.clip(idx + 1, 0, n - 1), axis=axis)
    even = 0.75 * x + 0.25 * prev
    odd = 0.75 * x + 0.25 * nxt
    out = jnp.stack([even, odd], axis=axis % x.ndim + 1)
    shape = list(x.shape)
    shape[axis] = 2 * n
    return out.reshape(shape)


def _push(x: jnp.ndarray, shape: tuple[int, int]) -> jnp.ndarray:
    """Bilinear ×2 upsampling of a pulled level back to ``shape`` (cell centres aligned)."""
    big = _upsample2(_upsample2(x, -2), -1)
    return big[..., : shape[0], : shape[1]]


def fill_invalid(z: jnp.ndarray, valid: jnp.ndarray) -> jnp.ndarray:
    """Fill invalid pixels by push–pull interpolation from the valid ones.

    A pyramid of valid-weighted 2 × 2 means is built up to one cell ("pull"), then each level's
    holes take the bilinearly upsampled coarser level ("push"); valid pixels keep their values
    and large holes get a smooth fill. Cost is linear in the pixel count. Non-finite values under
    invalid pixels are never read, so no NaN propagates.

    Args:
      z: ``(..., H, W)`` float array.
      valid: ``(..., H, W)`` bool mask.

    Returns:
      ``(..., H, W)`` filled array; all zeros where no pixel is valid.
    """
    c = valid.astype(z.dtype)
    m = jnp.where(valid, z, 0.0)
    means, confs = [m], [c]
    while max(m.shape[-2:]) > 1:
        s = _pull(m * c)
        n = _pull(c)
        m = jnp.where(n > 0, s / jnp.where(n > 0, n, 1.0), 0.0)
        c = jnp.minimum(n, 1.0)
        means.append(m)
        confs.append(c)
    f = means[-1]
    for m, c in zip(reversed(means[:-1]), reversed(confs[:-1])):
        f = c * m + (1.0 - c) * _push(f, m.shape[-2:])
    return jnp.where(valid, z, f)


def pair_table(img: jnp.ndarray) -> jnp.ndarray:
    """The flat complex64 table of an ``(H, W)`` float32 ``img`` for bilinear sampling: entry
    ``i`` packs ``img.flat[i]`` (real part) and its right neighbour ``img.flat[i + 1]``
    (imaginary part; the last entry wraps to the first pixel), so that one gather fetches two
    of a sample's four corners. Build it once when one image is sampled many times (a loop)."""
    flat = img.reshape(-1)
    return jax.lax.complex(flat, jnp.roll(flat, -1))

"""Image pyramids for the coarse-to-fine matcher: the 5-tap binomial halving, the ×2
upsampling of a disparity field, and the median filter between levels.

All three are slices and elementwise operations (no gathers, no sorts: both are slow on
XLA:CPU; the 5 × 5 median is a min/max sorting network); shapes are static, so they trace once
per image size.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxcloth.xla_fusion import compute_once

__all__ = ["BINOMIAL", "pyramid_down", "upsample_field", "median_filter"]

#: the pyramid's blur, a 5-tap binomial
BINOMIAL = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0


def pyramid_down(img):
    """Blur with the 5-tap binomial (edge-replicated) and keep the even pixels: the blur is
    computed at those pixels only (strided slices; equal to blurring, then decimating)."""
    H, W = img.shape[-2:]
    xp = jnp.pad(img, [(0, 0)] * (img.ndim - 2) + [(2, 2), (2, 2)], mode="edge")

    def blur(a, axis, n):  # outputs at the even pixels 0, 2, ..., 2(n − 1) of ``axis``
        def tap(k):
            return lax.slice_in_dim(a, 2 + k, 2 + k + 2 * n - 1, stride=2, axis=axis)

        w0, w1, w2 = (np.float32(w) for w in BINOMIAL[2:])
        return tap(0) * w0 + (tap(1) + tap(-1)) * w1 + (tap(2) + tap(-2)) * w2

    return blur(blur(xp, -2, (H + 1) // 2), -1, (W + 1) // 2)


def upsample_field(field, shape):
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


@functools.cache
def merge_sort_network(n: int) -> tuple[tuple[int, int], ...]:
    """Batcher's odd-even merge sort for ``n`` inputs (a power of two): the compare-exchange
    pairs ``(i, j)``, ``i < j``, in order; after them position ``i`` holds the ``i``-th smallest."""
    if n & (n - 1):
        raise ValueError(f"n must be a power of two, got {n}")
    pairs = []
    p = 1
    while p < n:
        k = p
        while k >= 1:
            for j in range(k % p, n - k, 2 * k):
                for i in range(min(k, n - j - k)):
                    if (i + j) // (2 * p) == (i + j + k) // (2 * p):
                        pairs.append((i + j, i + j + k))
            k //= 2
        p *= 2
    return tuple(pairs)


def _network_median(taps):
    """Median of an odd number of equal-shape arrays by a min/max sorting network on the taps
    padded to a power of two with +inf, folded here: a comparison with a padding wire is a
    rename, not a min/max (XLA drops the comparisons the middle output does not need)."""
    n = 1 << (len(taps) - 1).bit_length()
    v = list(taps) + [None] * (n - len(taps))  # None: +inf
    for i, j in merge_sort_network(n):
        if v[j] is None:
            continue
        if v[i] is None:
            v[i], v[j] = v[j], None
            continue
        v[i], v[j] = jnp.minimum(v[i], v[j]), jnp.maximum(v[i], v[j])
    return v[len(taps) // 2]


def median_filter(x, size):
    """``size`` × ``size`` median filter (edge-replicated; NaN-free input). 3 × 3: each
    column's three values sorted once, then the median of the window is the median of (the
    largest of its three column minima, the median of its column medians, the smallest of its
    column maxima), an exact identity for 3 × 3 windows. 5 × 5: a min/max sorting network of the
    25 taps. No sort (slow on XLA:CPU) either way."""
    if size == 1:
        return x
    r = size // 2
    xp = jnp.pad(x, r, mode="edge")
    H, W = x.shape
    if size != 3:  # materialised once (XLA:CPU would repeat the network in every consumer)

        def network(a):
            return _network_median([a[i : i + H, j : j + W] for i in range(size) for j in range(size)])

        return compute_once(network)(xp)
    a, b, c = xp[:-2], xp[1:-1], xp[2:]  # (H, W + 2): the rows above, at and below
    lo, hi = jnp.minimum(a, b), jnp.maximum(a, b)
    lo, mid, hi = jnp.minimum(lo, c), jnp.minimum(hi, jnp.maximum(lo, c)), jnp.maximum(hi, c)
    cols = [slice(j, j + W) for j in range(3)]
    big_lo = jnp.maximum(jnp.maximum(lo[:, cols[0]], lo[:, cols[1]]), lo[:, cols[2]])
    small_hi = jnp.minimum(jnp.minimum(hi[:, cols[0]], hi[:, cols[1]]), hi[:, cols[2]])
    return _median3(big_lo, _median3(mid[:, cols[0]], mid[:, cols[1]], mid[:, cols[2]]), small_hi)


def _median3(a, b, c):
    return jnp.maximum(jnp.minimum(a, b), jnp.minimum(jnp.maximum(a, b), c))

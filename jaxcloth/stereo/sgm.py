"""Semi-global aggregation (Hirschmüller's SGM) of the matcher's cost volumes, four paths
(left, right, up, down), on full candidate ranges or on the residual candidates around a
propagated disparity (``shifted``: each path compares absolute disparities), in float32 or in
exact int16 arithmetic (:func:`int16_scale`).

Volumes are ``(K, H, W)``: ``K`` candidates per pixel; the penalties ``P1`` (a 1-px step between
neighbours) and ``P2`` (a larger one) are in cost units.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np
from jax import lax

if TYPE_CHECKING:
    from jaxcloth.stereo.match_params import MatchParams

__all__ = ["sgm_paths", "sgm", "int16_scale"]


def sgm_paths(C, base, P1, P2, shifted, axis):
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


def sgm(C, base, P1, P2, shifted, scale=None):
    """Four-path SGM of ``C (K, H, W)``: the summed path costs ``(K, H, W)`` float32.

    With an integer ``scale`` (:func:`int16_scale`), the costs and penalties times ``scale``
    are integers, and the paths run in exact int16 arithmetic (twice the lanes of float32 in
    a vector register); the sums are
    returned divided by ``scale``."""
    if scale is not None:
        C = jnp.round(C * np.float32(scale)).astype(jnp.int16)
        P1, P2 = round(P1 * scale), round(P2 * scale)
    S = sgm_paths(C, base, P1, P2, shifted, 2) + sgm_paths(C, base, P1, P2, shifted, 1)
    return S if scale is None else S.astype(jnp.float32) / np.float32(scale)


def int16_scale(p: MatchParams) -> int | None:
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

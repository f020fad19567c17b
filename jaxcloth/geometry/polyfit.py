"""5th-order polynomial fits of a wrinkle's ridge points in their PCA frame (paper §IV-E).

``v = Σ c_k u^k``: ``u`` along the principal axis of the weighted points, normalised to [−1, 1],
``v`` across it (metres); weighted least squares on the Vandermonde matrix, one small solve per
wrinkle, vmapped.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxcloth.geometry import linalg

__all__ = ["poly_eval", "poly_slope", "poly_fit"]


def poly_eval(coeffs, u):
    """``Σ c_k u^k`` for coefficients ``(..., 6)`` (lowest first) and ``u`` broadcastable."""
    out = jnp.zeros_like(u)
    for k in range(coeffs.shape[-1] - 1, -1, -1):
        out = out * u + coeffs[..., k]
    return out


def poly_slope(coeffs, u):
    """``d/du Σ c_k u^k``."""
    out = jnp.zeros_like(u)
    for k in range(coeffs.shape[-1] - 1, 0, -1):
        out = out * u + k * coeffs[..., k]
    return out


def poly_fit(xy: jnp.ndarray, w: jnp.ndarray, degree: int = 5):
    """PCA frames and weighted polynomial fits of points ``xy`` (N, 2), metres, for every row of
    weights ``w`` (K, N) at once.

    Each row's points get a PCA frame (centroid, principal axis with ``x >= 0``); ``u`` along the
    axis is normalised to [−1, 1], ``v`` across it, and ``v(u) = Σ c_k u^k`` is fitted by
    weighted least squares (normal equations from power moments, a tiny ridge for rows with
    fewer points than coefficients). All arrays are ``(K, N)`` planes (no trailing small axes).

    Returns ``(centroid (K, 2), axis (K, 2), u_scale (K,), coeffs (K, degree+1), u (K, N),
    v (K, N), resid (K, N))``.
    """
    x, y = xy[:, 0][None, :], xy[:, 1][None, :]
    sw = jnp.maximum(jnp.sum(w, 1), 1e-12)
    cx = jnp.sum(w * x, 1) / sw
    cy = jnp.sum(w * y, 1) / sw
    dx_, dy_ = x - cx[:, None], y - cy[:, None]
    a = jnp.sum(w * dx_ * dx_, 1) / sw
    b = jnp.sum(w * dx_ * dy_, 1) / sw
    cc = jnp.sum(w * dy_ * dy_, 1) / sw
    # principal axis of a symmetric 2x2 matrix, closed form (no eigh)
    theta = 0.5 * jnp.arctan2(2 * b, a - cc + 1e-18)
    ax, ay = jnp.cos(theta), jnp.sin(theta)
    flip = ax < 0
    ax, ay = jnp.where(flip, -ax, ax), jnp.where(flip, -ay, ay)
    u = dx_ * ax[:, None] + dy_ * ay[:, None]
    v = -dx_ * ay[:, None] + dy_ * ax[:, None]
    u_max = jnp.max(jnp.where(w > 0, jnp.abs(u), 0.0), 1)
    u_scale = jnp.where(u_max > 1e-9, u_max, 1.0)
    un = jnp.where(w > 0, u / u_scale[:, None], 0.0)  # points of other rows must not overflow u⁵
    m = degree + 1
    powers = [jnp.ones_like(un)]
    for _ in range(2 * degree):
        powers.append(powers[-1] * un)
    mom = jnp.stack([jnp.sum(w * pk, 1) for pk in powers], -1)  # (K, 2·degree+1)
    rhs = jnp.stack([jnp.sum(w * v * powers[kk], 1) for kk in range(m)], -1)  # (K, m)
    idx = np.arange(m)[:, None] + np.arange(m)[None, :]
    lhs = mom[:, idx] + (1e-9 * sw)[:, None, None] * jnp.eye(m)
    coeffs = linalg.solve_small(lhs, rhs)
    fit = sum(coeffs[:, kk : kk + 1] * powers[kk] for kk in range(m))
    centroid = jnp.stack([cx, cy], -1)
    axis = jnp.stack([ax, ay], -1)
    return centroid, axis, u_scale, coeffs, un, v, v - fit


# --------------------------------------------------------------------------- Hough splitting

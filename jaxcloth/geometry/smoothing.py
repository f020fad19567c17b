"""Tensor-product cubic B-spline surface approximation of a height map (paper §IV-A).

The fitted surface is ``s(y, x) = sum_ij C[i, j] B_i(y) B_j(x)`` with cubic B-splines on clamped
uniform knots, interior knots every ``knot_spacing`` pixels. On a full grid the least-squares fit
separates (REFERENCE §2.5):

    C = (B_yᵀ B_y + λ DᵀD)⁻¹ B_yᵀ Z B_x (B_xᵀ B_x + λ DᵀD)⁻¹,

with ``D`` the second-difference matrix of the P-spline penalty (λ = 0: plain least squares, equal
to ``scipy.interpolate.LSQBivariateSpline`` with the same knots). First and second derivatives are
the exact derivatives of the spline. With a validity mask the weighted problem is solved by
preconditioned conjugate gradients, started from the fit of the filled surface.

Pixel ``(i, j)`` sits at spline coordinate ``(y, x) = (i, j)``; derivatives are returned per metre
once divided by the pixel spacing (``bspline_surface`` takes the spacing and does it).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.geometry import linalg

__all__ = ["bspline_knots", "bspline_surface"]


def bspline_knots(n: int, knot_spacing: float) -> np.ndarray:
    """Clamped knot vector of a cubic spline on pixels ``0..n-1``.

    Interior knots sit every ``knot_spacing`` pixels symmetrically about the centre ``(n-1)/2``
    (so the fit commutes with flips and 90° rotations); knots closer than half a spacing to an end
    are dropped, so every knot interval holds at least half a spacing of samples.

    Returns:
      float64 knot vector ``(n_interior + 8,)``.
    """
    if n < 4:
        raise ValueError(f"a cubic spline needs at least 4 samples along each axis, got {n}")
    if not knot_spacing >= 2.0:
        raise ValueError(
            f"knot_spacing must be >= 2 pixels (closer knots leave the least-squares fit "
            f"underdetermined), got {knot_spacing!r}"
        )
    end = float(n - 1)
    half = int(np.floor((end / 2) / knot_spacing)) + 1
    interior = end / 2 + knot_spacing * np.arange(-half, half + 1, dtype=np.float64)
    interior = interior[(interior >= 0.5 * knot_spacing) & (interior <= end - 0.5 * knot_spacing)]
    return np.concatenate([np.zeros(4), interior, np.full(4, end)])


@functools.lru_cache(maxsize=64)
def _operators(n: int, knot_spacing: float, penalty: float):
    """Basis matrices ``B0, B1, B2`` (n, m), fit operator ``A`` (m, n), Gram and penalty (m, m),
    and ``(Gram + penalty)⁻¹`` (m, m), in float64 without BLAS (:mod:`jaxcloth.geometry.linalg`:
    the same operators on every machine)."""
    from scipy.interpolate import BSpline  # on use: slow to import, and most callers never need it

    t = bspline_knots(n, knot_spacing)
    m = t.size - 4
    spl = BSpline(t, np.eye(m), 3, extrapolate=True)
    x = np.arange(n, dtype=np.float64)
    b0 = spl(x)
    b1 = spl.derivative(1)(x)
    b2 = spl.derivative(2)(x)
    d = np.diff(np.eye(m), n=2, axis=0)
    # Scale the penalty with the samples per basis function, so λ means the same at any spacing.
    pen = penalty * knot_spacing * linalg.matmul(d.T, d)
    gram = linalg.matmul(b0.T, b0)
    a = linalg.solve(gram + pen, b0.T)
    lam_inv = linalg.inv(gram + pen)
    return b0, b1, b2, a, gram, pen, lam_inv


def _fit_coefficients(z, ops_y, ops_x):
    """Unweighted separable fit: ``C = A_y Z A_xᵀ`` for ``z`` of shape (..., H, W)."""
    ay = jnp.asarray(ops_y[3], z.dtype)
    ax = jnp.asarray(ops_x[3], z.dtype)
    return jnp.einsum("ih,...hw,jw->...ij", ay, z, ax)


def _weighted_coefficients(z, w, c0, ops_y, ops_x, iterations):
    """Weighted fit by preconditioned CG; the unweighted fit's system is the preconditioner."""
    dt = z.dtype
    by, bx = jnp.asarray(ops_y[0], dt), jnp.asarray(ops_x[0], dt)
    gy, gx = jnp.asarray(ops_y[4], dt), jnp.asarray(ops_x[4], dt)
    gyl, gxl = gy + jnp.asarray(ops_y[5], dt), gx + jnp.asarray(ops_x[5], dt)
    gyl_inv, gxl_inv = jnp.asarray(ops_y[6], dt), jnp.asarray(ops_x[6], dt)

    def normal(c):
        fit = by @ c @ bx.T
        data = by.T @ (w * fit) @ bx
        # penalty of the separable form: (Gyλ ⊗ Gxλ − Gy ⊗ Gx) vec(C)
        return data + gyl @ c @ gxl.T - gy @ c @ gx.T

    rhs = by.T @ (w * z) @ bx

    def precond(r):
        return gyl_inv @ r @ gxl_inv.T

    return _pcg(normal, rhs, c0, precond, iterations)


def _pcg(apply_a, b, x0, precond, iterations):
    """Fixed-iteration preconditioned conjugate gradients (vmap-safe, differentiable)."""

    def body(_, state):
        x, r, z, p, rz = state
        ap = apply_a(p)
        pap = jnp.sum(p * ap)
        alpha = jnp.where(pap > 0, rz / jnp.where(pap > 0, pap, 1.0), 0.0)
        x = x + alpha * p
        r = r - alpha * ap
        z = precond(r)
        rz_new = jnp.sum(r * z)
        beta = jnp.where(rz > 0, rz_new / jnp.where(rz > 0, rz, 1.0), 0.0)
        return x, r, z, z + beta * p, rz_new

    r0 = b - apply_a(x0)
    z0 = precond(r0)
    state = (x0, r0, z0, z0, jnp.sum(r0 * z0))
    return jax.lax.fori_loop(0, iterations, body, state)[0]


def bspline_surface(
    height: jnp.ndarray,
    spacing: float | tuple[float, float] = 1.0,
    *,
    knot_spacing: float = 8.0,
    penalty: float = 0.0,
    valid: jnp.ndarray | None = None,
    cg_iterations: int = 40,
) -> tuple[jnp.ndarray, ...]:
    """Fit a cubic B-spline surface and return it with its exact derivatives.

    Args:
      height: ``(H, W)`` float heights in metres (NaN/inf allowed where ``valid`` is False).
      spacing: pixel spacing in metres, a float or ``(dy, dx)``.
      knot_spacing: interior knot spacing in pixels (static), >= 2; the paper's earlier work and
        REFERENCE §2.5 use 8–16 px on smooth data.
      penalty: P-spline penalty λ ≥ 0 on second differences of the coefficients (dimensionless,
        scaled by the knot spacing); 0 is the plain least-squares fit.
      valid: optional ``(H, W)`` bool mask; masked pixels get zero weight (filled beforehand so
        the CG starts close to the answer).
      cg_iterations: static CG iteration count for the weighted fit.

    Returns:
      ``(s, s_x, s_y, s_xx, s_xy, s_yy)``, each ``(H, W)``: the fitted height (m) and its first
      (dimensionless) and second (1/m) derivatives.
    """
    height = jnp.asarray(height)
    if height.ndim != 2:
        raise ValueError(f"height must be (H, W), got shape {height.shape}; vmap for batches")
    if not jnp.issubdtype(height.dtype, jnp.floating):
        raise TypeError(f"height must be a float array in metres, got dtype {height.dtype}")
    if penalty < 0:
        raise ValueError(f"penalty must be >= 0, got {penalty}")
    dy, dx = (spacing, spacing) if np.isscalar(spacing) else spacing
    h, w = height.shape
    ops_y = _operators(h, float(knot_spacing), float(penalty))
    ops_x = _operators(w, float(knot_spacing), float(penalty))
    if valid is None:
        z = height
        c = _fit_coefficients(z, ops_y, ops_x)
    else:
        from jaxcloth.geometry.filters import fill_invalid

        z = fill_invalid(height, valid)
        c0 = _fit_coefficients(z, ops_y, ops_x)
        c = jax.lax.cond(
            jnp.all(valid),
            lambda: c0,
            lambda: _weighted_coefficients(z, valid.astype(z.dtype), c0, ops_y, ops_x, cg_iterations),
        )
    dt = height.dtype
    by0, by1, by2 = (jnp.asarray(b, dt) for b in ops_y[:3])
    bx0, bx1, bx2 = (jnp.asarray(b, dt) for b in ops_x[:3])
    r0 = by0 @ c
    r1 = by1 @ c
    r2 = by2 @ c
    s = r0 @ bx0.T
    sx = r0 @ bx1.T / dx
    sxx = r0 @ bx2.T / dx**2
    sy = r1 @ bx0.T / dy
    sxy = r1 @ bx1.T / (dx * dy)
    syy = r2 @ bx0.T / dy**2
    return s, sx, sy, sxx, sxy, syy

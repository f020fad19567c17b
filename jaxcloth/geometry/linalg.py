"""Small dense linear algebra in plain array operations: the same bits on every machine.

NumPy's ``@``, ``np.linalg`` and JAX's ``jnp.linalg`` on a CPU call BLAS and LAPACK (NumPy's and
SciPy's OpenBLAS, which jaxlib's LAPACK kernels use too). OpenBLAS picks its kernel per processor
(``Haswell``, ``SkylakeX``, ``Zen``, ...), and the kernels sum in different orders, so a product
or a solve differs in its last bits between machines; in a chaotic cloth episode that becomes
another outcome. The functions here use elementwise operations and sums in a fixed order only:

* host (NumPy, float64): :func:`matmul`, :func:`solve` (Gaussian elimination with partial
  pivoting), :func:`inv`, :func:`rigid_inverse`;
* traced (JAX, any float dtype, batched over leading axes, differentiable): :func:`inv3`,
  :func:`solve_small` (static ``n``, partial pivoting), :func:`min_eigenvector3` (cyclic Jacobi).

Elementwise IEEE operations round the same everywhere; a sum over a leading axis adds in index
order. They are meant for the small systems of this package (3 × 3 camera matrices, 6 × 6
polynomial normal equations, the B-spline's ~100 × 100 Gram matrix), not as a BLAS replacement.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["inv", "inv3", "matmul", "min_eigenvector3", "rigid_inverse", "solve", "solve_small"]


# --------------------------------------------------------------------------- host, NumPy float64
def matmul(a, b) -> np.ndarray:
    """``a @ b`` without BLAS: ``a (..., n, k)``, ``b (..., k, m)`` (or a vector ``b (k,)``) →
    ``(..., n, m)``, the products summed over ``k`` in index order."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if b.ndim == 1:
        return matmul(a, b[:, None])[..., 0]
    if a.ndim == 1:
        return matmul(a[None, :], b)[..., 0, :]
    if a.shape[-1] != b.shape[-2]:
        raise ValueError(f"matmul: shapes {a.shape} and {b.shape} do not contract")
    out = a[..., :, 0, None] * b[..., 0, None, :]
    for k in range(1, a.shape[-1]):
        out = out + a[..., :, k, None] * b[..., k, None, :]
    return out


def solve(a, b) -> np.ndarray:
    """``x`` with ``a x = b``: ``a (n, n)``, ``b (n,)`` or ``(n, m)``, by Gaussian elimination
    with partial pivoting (rows swapped to the largest pivot). Raises ``np.linalg.LinAlgError``
    when ``a`` is singular."""
    a = np.array(a, np.float64)
    b = np.array(b, np.float64)
    vec = b.ndim == 1
    if vec:
        b = b[:, None]
    n = a.shape[0]
    if a.shape != (n, n) or b.shape[0] != n:
        raise ValueError(f"solve: a must be (n, n) and b (n, ...), got {a.shape} and {b.shape}")
    for k in range(n):
        p = k + int(np.argmax(np.abs(a[k:, k])))
        if a[p, k] == 0.0:
            raise np.linalg.LinAlgError("solve: singular matrix")
        if p != k:
            a[[k, p]] = a[[p, k]]
            b[[k, p]] = b[[p, k]]
        f = a[k + 1 :, k] / a[k, k]
        a[k + 1 :, k:] -= f[:, None] * a[k, k:][None, :]
        b[k + 1 :] -= f[:, None] * b[k][None, :]
    x = np.zeros_like(b)
    for k in range(n - 1, -1, -1):
        acc = b[k].copy()
        for j in range(k + 1, n):
            acc -= a[k, j] * x[j]
        x[k] = acc / a[k, k]
    return x[:, 0] if vec else x


def inv(a) -> np.ndarray:
    """``a⁻¹`` of ``a (n, n)`` (:func:`solve` against the identity)."""
    a = np.asarray(a, np.float64)
    return solve(a, np.eye(a.shape[0]))


def rigid_inverse(T) -> np.ndarray:
    """The inverse of rigid transforms ``T (..., 4, 4)`` (rotation and translation):
    ``[Rᵀ, −Rᵀ t]``."""
    T = np.asarray(T, np.float64)
    out = np.zeros_like(T)
    rt = np.swapaxes(T[..., :3, :3], -1, -2)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -matmul(rt, T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


# --------------------------------------------------------------------------- traced, JAX
def inv3(m: jnp.ndarray) -> jnp.ndarray:
    """The inverse of ``m (..., 3, 3)`` by its adjugate (no LAPACK); ``m`` must be invertible."""
    m = jnp.asarray(m)
    a, b, c = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    d, e, f = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    g, h, i = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    co = [e * i - f * h, f * g - d * i, d * h - e * g]
    det = a * co[0] + b * co[1] + c * co[2]
    adj = jnp.stack(
        [
            jnp.stack([co[0], c * h - b * i, b * f - c * e], -1),
            jnp.stack([co[1], a * i - c * g, c * d - a * f], -1),
            jnp.stack([co[2], b * g - a * h, a * e - b * d], -1),
        ],
        -2,
    )
    return adj / det[..., None, None]


def solve_small(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """``x`` with ``a x = b`` for ``a (..., n, n)``, ``b (..., n)``, ``n`` static and small:
    Gaussian elimination with partial pivoting, unrolled (no LAPACK). A zero pivot gives
    inf/NaN, as LAPACK's solve does."""
    a = jnp.asarray(a)
    b = jnp.asarray(b)
    n = a.shape[-1]
    rows = jnp.arange(n)
    for k in range(n):
        piv = k + jnp.argmax(jnp.abs(a[..., k:, k]), axis=-1)  # (...,)
        # swap rows k and piv (a permutation: the same bits as moving them)
        is_k = rows == k
        is_p = rows == piv[..., None]
        row_k, row_p = a[..., k, :], jnp.take_along_axis(a, piv[..., None, None], axis=-2)[..., 0, :]
        a = jnp.where(
            is_k[..., None], row_p[..., None, :], jnp.where(is_p[..., None], row_k[..., None, :], a)
        )
        bk, bp = b[..., k], jnp.take_along_axis(b, piv[..., None], axis=-1)[..., 0]
        b = jnp.where(is_k, bp[..., None], jnp.where(is_p, bk[..., None], b))
        below = rows > k
        f = jnp.where(below, a[..., :, k] / a[..., k, k][..., None], 0.0)
        a = a - f[..., :, None] * a[..., k, None, :]
        b = b - f * b[..., k, None]
    x = [None] * n
    for k in range(n - 1, -1, -1):
        acc = b[..., k]
        for j in range(k + 1, n):
            acc = acc - a[..., k, j] * x[j]
        x[k] = acc / a[..., k, k]
    return jnp.stack(x, -1)


def min_eigenvector3(s: jnp.ndarray, sweeps: int = 6) -> jnp.ndarray:
    """The unit eigenvector of the smallest eigenvalue of symmetric ``s (..., 3, 3)`` (sign
    arbitrary), by ``sweeps`` cyclic Jacobi sweeps (no LAPACK; 6 reach float64 precision on a
    3 × 3 matrix)."""
    s = jnp.asarray(s)
    v = jnp.broadcast_to(jnp.eye(3, dtype=s.dtype), s.shape)
    for _ in range(sweeps):
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq = s[..., p, q]
            app, aqq = s[..., p, p], s[..., q, q]
            small = jnp.abs(apq) <= 1e-30 * (jnp.abs(app) + jnp.abs(aqq)) + jnp.finfo(s.dtype).tiny
            safe = jnp.where(small, 1.0, apq)
            theta = (aqq - app) / (2 * safe)
            t = jnp.sign(theta) / (jnp.abs(theta) + jnp.sqrt(theta * theta + 1))
            t = jnp.where(theta == 0, 1.0, t)
            t = jnp.where(small, 0.0, t)
            c = 1 / jnp.sqrt(t * t + 1)
            sn = t * c
            rot = jnp.broadcast_to(jnp.eye(3, dtype=s.dtype), s.shape)
            rot = rot.at[..., p, p].set(c).at[..., q, q].set(c).at[..., p, q].set(sn).at[..., q, p].set(-sn)
            s = _mm3(_mm3(jnp.swapaxes(rot, -1, -2), s), rot)
            v = _mm3(v, rot)
    diag = jnp.stack([s[..., 0, 0], s[..., 1, 1], s[..., 2, 2]], -1)
    k = jnp.argmin(diag, axis=-1)
    return jnp.take_along_axis(v, k[..., None, None], axis=-1)[..., 0]


def _mm3(a, b):
    """``a @ b`` for ``(..., 3, 3)`` as elementwise products (XLA:CPU's dot on an axis of 3 is
    slow, and this sums in a fixed order)."""
    return (
        a[..., :, 0, None] * b[..., 0, None, :]
        + a[..., :, 1, None] * b[..., 1, None, :]
        + (a[..., :, 2, None] * b[..., 2, None, :])
    )

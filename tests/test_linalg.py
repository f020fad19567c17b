"""jaxcloth.geometry.linalg: BLAS-free linear algebra against NumPy's LAPACK, jitted and vmapped."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcloth.geometry import linalg


def _spd(rng, n, cond=1e3):
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (q * np.geomspace(1.0, 1.0 / cond, n)) @ q.T


def test_host_matmul_solve_inv_match_numpy():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(3, 5, 7)), rng.normal(size=(3, 7, 2))
    np.testing.assert_allclose(linalg.matmul(a, b), a @ b, rtol=1e-13, atol=1e-13)
    v = rng.normal(size=7)
    np.testing.assert_allclose(linalg.matmul(a[0], v), a[0] @ v, rtol=1e-13, atol=1e-13)
    m = rng.normal(size=(9, 9)) + 3 * np.eye(9)
    rhs = rng.normal(size=(9, 4))
    np.testing.assert_allclose(linalg.solve(m, rhs), np.linalg.solve(m, rhs), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(linalg.solve(m, rhs[:, 0]), np.linalg.solve(m, rhs[:, 0]), rtol=1e-10)
    np.testing.assert_allclose(linalg.inv(m), np.linalg.inv(m), rtol=1e-10, atol=1e-12)
    # a permutation needs the pivoting (a zero on the diagonal)
    p = np.eye(4)[[2, 0, 3, 1]]
    np.testing.assert_array_equal(linalg.inv(p), p.T)
    with pytest.raises(np.linalg.LinAlgError, match="singular"):
        linalg.solve(np.ones((3, 3)), np.ones(3))
    with pytest.raises(ValueError, match="do not contract"):
        linalg.matmul(a, a)


def test_rigid_inverse_inverts_a_pose():
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.3, -1.1, 0.7]).as_matrix()
    T[:3, 3] = [0.2, -1.2, 0.9]
    np.testing.assert_allclose(linalg.rigid_inverse(T) @ T, np.eye(4), atol=1e-14)
    np.testing.assert_allclose(
        linalg.rigid_inverse(np.stack([T, np.eye(4)]))[0], np.linalg.inv(T), atol=1e-14
    )


def test_inv3_eager_jit_and_vmap():
    rng = np.random.default_rng(1)
    ms = rng.normal(size=(5, 3, 3)) + 2 * np.eye(3)
    want = np.linalg.inv(ms)
    got = np.asarray(jax.vmap(linalg.inv3)(jnp.asarray(ms, jnp.float32)))
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-5)
    np.testing.assert_allclose(
        np.asarray(jax.jit(linalg.inv3)(ms[0].astype(np.float32))), want[0], rtol=2e-4, atol=2e-5
    )
    K = np.array([[580.0, 0, 319.5], [0, 580.0, 239.5], [0, 0, 1]], np.float32)
    np.testing.assert_allclose(np.asarray(linalg.inv3(K)) @ K, np.eye(3), atol=1e-6)


def test_solve_small_matches_lapack_and_its_gradient():
    rng = np.random.default_rng(2)
    a = np.stack([_spd(rng, 6) for _ in range(4)]).astype(np.float32)
    b = rng.normal(size=(4, 6)).astype(np.float32)
    want = np.linalg.solve(a.astype(np.float64), b.astype(np.float64)[..., None])[..., 0]
    got = np.asarray(jax.jit(linalg.solve_small)(a, b))
    np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-3 * np.abs(want).max())
    one = np.asarray(jax.vmap(linalg.solve_small)(a, b))
    np.testing.assert_allclose(one, got, rtol=1e-6, atol=1e-6 * np.abs(want).max())
    # pivoting: a zero leading entry
    p = np.array([[0.0, 2.0], [3.0, 1.0]], np.float32)
    np.testing.assert_allclose(
        np.asarray(linalg.solve_small(p, np.array([4.0, 5.0], np.float32))), [1.0, 2.0]
    )

    # the gradient is LAPACK's solve's (both differentiate the same function)
    def loss(solver, m):
        return jnp.sum(solver(m, b[0]) ** 2)

    g_ours = jax.grad(lambda m: loss(linalg.solve_small, m))(a[0])
    g_ref = jax.grad(lambda m: loss(lambda x, y: jnp.linalg.solve(x, y), m))(a[0])
    np.testing.assert_allclose(
        np.asarray(g_ours), np.asarray(g_ref), rtol=5e-3, atol=5e-3 * np.abs(g_ref).max()
    )


def test_min_eigenvector3_matches_eigh():
    dtype = np.float32
    rng = np.random.default_rng(3)
    mats = []
    for _ in range(6):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        mats.append((q * rng.uniform(0.1, 2.0, 3)) @ q.T)
    mats.append(np.diag([3.0, 1e-6, 2.0]))  # already diagonal: no rotation needed
    mats.append(np.diag([1.0, 1.0, 0.01]) + 1e-9)  # a repeated large eigenvalue (a plane fit's)
    s = np.stack(mats).astype(dtype)
    got = np.asarray(jax.vmap(linalg.min_eigenvector3)(s))
    _, vecs = np.linalg.eigh(s.astype(np.float64))
    want = vecs[..., 0]
    cos = np.abs(np.sum(got * want, -1)) / np.linalg.norm(got, axis=-1)
    np.testing.assert_allclose(cos, 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 1.0, rtol=1e-5)
    jitted = np.asarray(jax.jit(linalg.min_eigenvector3)(s[0]))
    np.testing.assert_allclose(jitted, np.asarray(linalg.min_eigenvector3(s[0])), atol=1e-6)

"""Shared test helpers: closed-form surfaces (REFERENCE §3), tolerances, and the jit/vmap check
(:func:`check_jit_vmap`: a kernel gives the same results called as is, jitted and vmapped)."""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("MPLBACKEND", "Agg")
# The tests compile dozens of perception programs and run each only a few times: XLA:CPU's
# backend at -O0 compiles a perception in about half the time and runs it slower, a good
# trade here. The level is part of JAX's
# compilation-cache key, so these programs never mix with a user's. Give
# --xla_backend_optimization_level in XLA_FLAGS to test at another level.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_optimization_level=0".strip()

# JAX's persistent compilation cache (jaxcloth.compile_cache), on before any test compiles: the
# test processes (pytest -n 2) then share their compiles instead of each compiling the same
# perception programs
from jaxcloth.compile_cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
REAL_DATA = SHARED / "data" / "real"
STEREO_DATA = SHARED / "data" / "stereo"

#: one tolerance table keyed by dtype: (rtol, atol) for comparing two computations of one value
TOL = {np.dtype(np.float32): (1e-4, 1e-4), np.dtype(np.float64): (1e-10, 1e-12)}


def assert_same(a, b, dtype=np.float32, scale=1.0):
    """Assert two computations of the same quantity agree to the dtype's tolerance."""
    rtol, atol = TOL[np.dtype(dtype)]
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=rtol, atol=atol * scale)


def grid(shape, spacing):
    """(x, y) metres of each cell relative to the exact grid centre."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    return (x - (w - 1) / 2) * spacing, (y - (h - 1) / 2) * spacing


def quadric(shape, spacing, k1, k2, angle=0.0):
    """h = -(k1 u² + k2 v²)/2 in a frame rotated by ``angle``: curvatures (k1, k2) at the centre."""
    x, y = grid(shape, spacing)
    c, s = np.cos(angle), np.sin(angle)
    u, v = c * x + s * y, -s * x + c * y
    return -(k1 * u**2 + k2 * v**2) / 2


def sphere_cap(shape, spacing, radius, centre_height=0.05):
    x, y = grid(shape, spacing)
    return np.sqrt(np.maximum(radius**2 - x**2 - y**2, 0.0)) - radius + centre_height


def cylinder(shape, spacing, radius, axis_angle=0.0):
    x, y = grid(shape, spacing)
    across = -np.sin(axis_angle) * x + np.cos(axis_angle) * y
    return np.sqrt(np.maximum(radius**2 - across**2, 0.0)) - radius


def assert_tree_close(got, want, *, rtol=1e-5, atol=1e-6):
    """Two pytrees of arrays agree: the same structure, floats to ``rtol``/``atol``, the rest
    exactly."""
    import jax

    g, gt = jax.tree.flatten(got)
    w, wt = jax.tree.flatten(want)
    assert gt == wt, (gt, wt)
    for i, (a, b) in enumerate(zip(g, w)):
        a, b = np.asarray(a), np.asarray(b)
        assert a.shape == b.shape and a.dtype == b.dtype, (i, a.shape, b.shape, a.dtype, b.dtype)
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a, b, rtol=rtol, atol=atol, err_msg=f"leaf {i}")
        else:
            np.testing.assert_array_equal(a, b, err_msg=f"leaf {i}")


def check_jit_vmap(fn, items, *, rtol=1e-5, atol=1e-6):
    """``fn`` (arrays in, a pytree of arrays out; static arguments bound) gives the same results
    three ways: under ``jax.jit`` on each argument tuple of ``items`` (equal shapes, at least
    two), called as is (op by op) on the first, and under ``jax.vmap`` over the items stacked on
    a leading axis (jitted). Returns the jitted results, for the caller's reference checks."""
    import jax
    import jax.numpy as jnp

    assert len(items) >= 2, "a batch needs at least two items"
    jitted = jax.jit(fn)
    results = [jitted(*args) for args in items]
    assert_tree_close(fn(*items[0]), results[0], rtol=rtol, atol=atol)
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *items)
    batched = jax.jit(jax.vmap(fn))(*stacked)
    for i, want in enumerate(results):
        assert_tree_close(jax.tree.map(lambda x, i=i: x[i], batched), want, rtol=rtol, atol=atol)
    return results


@pytest.fixture(scope="module", autouse=True)
def release_compiled_programs():
    """After each test module, drop the programs JAX holds compiled (later modules load theirs
    again from the compilation cache). Each loaded XLA:CPU executable maps memory regions of its
    own: a process that kept every program of the suite (the op-by-op calls of
    :func:`check_jit_vmap` among them) could pass Linux's ``vm.max_map_count``, where XLA fails
    to load one more."""
    yield
    import gc

    import jax

    jax.clear_caches()
    gc.collect()


@pytest.fixture
def rng():
    return np.random.default_rng(1234)

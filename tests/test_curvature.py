"""Curvatures and shape types against closed forms (REFERENCE §3) and independent references."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_same, cylinder, grid, quadric, sphere_cap
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage
from scipy.interpolate import LSQBivariateSpline

from jaxcloth.geometry import (
    bspline_surface,
    gaussian_derivatives,
    shape_index,
    shape_types,
    surface_curvatures,
)
from jaxcloth.geometry.smoothing import bspline_knots

SP = 0.002
SHAPE = (61, 81)
CENTRE = (30, 40)
METHODS = ("gaussian", "bspline")


def _curv(h, method="gaussian", spacing=SP, **kw):
    return surface_curvatures(jnp.asarray(h, jnp.float32), spacing, method=method, **kw)


def _interior(a, margin=12):
    return np.asarray(a)[margin:-margin, margin:-margin]


@pytest.mark.parametrize("method", METHODS)
def test_sphere_cap(method):
    R = 0.12
    c = _curv(sphere_cap(SHAPE, SP, R), method)
    x, y = grid(SHAPE, SP)
    inner = (np.hypot(x, y) < 0.04)[12:-12, 12:-12]
    for k in (c.k_max, c.k_min):
        np.testing.assert_allclose(_interior(k)[inner], 1 / R, rtol=0.02)
    np.testing.assert_allclose(_interior(c.mean)[inner], 1 / R, rtol=0.02)
    np.testing.assert_allclose(_interior(c.gaussian)[inner], 1 / R**2, rtol=0.04)
    assert int(shape_types(c.k_max, c.k_min)[CENTRE]) == 8  # cap


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("axis_angle", [0.0, np.pi / 2, 0.6])
def test_cylinder_and_direction(method, axis_angle):
    R = 0.1  # larger than the grid's half-extent: no clipped edge (a least-squares spline rings there)
    c = _curv(cylinder(SHAPE, SP, R, axis_angle), method)
    np.testing.assert_allclose(_interior(c.k_max), 1 / R, rtol=0.02)
    np.testing.assert_allclose(_interior(c.k_min), 0.0, atol=0.02 / R)
    across = np.array([-np.sin(axis_angle), np.cos(axis_angle)])
    d = _interior(c.direction)
    np.testing.assert_allclose(np.abs(d @ across), 1.0, atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-5)
    assert np.all((d[..., 0] > 0) | ((d[..., 0] == 0) & (d[..., 1] >= 0)))  # canonical sign
    assert int(shape_types(c.k_max, c.k_min)[CENTRE]) == 6  # ridge


@pytest.mark.parametrize("method", METHODS)
def test_cup_and_rut(method):
    c = _curv(-sphere_cap(SHAPE, SP, 0.12), method)
    np.testing.assert_allclose(float(c.k_max[CENTRE]), -1 / 0.12, rtol=0.02)
    assert int(shape_types(c.k_max, c.k_min)[CENTRE]) == 0  # cup
    c = _curv(-cylinder(SHAPE, SP, 0.08), method)
    np.testing.assert_allclose(float(c.k_min[CENTRE]), -12.5, rtol=0.02)
    assert int(shape_types(c.k_max, c.k_min)[CENTRE]) == 2  # rut


def _quadric_for_type(t, k1=10.0, angle=0.3):
    s_star = (t - 4) / 4
    ratio = np.tan(np.pi * abs(s_star) / 2 - np.pi / 4)
    h = quadric(SHAPE, SP, k1, k1 * ratio, angle)
    return (h if s_star >= 0 else -h), s_star


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("t", range(9))
def test_all_nine_types_on_quadrics(method, t):
    h, s_star = _quadric_for_type(t)
    c = _curv(h, method)
    s = shape_index(c.k_max, c.k_min)
    assert abs(float(s[CENTRE]) - s_star) < 2e-3
    assert int(shape_types(c.k_max, c.k_min)[CENTRE]) == t


def test_quadric_curvatures_exact_at_origin():
    """At the origin of h = -(k1 u² + k2 v²)/2 the principal curvatures are exactly (k1, k2)."""
    shape = (61, 61)  # odd: the origin is a pixel
    for k1, k2 in [(12.0, 3.0), (12.0, -7.0), (-2.0, -9.0)]:
        for method in METHODS:
            c = _curv(quadric(shape, SP, k1, k2, 0.4), method)
            got = sorted([float(c.k_max[30, 30]), float(c.k_min[30, 30])])
            np.testing.assert_allclose(got, sorted([k1, k2]), rtol=1e-3)


def test_gaussian_bump_smoothed_closed_form():
    A, s, sigma = 0.02, 0.02, 0.002
    shape = (101, 101)
    x, y = grid(shape, SP)
    h = A * np.exp(-(x**2 + y**2) / (2 * s**2))
    c = _curv(h, "gaussian", sigma=sigma)
    expected = A * s**2 / (s**2 + sigma**2) ** 2
    np.testing.assert_allclose(float(c.k_max[50, 50]), expected, rtol=0.01)
    np.testing.assert_allclose(float(c.k_min[50, 50]), expected, rtol=0.01)
    cb = _curv(h, "bspline", sigma=sigma)
    np.testing.assert_allclose(float(cb.k_max[50, 50]), A / s**2, rtol=0.02)


def test_sinusoid_crest_after_smoothing():
    A, period, sigma = 0.005, 0.05, 0.002
    shape = (40, 100)  # 4 whole periods across 0.2 m
    x = np.arange(shape[1]) * SP
    h = np.broadcast_to(A * np.cos(2 * np.pi * x / period), shape)
    k = 2 * np.pi / period
    c = _curv(h, "gaussian", sigma=sigma, mode="wrap")
    crest = np.asarray(c.k_max)[:, ::25]
    np.testing.assert_allclose(crest, A * k**2 * np.exp(-(sigma**2) * k**2 / 2), rtol=0.01)
    # everywhere: kappa = -h''/(1+h'^2)^1.5 of the smoothed sinusoid
    a = A * np.exp(-(sigma**2) * k**2 / 2)
    hp, hpp = -a * k * np.sin(k * x), -a * k**2 * np.cos(k * x)
    kappa = -hpp / (1 + hp**2) ** 1.5
    got = np.where(kappa > 0, np.asarray(c.k_max)[20], np.asarray(c.k_min)[20])
    np.testing.assert_allclose(got, kappa, atol=0.01 * A * k**2)


def test_monkey_saddle_is_plane_at_origin():
    shape = (61, 61)
    x, y = grid(shape, SP)
    c = _curv(100.0 * (x**3 - 3 * x * y**2), "gaussian")
    assert abs(float(c.mean[30, 30])) < 1e-3 and abs(float(c.gaussian[30, 30])) < 1e-3
    assert int(shape_types(c.k_max, c.k_min, majority_window=1)[30, 30]) == 9


@pytest.mark.parametrize("method", METHODS)
def test_constant_offset_changes_nothing(method):
    h, _ = _quadric_for_type(5)
    a = _curv(h, method)
    b = _curv(h + 0.3, method)
    # float32 rounding of h + 0.3 (ulp 3e-8 m) is all that may differ
    tol = 2e-3 if method == "gaussian" else 5e-3
    for f in ("k_max", "k_min", "mean", "gaussian"):
        ref = _interior(getattr(a, f))
        np.testing.assert_allclose(_interior(getattr(b, f)), ref, atol=tol * np.max(np.abs(ref)))


@pytest.mark.parametrize("method", METHODS)
def test_rotation_rotates_direction_field(method):
    x, y = grid(SHAPE, SP)
    h = 0.01 * np.cos(2 * np.pi * (0.8 * x + 0.3 * y) / 0.07) * np.exp(-(x**2 + y**2) / 0.05**2)
    a = _curv(h, method)
    b = _curv(np.rot90(h).copy(), method)
    np.testing.assert_allclose(np.rot90(np.asarray(a.k_max)), b.k_max, atol=2e-3 * float(jnp.max(a.k_max)))
    # np.rot90 maps a vector (vx, vy) to (vy, -vx)
    da = np.rot90(np.asarray(a.direction))
    rotated = np.stack([da[..., 1], -da[..., 0]], -1)
    anis = np.rot90(np.asarray(a.k_max - a.k_min)) > 0.2 * float(jnp.max(a.k_max - a.k_min))
    dots = np.abs(np.sum(rotated * np.asarray(b.direction), -1))
    assert np.all(dots[anis] > 0.999)


@pytest.mark.parametrize("method", METHODS)
def test_scaling(method):
    h, _ = _quadric_for_type(6, k1=0.2)
    a = _curv(h, method)
    b = _curv(2 * h, method)  # small slopes (< 0.02): curvature scales with the height
    np.testing.assert_allclose(_interior(b.k_max), 2 * _interior(a.k_max), rtol=2e-3)
    c = _curv(3 * h, method, spacing=3 * SP, sigma=3 * 0.002)  # units scaling: exact
    np.testing.assert_allclose(_interior(c.k_max), _interior(a.k_max) / 3, rtol=1e-4, atol=1e-4)


# --------------------------------------------------------------------------- references


def test_bspline_matches_scipy_lsq_bivariate_spline(rng):
    shape, ks = (40, 53), 8.0
    z = ndimage.gaussian_filter(rng.normal(size=shape), 3.0) * 0.01
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    tr, tc = bspline_knots(shape[0], ks)[4:-4], bspline_knots(shape[1], ks)[4:-4]
    ref = LSQBivariateSpline(rows.ravel(), cols.ravel(), z.ravel(), tr, tc, kx=3, ky=3)
    with jax.enable_x64(True):
        s, sx, sy, sxx, sxy, syy = bspline_surface(jnp.asarray(z), 1.0, knot_spacing=ks)
    r, c = rows.ravel(), cols.ravel()
    np.testing.assert_allclose(np.asarray(s).ravel(), ref.ev(r, c), atol=1e-9)
    np.testing.assert_allclose(np.asarray(sx).ravel(), ref.ev(r, c, dy=1), atol=1e-9)
    np.testing.assert_allclose(np.asarray(sy).ravel(), ref.ev(r, c, dx=1), atol=1e-9)
    np.testing.assert_allclose(np.asarray(sxx).ravel(), ref.ev(r, c, dy=2), atol=1e-9)
    np.testing.assert_allclose(np.asarray(syy).ravel(), ref.ev(r, c, dx=2), atol=1e-9)
    np.testing.assert_allclose(np.asarray(sxy).ravel(), ref.ev(r, c, dx=1, dy=1), atol=1e-9)


def test_bspline_penalty_smooths_and_mask_is_honoured(rng):
    shape = (40, 50)
    x, y = grid(shape, SP)
    z = 0.01 * np.cos(x / 0.02) + rng.normal(0, 1e-3, shape)
    plain = bspline_surface(jnp.asarray(z, jnp.float32), SP, knot_spacing=4)[3]
    smooth = bspline_surface(jnp.asarray(z, jnp.float32), SP, knot_spacing=4, penalty=10.0)[3]
    assert float(jnp.std(smooth)) < float(jnp.std(plain))
    # with a mask, garbage under masked pixels must not leak into the fit
    valid = np.ones(shape, bool)
    valid[10:20, 15:30] = False
    clean = 0.01 * np.cos(x / 0.02)
    dirty = np.where(valid, clean, 5.0)
    fit = bspline_surface(jnp.asarray(dirty, jnp.float32), SP, knot_spacing=6, valid=jnp.asarray(valid))[0]
    ref = bspline_surface(jnp.asarray(clean, jnp.float32), SP, knot_spacing=6)[0]
    np.testing.assert_allclose(np.asarray(fit)[valid], np.asarray(ref)[valid], atol=3e-4)


def test_gaussian_derivatives_match_scipy_on_zero_mean_input(rng):
    z = ndimage.gaussian_filter(rng.normal(size=(45, 52)), 2.0)
    z -= z.mean()
    sigma = 2.0
    with jax.enable_x64(True):
        f, fx, fy, fxx, fxy, fyy = gaussian_derivatives(jnp.asarray(z), sigma)
    ref = {
        "f": ndimage.gaussian_filter(z, sigma, order=(0, 0)),
        "fx": ndimage.gaussian_filter(z, sigma, order=(0, 1)),
        "fy": ndimage.gaussian_filter(z, sigma, order=(1, 0)),
        "fxx": ndimage.gaussian_filter(z, sigma, order=(0, 2)),
        "fxy": ndimage.gaussian_filter(z, sigma, order=(1, 1)),
        "fyy": ndimage.gaussian_filter(z, sigma, order=(2, 0)),
    }
    got = {"f": f, "fx": fx, "fy": fy, "fxx": fxx, "fxy": fxy, "fyy": fyy}
    for name, tol in (
        ("f", 1e-6),
        ("fx", 2e-3),
        ("fy", 2e-3),
        ("fxy", 4e-3),
        ("fxx", 1e-2),
        ("fyy", 1e-2),
    ):
        scale = np.max(np.abs(ref[name]))
        np.testing.assert_allclose(np.asarray(got[name]), ref[name], atol=tol * scale, err_msg=name)


def test_corrected_kernels_are_exact_on_quadratics_at_one_metre():
    """REFERENCE §2.3: with raw depth about 1 m, uncorrected kernels turn a cup into a cap."""
    shape = (41, 41)
    x, y = grid(shape, SP)
    cup = 1.0 + 5.0 * (x**2 + y**2) / 2  # k = -5 (a cup) riding on a 1 m offset
    with jax.enable_x64(True):
        c = surface_curvatures(jnp.asarray(cup), SP)
        np.testing.assert_allclose(float(c.k_max[20, 20]), -5.0, rtol=1e-6)
    sigma_px = 1.0
    unc = ndimage.gaussian_filter(cup, sigma_px, order=(0, 2))[20, 20] / SP**2
    assert abs(unc + 5.0) > 1.0  # scipy's sampled kernel is biased by the offset


def test_shape_index_matches_skimage_away_from_umbilics():
    from skimage.feature import shape_index as sk_shape_index

    shape = (70, 90)
    rows, cols = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    img = 1e-3 * (np.cos(cols / 9.0) + 0.6 * np.cos(rows / 7.0 + cols / 15.0))
    sigma = 2.0
    ref = sk_shape_index(img, sigma=sigma, mode="reflect")
    c = surface_curvatures(jnp.asarray(img, jnp.float32), 1.0, sigma=sigma)
    ours = np.asarray(shape_index(c.k_max, c.k_min))
    k1, k2 = np.asarray(c.k_max), np.asarray(c.k_min)
    m = 10
    ok = (np.abs(k1 - k2) > 0.1 * np.max(np.abs(k1 - k2))) & (
        np.hypot(k1, k2) > 0.1 * np.max(np.hypot(k1, k2))
    )
    ok &= np.isfinite(ref)
    sl = (slice(m, -m), slice(m, -m))
    assert ok[sl].mean() > 0.5
    np.testing.assert_allclose(ours[sl][ok[sl]], ref[sl][ok[sl]], atol=0.03)


# --------------------------------------------------------------------------- jit, vmap, grad


@pytest.mark.parametrize("method", METHODS)
def test_jit_equals_eager_and_vmap_equals_loop(rng, method):
    shape = (37, 45)
    hs = np.stack([quadric(shape, SP, 8.0, -3.0, a) + 1e-4 * rng.normal(size=shape) for a in (0.1, 0.7, 1.3)])
    hs = jnp.asarray(hs, jnp.float32)

    def f(h):
        c = surface_curvatures(h, SP, method=method)
        # the direction is ill-conditioned near umbilics: compare it where k_max - k_min is large
        aniso = (c.k_max - c.k_min) > 0.05 * jnp.max(c.k_max - c.k_min)
        return (
            c.k_max,
            c.k_min,
            jnp.where(aniso[..., None], c.direction, 0.0),
            shape_types(c.k_max, c.k_min),
        )

    def check(a, b):
        assert_same(a, b, scale=float(jnp.max(jnp.abs(a))) if a.dtype != jnp.int8 else 1)

    eager = [f(h) for h in hs]
    jitted = jax.jit(f)(hs[0])
    batched = jax.jit(jax.vmap(f))(hs)
    for a, b in zip(eager[0], jitted):
        check(a, b)
    for i, e in enumerate(eager):
        for a, b in zip(e, batched):
            check(a, b[i])


def test_gradients_are_finite_and_match_finite_differences(rng):
    shape = (24, 28)
    with jax.enable_x64(True):
        h0 = jnp.asarray(quadric(shape, SP, 9.0, 2.0, 0.5) + 1e-4 * rng.normal(size=shape))
        w = jnp.asarray(rng.uniform(size=shape))

        def loss(h):
            c = surface_curvatures(h, SP)
            s = shape_index(c.k_max, c.k_min)
            return jnp.sum(w * c.k_max) + jnp.sum(w * c.gaussian) * 1e-2 + jnp.sum(w * s)

        g = jax.grad(loss)(h0)
        assert bool(jnp.all(jnp.isfinite(g)))
        for seed in range(3):
            v = jnp.asarray(np.random.default_rng(seed).normal(size=shape))
            eps = 1e-7
            fd = (loss(h0 + eps * v) - loss(h0 - eps * v)) / (2 * eps)
            np.testing.assert_allclose(float(jnp.sum(g * v)), float(fd), rtol=1e-5)
    # at umbilics and on planes the gradient stays finite too
    flat = jnp.zeros((16, 16), jnp.float32)
    g = jax.grad(lambda h: jnp.sum(shape_index(*(lambda c: (c.k_max, c.k_min))(surface_curvatures(h, SP)))))(
        flat
    )
    assert bool(jnp.all(jnp.isfinite(g)))


@settings(max_examples=15, deadline=None)
@given(
    k1=st.floats(2.0, 40.0),
    ratio=st.floats(-1.0, 1.0),
    angle=st.floats(0.0, np.pi),
    offset=st.floats(-0.2, 0.2),
)
def test_property_quadric_curvatures(k1, ratio, angle, offset):
    shape = (31, 31)
    h = quadric(shape, SP, k1, k1 * ratio, angle) + offset
    c = surface_curvatures(jnp.asarray(h, jnp.float32), SP)
    got = sorted([float(c.k_max[15, 15]), float(c.k_min[15, 15])])
    np.testing.assert_allclose(got, sorted([k1, k1 * ratio]), atol=2e-3 * k1 + 0.02)

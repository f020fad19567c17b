"""The kernels the perception composes, each tested three ways: against a reference (a closed
form or SciPy), jitted, and vmapped over a batch of odd-shaped maps (:func:`conftest.check_jit_vmap`).

The triplet, grouping and quantification kernels run on raised-cosine wrinkles,
``h = H cos²(π (x − x0) / W)`` for ``|x − x0| < W / 2``: the Laplacian ``h_xx`` changes sign at
``x0 ± W / 4`` (the contours, at height ``H / 2``), so a triplet across it has width ``W / 2``,
height ``H / 2`` and the profile's arc length between the contours as its geodesic.
"""

from __future__ import annotations

import functools
import math

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import check_jit_vmap
from scipy import integrate, ndimage

from jaxcloth.geometry import PerceptionParams, auto_sigma, fill_invalid, laplacian, match_triplets
from jaxcloth.geometry.noise import sigma_for_noise
from jaxcloth.geometry.quantify import quantify_wrinkles
from jaxcloth.geometry.ridge_graph import select_ridge_points
from jaxcloth.geometry.shape_index import RIDGE
from jaxcloth.geometry.wrinkles import group_wrinkles

SPACING = (0.0015, 0.001)  # (dy, dx), m: anisotropic on purpose
SHAPE = (45, 97)  # odd, not square
PARAMS = PerceptionParams(max_segments=16, max_wrinkles=8)  # small slot counts: quick compiles


# ----------------------------------------------------------------------------- laplacian
def test_laplacian_against_scipy_and_under_jit_vmap():
    rng = np.random.default_rng(0)
    dy, dx = SPACING
    maps = [ndimage.gaussian_filter(rng.normal(0, 0.01, SHAPE), 3).astype(np.float32) for _ in range(3)]
    fn = functools.partial(laplacian, spacing=SPACING, window=16)
    got = check_jit_vmap(fn, [(jnp.asarray(h),) for h in maps], atol=1e-3)
    s = 16 / 8.0  # the template's sigma, px
    for h, lap in zip(maps, got):
        h64 = h.astype(np.float64)
        want = ndimage.gaussian_filter(h64, s, order=(0, 2), mode="reflect", truncate=4.0) / dx**2
        want += ndimage.gaussian_filter(h64, s, order=(2, 0), mode="reflect", truncate=4.0) / dy**2
        top = np.abs(want).max()
        # the same filter to a fraction of a per cent (the kernels are normalised differently: ours
        # is exact on quadrics, below); within its radius of the border reflected samples weigh in
        np.testing.assert_allclose(np.asarray(lap)[9:-9, 9:-9], want[9:-9, 9:-9], atol=5e-3 * top)
        np.testing.assert_allclose(np.asarray(lap), want, atol=1e-2 * top)


def test_laplacian_of_a_quadric_is_its_closed_form():
    dy, dx = SPACING
    y, x = np.mgrid[0 : SHAPE[0], 0 : SHAPE[1]]
    k1, k2 = 4.0, -1.5
    h = -(k1 * (x * dx) ** 2 + k2 * (y * dy) ** 2) / 2
    lap = np.asarray(laplacian(jnp.asarray(h, jnp.float32), SPACING, window=16))
    inner = lap[12:-12, 12:-12]  # away from the reflected border
    np.testing.assert_allclose(inner, -(k1 + k2), atol=0.02 * (abs(k1) + abs(k2)))


# ---------------------------------------------------------------------------- fill_invalid
def _holes(rng, shape, fraction):
    valid = rng.random(shape) > fraction
    valid[rng.integers(0, shape[0]), :] = False  # a dropout row
    return valid


def test_fill_invalid_keeps_the_valid_and_fills_within_their_range_under_jit_vmap():
    rng = np.random.default_rng(1)
    shape = (29, 47)
    items = []
    for _ in range(3):
        z = ndimage.gaussian_filter(rng.normal(0, 1, shape), 2).astype(np.float32)
        valid = _holes(rng, shape, 0.4)
        z[~valid] = np.nan  # never read
        items.append((jnp.asarray(z), jnp.asarray(valid)))
    got = check_jit_vmap(fill_invalid, items, atol=1e-5)
    for (z, valid), f in zip(items, got):
        z, valid, f = np.asarray(z), np.asarray(valid), np.asarray(f)
        assert np.all(np.isfinite(f))
        np.testing.assert_array_equal(f[valid], z[valid])  # the valid cells exactly
        lo, hi = z[valid].min(), z[valid].max()
        assert np.all((f >= lo - 1e-6) & (f <= hi + 1e-6))  # means of valid cells: inside their range


def test_fill_invalid_closed_forms():
    rng = np.random.default_rng(2)
    shape = (33, 21)
    valid = jnp.asarray(_holes(rng, shape, 0.7))
    const = np.asarray(fill_invalid(jnp.full(shape, 0.25, jnp.float32), valid))
    np.testing.assert_allclose(const, 0.25, rtol=1e-6)  # a constant stays constant
    none = np.asarray(fill_invalid(jnp.ones(shape, jnp.float32), jnp.zeros(shape, bool)))
    np.testing.assert_array_equal(none, 0.0)  # nothing valid: zeros
    # one valid cell: it fills everything
    one = np.zeros(shape, bool)
    one[5, 7] = True
    np.testing.assert_allclose(
        np.asarray(fill_invalid(jnp.full(shape, 3.0, jnp.float32), jnp.asarray(one))), 3.0
    )


# ------------------------------------------------------------------------------ auto_sigma
def test_auto_sigma_follows_the_white_noise_rule_under_jit_vmap():
    """On a flat table with white height noise ``σ_n`` the scale is the closed-form rule
    ``σ = d · cbrt(0.244 σ_n / (target d²))``: 0.244 is ``sqrt(3 / 16π)``, the standard deviation
    of a unit Gaussian's second derivative applied to unit white noise, checked here too."""
    rng = np.random.default_rng(3)
    shape = (121, 163)
    noises = (0.0005, 0.001, 0.002)
    items = [
        (jnp.asarray(rng.normal(0, s, shape), jnp.float32), jnp.ones(shape, bool)) for s in noises
    ]  # fmt: skip
    fn = functools.partial(auto_sigma, spacing=SPACING, minimum=0.001, maximum=0.05)
    got = check_jit_vmap(fn, items, rtol=1e-4)
    d = min(SPACING)
    for s, sigma in zip(noises, got):
        want = d * np.cbrt(np.sqrt(3 / (16 * np.pi)) * s / (0.15 * d * d))
        assert float(sigma) == pytest.approx(want, rel=0.1), (s, float(sigma), want)
        assert float(sigma) == pytest.approx(float(sigma_for_noise(s, SPACING, minimum=0.001)), rel=0.1)
    white = rng.normal(0, 1, (400, 400))
    g = ndimage.gaussian_filter(white, 4.0, order=(0, 2))[40:-40, 40:-40]
    assert g.std() * 4.0**3 == pytest.approx(0.244, rel=0.05)


def test_auto_sigma_bounds():
    flat = jnp.zeros((61, 67), jnp.float32)
    valid = jnp.ones((61, 67), bool)
    assert float(auto_sigma(flat, valid, SPACING, minimum=0.003)) == pytest.approx(0.003)  # no noise
    loud = jnp.asarray(np.random.default_rng(4).normal(0, 0.05, (61, 67)), jnp.float32)
    assert float(auto_sigma(loud, valid, SPACING, maximum=0.02)) == pytest.approx(0.02)


# ------------------------------------------------- triplets, grouping and quantification
def raised_cosine(shape, spacing, wrinkles):
    """``(h, h_xx)``: raised-cosine wrinkles ``(x0, H, W)`` (m) running along the rows."""
    dy, dx = spacing
    x = np.arange(shape[1]) * dx
    h = np.zeros(shape[1])
    lap = np.zeros(shape[1])
    for x0, H, W in wrinkles:
        x0 = round(x0 / dx) * dx  # the crest on a column
        inside = np.abs(x - x0) < W / 2
        h += np.where(inside, H * np.cos(np.pi * (x - x0) / W) ** 2, 0.0)
        lap += np.where(inside, -(H / 2) * (2 * np.pi / W) ** 2 * np.cos(2 * np.pi * (x - x0) / W), 0.0)
    return np.tile(h, (shape[0], 1)).astype(np.float32), np.tile(lap, (shape[0], 1)).astype(np.float32)


def arc_length(H, W):
    """The profile's length between its contours, ``x0 ± W / 4``."""
    return integrate.quad(
        lambda x: math.hypot(1.0, H * np.pi / W * math.sin(2 * np.pi * x / W)), -W / 4, W / 4
    )[0]


def to_world(r, c, h):
    return jnp.stack([c * SPACING[1], r * SPACING[0], h], -1)


ROWS = np.arange(6, SHAPE[0] - 6)  # the ridge points' rows (a margin for the borders)
CASES = [  # (x0, H, W) per map; the maps of a batch share SHAPE
    [(0.030, 0.012, 0.040)],
    [(0.045, 0.008, 0.030)],
    [(0.040, 0.016, 0.050)],
]


def _triplet_inputs(wrinkles):
    h, lap = raised_cosine(SHAPE, SPACING, wrinkles)
    cols = np.concatenate([np.full(len(ROWS), round(x0 / SPACING[1])) for x0, _, _ in wrinkles])
    rows = np.tile(ROWS, len(wrinkles)).astype(np.float32)
    rc = np.stack([rows, cols], -1).astype(np.float32)
    direction = np.tile([1.0, 0.0], (len(rc), 1)).astype(np.float32)
    types = np.full(SHAPE, RIDGE, np.int8)
    return (jnp.asarray(h), jnp.asarray(lap), jnp.asarray(types), jnp.ones(SHAPE, bool), jnp.asarray(rc),
            jnp.asarray(direction), jnp.ones(len(rc), bool))  # fmt: skip


MAX_STEPS = int(math.ceil(0.03 / (0.5 * SPACING[1])))
triplets_fn = functools.partial(match_triplets, to_world=to_world, spacing=SPACING, max_steps=MAX_STEPS)


def test_match_triplets_measures_a_raised_cosine_under_jit_vmap():
    items = [_triplet_inputs(w) for w in CASES]
    got = check_jit_vmap(lambda *a: triplets_fn(*a), items, rtol=1e-4, atol=1e-6)
    for (wrinkle,), trip in zip(CASES, got):
        _, H, W = wrinkle
        assert bool(np.all(np.asarray(trip.valid)))
        np.testing.assert_allclose(np.asarray(trip.width), W / 2, rtol=0.01)
        np.testing.assert_allclose(np.asarray(trip.height), H / 2, rtol=0.02)
        np.testing.assert_allclose(np.asarray(trip.geodesic), arc_length(H, W), rtol=0.005)
        assert np.all(np.asarray(trip.geodesic) > np.asarray(trip.euclidean))


def test_match_triplets_fails_without_a_contour():
    h, lap, types, valid, rc, direction, ok = _triplet_inputs(CASES[0])
    flat_lap = jnp.full(SHAPE, -1.0, jnp.float32)  # no sign change: no contour on either side
    assert not bool(np.any(np.asarray(triplets_fn(h, flat_lap, types, valid, rc, direction, ok).valid)))
    rut = jnp.full(SHAPE, 1, jnp.int8)  # concave everywhere: the walk leaves the ridge region
    assert not bool(np.any(np.asarray(triplets_fn(h, lap, rut, valid, rc, direction, ok).valid)))


def test_match_triplets_climbs_from_a_flank_to_the_crest():
    """Ridge points 3 mm beside the crest (as where the curvature peaks on a skewed profile): the
    strict descent fails on the side up the flank; a climb of at least those steps gives the
    contours, the width and the geodesic that the crest itself gives; a shorter one still fails."""
    h, lap, types, valid, rc, direction, ok = _triplet_inputs(CASES[0])
    _, H, W = CASES[0][0]
    off = rc + jnp.asarray([0.0, 3.0])  # 3 columns of 1 mm towards +x
    up = int(round(3.0 / 0.5))  # half-pixel steps up to the crest
    strict = triplets_fn(h, lap, types, valid, off, direction, ok)
    assert not bool(np.any(np.asarray(strict.valid)))
    short = triplets_fn(h, lap, types, valid, off, direction, ok, max_climb=up - 2)
    assert not bool(np.any(np.asarray(short.valid)))
    climbed = triplets_fn(h, lap, types, valid, off, direction, ok, max_climb=up + 2)
    crest = triplets_fn(h, lap, types, valid, rc, direction, ok)
    assert bool(np.all(np.asarray(climbed.valid)))
    for name in ("left", "right"):
        np.testing.assert_allclose(
            np.asarray(getattr(climbed, name)), np.asarray(getattr(crest, name)), atol=0.02
        )
    np.testing.assert_allclose(np.asarray(climbed.width), W / 2, rtol=0.01)
    np.testing.assert_allclose(np.asarray(climbed.geodesic), arc_length(H, W), rtol=0.005)
    # the climb does not change a walk that starts on the crest
    same = triplets_fn(h, lap, types, valid, rc, direction, ok, max_climb=up + 2)
    np.testing.assert_array_equal(np.asarray(same.left), np.asarray(crest.left))


def _lines(shape, segments):
    """A ridge mask of straight segments ``(r0, c0, r1, c1)`` (inclusive) and their tangents."""
    mask = np.zeros(shape, bool)
    tangent = np.zeros(shape + (2,), np.float32)
    for r0, c0, r1, c1 in segments:
        n = max(abs(r1 - r0), abs(c1 - c0)) + 1
        rr, cc = np.round(np.linspace(r0, r1, n)).astype(int), np.round(np.linspace(c0, c1, n)).astype(int)
        mask[rr, cc] = True
        t = np.array([(c1 - c0) * SPACING[1], (r1 - r0) * SPACING[0]])
        tangent[rr, cc] = t / np.linalg.norm(t)
    return mask, tangent


GROUPING = dict(
    max_segments=PARAMS.max_segments, max_wrinkles=PARAMS.max_wrinkles, link_distance=0.03, link_angle=25.0,
    split_rmse=0.0005, hough_min_angle=20.0, split_depth=PARAMS.split_depth, min_points=6,
)  # fmt: skip


def _group(mask, tangent_img, n):
    pts = select_ridge_points(mask, jnp.ones(mask.shape), n)
    xy = jnp.stack([pts.rc[:, 1] * SPACING[1], pts.rc[:, 0] * SPACING[0]], -1).astype(jnp.float32)
    tangent = tangent_img[pts.rc[:, 0], pts.rc[:, 1]]
    return pts, group_wrinkles(pts, xy, tangent, SPACING, **GROUPING)


LINE_SETS = [  # two far-apart straight crests per map: (r0, c0, r1, c1)
    [(5, 8, 5, 60), (15, 80, 40, 80)],
    [(30, 5, 30, 50), (4, 70, 38, 92)],
    [(10, 10, 35, 40), (40, 55, 40, 90)],
]


def test_group_wrinkles_finds_each_straight_crest_under_jit_vmap():
    items = []
    for segments in LINE_SETS:
        mask, tangent = _lines(SHAPE, segments)
        items.append((jnp.asarray(mask), jnp.asarray(tangent)))
    got = check_jit_vmap(lambda m, t: _group(m, t, 128), items, rtol=1e-4, atol=1e-6)
    for segments, (m, _), (pts, groups) in zip(LINE_SETS, items, got):
        rc = np.asarray(pts.rc)[np.asarray(pts.valid)]
        lab = np.asarray(groups.label)[np.asarray(pts.valid)]
        assert len(rc) == int(np.sum(np.asarray(m)))
        seen = set()
        for r0, c0, r1, c1 in segments:
            n = max(abs(r1 - r0), abs(c1 - c0)) + 1
            on = {
                (int(r), int(c))
                for r, c in zip(np.round(np.linspace(r0, r1, n)), np.round(np.linspace(c0, c1, n)))
            }
            mine = np.array([(int(r), int(c)) in on for r, c in rc])
            labels = set(lab[mine].tolist())
            assert len(labels) == 1 and -1 not in labels, labels  # one wrinkle per crest
            (k,) = labels
            assert k not in seen  # and different crests, different wrinkles
            seen.add(k)
            t = np.array([(c1 - c0) * SPACING[1], (r1 - r0) * SPACING[0]])
            axis = np.asarray(groups.axis[k])
            assert abs(axis @ t) / np.linalg.norm(t) == pytest.approx(1.0, abs=1e-3)
            assert int(groups.n_points[k]) == mine.sum()
            assert float(groups.rmse_px[k]) < 0.5  # a straight line, rounded to pixels
        assert set(lab.tolist()) == seen


def _quantified(h, lap, types, valid, rc, direction, ok):
    """The pipeline's chain from ridge points to wrinkles, on known crests."""
    mask = jnp.zeros(SHAPE, bool).at[rc[:, 0].astype(jnp.int32), rc[:, 1].astype(jnp.int32)].set(ok)
    pts = select_ridge_points(mask, jnp.ones(SHAPE), rc.shape[0])  # raster order
    ridge_rc = pts.rc.astype(jnp.float32)
    trip = triplets_fn(h, lap, types, valid, ridge_rc, direction, pts.valid)
    xy = jnp.stack([ridge_rc[:, 1] * SPACING[1], ridge_rc[:, 0] * SPACING[0]], -1)
    tangent = jnp.tile(jnp.array([0.0, 1.0], jnp.float32), (rc.shape[0], 1))  # the crests run along y
    groups = group_wrinkles(pts, xy, tangent, SPACING, **GROUPING)
    slot = jnp.clip(groups.label, 0, PARAMS.max_wrinkles - 1)
    u = ((xy - groups.centroid[slot]) * groups.axis[slot]).sum(-1) / groups.u_scale[slot]
    return quantify_wrinkles(trip, groups, u, PARAMS, SPACING)


def test_quantify_wrinkles_measures_and_ranks_raised_cosines_under_jit_vmap():
    cases = [  # two crests per map, the second larger
        [(0.020, 0.006, 0.024), (0.060, 0.012, 0.040)],
        [(0.025, 0.010, 0.030), (0.065, 0.014, 0.036)],
        [(0.022, 0.004, 0.020), (0.060, 0.015, 0.044)],
    ]
    items = [_triplet_inputs(w) for w in cases]
    got = check_jit_vmap(_quantified, items, rtol=1e-4, atol=1e-7)
    length = (ROWS[-1] - ROWS[0]) * SPACING[0]
    for wrinkles_in, (w, trip_w) in zip(cases, got):
        valid = np.asarray(w.valid)
        assert valid.sum() == 2
        vol = np.asarray(w.volume)[valid]
        assert vol[0] > vol[1]  # ranked by volume, largest first
        for slot, (_, H, W) in zip((0, 1), reversed(wrinkles_in)):  # the larger crest first
            assert float(w.height[slot]) == pytest.approx(H / 2, rel=0.02)
            assert float(w.width[slot]) == pytest.approx(W / 2, rel=0.01)
            assert float(w.length[slot]) == pytest.approx(length, rel=0.01)
            assert float(w.volume[slot]) == pytest.approx(length * W / 2 * H / 2, rel=0.03)
            pull = PARAMS.coeff_spring * (arc_length(H, W) - W / 2)
            assert float(w.pull_distance[slot]) == pytest.approx(float(pull), rel=0.03)
            assert abs(float(w.direction[slot])) == pytest.approx(np.pi / 2, abs=1e-3)  # along the rows
            assert int(w.n_triplets[slot]) == len(ROWS)
        assert sorted(set(np.asarray(trip_w).tolist())) == [0, 1]

"""Shape types, majority filter, ridges and wrinkle contours."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import grid
from skimage.filters.rank import majority as sk_majority
from skimage.morphology import footprint_rectangle

from jaxcloth import synthetic
from jaxcloth.geometry import (
    majority_filter,
    ridges,
    shape_types,
    surface_curvatures,
    wrinkle_contours,
)

SP = 0.002


@pytest.mark.parametrize("window", [1, 3, 4, 5, 7, 16])
def test_majority_filter_matches_skimage(rng, window):
    labels = rng.integers(0, 10, (23, 31)).astype(np.uint8)
    got = np.asarray(majority_filter(jnp.asarray(labels), window))
    ref = labels if window == 1 else sk_majority(labels, footprint_rectangle((window, window)))
    np.testing.assert_array_equal(got, ref)


def test_majority_filter_jit_vmap(rng):
    labels = jnp.asarray(rng.integers(0, 10, (3, 19, 22)), jnp.int8)
    f = jax.jit(jax.vmap(lambda x: majority_filter(x, 5)))
    np.testing.assert_array_equal(f(labels), np.stack([majority_filter(x, 5) for x in labels]))


def _wrinkle_map(wrinkles, shape=(160, 200), spacing=SP, **kw):
    return synthetic.wrinkled_surface(shape, spacing, wrinkles, **kw)


def _crest_distance(wr, shape, spacing=SP):
    """Distance (m) of each cell to the crest segment, and the along-crest coordinate."""
    x, y = grid(shape, spacing)
    d = np.array([np.cos(wr.angle), np.sin(wr.angle)])
    px, py = x - wr.center[0], y - wr.center[1]
    along = px * d[0] + py * d[1]
    clipped = np.clip(along, -wr.length / 2, wr.length / 2)
    return np.hypot(px - clipped * d[0], py - clipped * d[1]), along


@pytest.mark.parametrize("angle_deg", [0.0, 30.0, -60.0, 90.0])
def test_ridges_lie_on_the_crest_and_cover_it(angle_deg):
    wr = synthetic.Wrinkle(angle=np.deg2rad(angle_deg), height=0.01, width=0.04, length=0.2)
    shape = (160, 200)
    h = _wrinkle_map([wr], shape)
    curv = surface_curvatures(jnp.asarray(h, jnp.float32), SP)
    r = np.asarray(ridges(curv))
    dist, along = _crest_distance(wr, shape)
    assert r.sum() > 0
    assert np.all(dist[r] <= 1.0 * SP)  # on the crest line (within a pixel)
    # covered: every pixel step along the straight crest has a ridge pixel near it
    mid = np.abs(along[r]) < wr.length / 2 - wr.width
    covered = np.unique(np.floor(along[r][mid] / SP))
    expected = 2 * (wr.length / 2 - wr.width) / SP
    assert covered.size >= 0.9 * expected


def test_flat_and_plane_surfaces_have_no_ridges_or_contours():
    x, y = grid((60, 70), SP)
    inner = (slice(12, -12), slice(12, -12))  # reflecting a sloped plane at the border bends it
    for h in (np.zeros((60, 70)), 0.1 * x + 0.05 * y + 0.3):
        hf = jnp.asarray(h, jnp.float32)
        curv = surface_curvatures(hf, SP)
        assert not bool(ridges(curv)[inner].any())
        assert not bool(wrinkle_contours(hf, SP)[inner].any())
        assert bool(jnp.all(shape_types(curv.k_max, curv.k_min)[inner] == 9))


def test_ridge_threshold_is_a_traced_parameter():
    wr = synthetic.Wrinkle(height=0.005, width=0.05, length=0.2)
    h = jnp.asarray(_wrinkle_map([wr]), jnp.float32)
    curv = surface_curvatures(h, SP)
    counts = jax.vmap(lambda t: ridges(curv, min_k_max=t).sum())(jnp.array([0.5, 1.0, 1e4]))
    assert int(counts[0]) == int(counts[1]) > 0 and int(counts[2]) == 0


def test_contours_sit_at_the_inflection_lines():
    wr = synthetic.Wrinkle(angle=np.deg2rad(20), height=0.01, width=0.05, length=0.24)
    shape = (160, 220)
    h = jnp.asarray(_wrinkle_map([wr], shape), jnp.float32)
    c = np.asarray(wrinkle_contours(h, SP))
    dist, along = _crest_distance(wr, shape)
    straight = c & (np.abs(along) < wr.length / 2 - wr.width)
    assert straight.sum() > 2 * 0.5 * (wr.length - 2 * wr.width) / SP
    # inflection lines of 1 + cos(pi s / width) at s = width / 2 (LoG shifts them a little)
    np.testing.assert_allclose(np.median(dist[straight]), wr.width / 2, atol=1.5 * SP)


def test_contours_window_parameter_and_mask():
    wr = synthetic.Wrinkle(height=0.01, width=0.05, length=0.2)
    h = np.asarray(_wrinkle_map([wr]), np.float32)
    h_nan = h.copy()
    h_nan[:, :20] = np.nan
    c = wrinkle_contours(jnp.asarray(h_nan), SP, window=12)
    assert not bool(c[:, :20].any())
    assert bool(c.any())


def test_shape_types_plane_threshold_and_mask():
    x, y = grid((41, 41), SP)
    h = jnp.asarray(-(0.2 * x**2 + 0.1 * y**2), jnp.float32)  # curvedness ~0.3 1/m
    curv = surface_curvatures(h, SP)
    assert bool(jnp.all(shape_types(curv.k_max, curv.k_min, plane_eps=0.5)[8:-8, 8:-8] == 9))
    t = shape_types(curv.k_max, curv.k_min, plane_eps=0.01)
    assert int(t[20, 20]) == 7  # dome: k ratio 0.5
    valid = jnp.ones((41, 41), bool).at[:5].set(False)
    assert bool(jnp.all(shape_types(curv.k_max, curv.k_min, plane_eps=0.01, valid=valid)[:5] == 9))

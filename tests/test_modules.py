"""The wrinkle modules one by one, three ways each: against a reference (NumPy, SciPy,
scikit-image or a closed form), under ``jax.jit``, and under ``jax.vmap`` over frames."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from jaxcloth import synthetic
from jaxcloth.geometry.hough import hough_split
from jaxcloth.geometry.polyfit import poly_eval, poly_fit
from jaxcloth.geometry.ridge_graph import components, crossing_number, neighbours, select_ridge_points
from jaxcloth.geometry.triplets import cross_section_length

# --------------------------------------------------------------------------- polyfit


def _curve_points(rng, n=80, angle=0.6):
    u = np.sort(rng.uniform(-0.1, 0.1, n))
    v = 0.002 + 0.05 * u - 0.8 * u**2 + 30 * u**3 + 200 * u**5
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([0.3 + c * u - s * v, 0.2 + s * u + c * v], -1)


def test_poly_fit_matches_numpy_polyfit_in_the_pca_frame():
    rng = np.random.default_rng(0)
    a, b = _curve_points(rng, angle=0.6), _curve_points(rng, angle=-1.1)
    xy = np.concatenate([a, b]).astype(np.float32)
    w = np.zeros((2, len(xy)), np.float32)
    w[0, : len(a)] = 1
    w[1, len(a) :] = 1
    fit = jax.jit(poly_fit)(jnp.asarray(xy), jnp.asarray(w))
    c, axis, us, coeffs, u, v, resid = (np.asarray(x) for x in fit)
    for k, pts in enumerate((a, b)):
        # reference: the PCA frame of NumPy's covariance and numpy.polyfit in it
        cen = pts.mean(0)
        evals, evecs = np.linalg.eigh(np.cov((pts - cen).T))
        ax = evecs[:, 1] * np.sign(evecs[0, 1])
        np.testing.assert_allclose(c[k], cen, atol=1e-6)
        assert abs(abs(float(ax @ axis[k])) - 1) < 1e-6
        perp = np.array([-axis[k, 1], axis[k, 0]])
        uu, vv = (pts - cen) @ axis[k] / us[k], (pts - cen) @ perp
        ref = np.polyfit(uu, vv, 5)[::-1]
        np.testing.assert_allclose(
            np.asarray(poly_eval(jnp.asarray(coeffs[k]), jnp.asarray(uu, jnp.float32))),
            np.polyval(ref[::-1], uu),
            atol=2e-6,
        )
    # vmap over frames (each with its own points) equals a loop
    xys = jnp.asarray(np.stack([xy, xy[::-1] + 0.01]))
    ws = jnp.asarray(np.stack([w, w[:, ::-1]]))
    batched = jax.jit(jax.vmap(poly_fit))(xys, ws)
    for i in range(2):
        one = poly_fit(xys[i], ws[i])
        for x, y in zip(batched, one):
            np.testing.assert_allclose(np.asarray(x[i]), np.asarray(y), rtol=1e-4, atol=1e-6)


# --------------------------------------------------------------------------- hough


def _two_lines(a1_deg, a2_deg, n=60, spacing=0.002):
    t = (np.arange(n) - n / 2) * spacing
    lines = [np.stack([np.cos(np.deg2rad(a)) * t, np.sin(np.deg2rad(a)) * t], -1) for a in (a1_deg, a2_deg)]
    return np.concatenate(lines).astype(np.float32) + 0.2, np.repeat([0, 1], n)


@pytest.mark.parametrize("angles", [(10.0, 60.0), (-30.0, 45.0)])
def test_hough_split_separates_two_crossing_lines_like_skimage(angles):
    from skimage.transform import hough_line, hough_line_peaks

    xy, truth = _two_lines(*angles)
    spacing = 0.002
    label = np.zeros(len(xy), np.int32)
    f = jax.jit(lambda p, lab: hough_split(p, lab, 2, spacing, 60, 20.0, 3.0))
    second, ok = (np.asarray(x) for x in f(jnp.asarray(xy), jnp.asarray(label)))
    assert ok[0]
    # each line goes to one side (the crossing point may go either way)
    agree = np.mean(second == truth.astype(bool))
    assert max(agree, 1 - agree) > 0.95
    # reference: scikit-image's two strongest lines have the same directions
    pix = np.round((xy - xy.min(0)) / spacing).astype(int)
    img = np.zeros(pix.max(0)[::-1] + 1, bool)
    img[pix[:, 1], pix[:, 0]] = True
    acc, th, d = hough_line(img, theta=np.linspace(-np.pi / 2, np.pi / 2, 180, endpoint=False))
    _, a, _ = hough_line_peaks(acc, th, d, num_peaks=2, min_angle=20)
    dirs = sorted((np.rad2deg(a) + 90) % 180)  # line direction = normal + 90 deg
    want = sorted(np.asarray(angles) % 180)
    np.testing.assert_allclose(dirs, want, atol=2.0)
    # vmap over frames
    xs = jnp.asarray(np.stack([xy, xy[::-1]]))
    labs = jnp.asarray(np.stack([label, label]))
    b_second, b_ok = jax.vmap(lambda p, lab: hough_split(p, lab, 2, spacing, 60, 20.0, 3.0))(xs, labs)
    np.testing.assert_array_equal(np.asarray(b_second[0]), second)
    np.testing.assert_array_equal(np.asarray(b_second[1]), second[::-1])


# --------------------------------------------------------------------------- ridge graph


def _graph(mask, n):
    pts = select_ridge_points(mask, jnp.ones(mask.shape), n)
    nbr = neighbours(pts)
    return pts, nbr, components(nbr, pts.valid, max_rounds=64), crossing_number(pts, nbr)


def test_ridge_graph_components_and_crossings_match_scipy():
    rng = np.random.default_rng(3)
    masks = [ndimage.binary_opening(rng.random((40, 50)) < 0.6) for _ in range(2)]
    n = 40 * 50
    f = jax.jit(_graph, static_argnums=1)
    for m in masks:
        pts, nbr, lab, cross = (jax.tree.map(np.asarray, x) for x in f(jnp.asarray(m), n))
        ref, n_ref = ndimage.label(m, structure=np.ones((3, 3)))
        assert n_ref >= 3 and m.sum() > 300  # a real test: several components
        img = -np.ones(m.shape, int)
        rc = pts.rc[pts.valid]
        img[rc[:, 0], rc[:, 1]] = lab[pts.valid]
        # the same partition: a one-to-one map between the labels
        pairs = {(a, b) for a, b in zip(img[m], ref[m])}
        assert len(pairs) == len({a for a, _ in pairs}) == len({b for _, b in pairs}) == ref.max()
        # crossing numbers: 0 -> 1 transitions around the 8-ring (the reference's formula)
        ring = [(-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1)]
        p = np.pad(m, 1)
        occ = [p[1 + a : 1 + a + m.shape[0], 1 + b : 1 + b + m.shape[1]] for a, b in ring]
        want = sum((~occ[i]) & occ[(i + 1) % 8] for i in range(8))
        np.testing.assert_array_equal(cross[pts.valid], want[rc[:, 0], rc[:, 1]])
    # vmap over frames equals a loop
    batch = jax.vmap(lambda mm: _graph(mm, n)[2])(jnp.asarray(np.stack(masks)))
    for i, m in enumerate(masks):
        np.testing.assert_array_equal(np.asarray(batch[i]), np.asarray(_graph(jnp.asarray(m), n)[2]))


def test_select_ridge_points_takes_all_in_raster_order_or_the_strongest():
    rng = np.random.default_rng(5)
    strength = rng.random((30, 40)).astype(np.float32)
    for p in (0.02, 0.3):  # fewer ridge pixels than slots; more
        m = rng.random((30, 40)) < p
        pts = jax.tree.map(np.asarray, jax.jit(select_ridge_points, static_argnums=2)(m, strength, 64))
        flat = np.flatnonzero(m)
        if flat.size <= 64:
            want = flat  # all of them, in raster order (np.nonzero)
        else:
            want = np.sort(flat[np.argsort(-strength.ravel()[flat])[:64]])
        got = pts.rc[pts.valid, 0] * 40 + pts.rc[pts.valid, 1]
        np.testing.assert_array_equal(np.sort(got), want)
        assert pts.valid.sum() == min(64, flat.size)
        assert np.all(pts.index.ravel()[got] == np.flatnonzero(pts.valid))


# --------------------------------------------------------------------------- triplets


def test_cross_section_length_is_the_closed_form_arc_length():
    sp = 0.001
    shape = (120, 160)
    wrs = [synthetic.Wrinkle(angle=0.0, height=h, width=0.04, length=0.3) for h in (0.005, 0.012)]
    hs = jnp.asarray(
        np.stack([synthetic.wrinkled_surface(shape, sp, [w], base=0.0) for w in wrs]), jnp.float32
    )
    # from contour to contour straight across the crest (rows, the crest runs along x)
    r0 = (shape[0] - 1) / 2
    a = jnp.asarray([[r0 - 20.0, 80.0]])
    b = jnp.asarray([[r0 + 20.0, 80.0]])
    f = jax.jit(lambda h: cross_section_length(h, a, b, (sp, sp), samples=400))
    got = jax.vmap(f)(hs)
    for i, w in enumerate(wrs):
        want = synthetic.excess_length(w) + w.width
        np.testing.assert_allclose(float(got[i, 0]), want, rtol=2e-4)
        np.testing.assert_allclose(
            float(cross_section_length(hs[i], a, b, (sp, sp), samples=400)[0]), want, rtol=2e-4
        )

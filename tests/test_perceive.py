"""The high-level perception: wrinkles, triplets, pull distance, halting, grasp candidates."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate

from jaxcloth import synthetic
from jaxcloth.geometry import DepthFrame, PerceptionParams, perceive, perceive_batch
from jaxcloth.geometry.grasp_candidates import central_point_filter, local_normals

SP = 0.002
SHAPE = (180, 240)
GARMENT = (0.42, 0.32)
PARAMS = PerceptionParams()


def _frame(wrinkles, shape=SHAPE, garment=GARMENT, **kw):
    z = synthetic.wrinkled_surface(shape, SP, wrinkles, garment=garment, **kw)
    return synthetic.top_down_frame(z, SP), z


def _found(features):
    w = features.wrinkles
    idx = np.nonzero(np.asarray(w.valid))[0]
    return [
        dict(
            angle=float(w.direction[i]),
            length=float(w.length[i]),
            width=float(w.width[i]),
            height=float(w.height[i]),
            pull=float(w.pull_distance[i]),
        )
        for i in idx
    ]


def _angle_diff_deg(a, b):
    d = (a - b) % np.pi
    return math.degrees(min(d, np.pi - d))


def _match(found, truth):
    """Pair each true wrinkle with the found one closest in direction and position."""
    pairs = []
    for t in truth:
        best = min(found, key=lambda f: _angle_diff_deg(f["angle"], t.angle))
        pairs.append((t, best))
    return pairs


def _check(found, truth, *, tol=0.10, angle_tol=3.0, check_size=True):
    assert len(found) == len(truth), (len(found), [round(math.degrees(f["angle"]), 1) for f in found])
    for t, f in _match(found, truth):
        assert _angle_diff_deg(f["angle"], t.angle) <= angle_tol
        assert f["length"] == pytest.approx(t.length, rel=tol)
        if check_size:
            assert f["height"] == pytest.approx(t.height, rel=tol)
            assert f["width"] == pytest.approx(t.width, rel=tol)


@pytest.mark.parametrize("angle_deg", [-60.0, 0.0, 30.0, 75.0])
def test_single_wrinkle(angle_deg):
    wr = synthetic.Wrinkle(angle=np.deg2rad(angle_deg), height=0.01, width=0.04, length=0.2)
    f = perceive(_frame([wr])[0], PARAMS)
    _check(_found(f), [wr])
    assert not bool(f.halt)


def test_several_wrinkles():
    truth = [
        synthetic.Wrinkle(center=(-0.11, -0.07), angle=0.2, height=0.008, width=0.03, length=0.14),
        synthetic.Wrinkle(center=(0.1, 0.04), angle=1.2, height=0.015, width=0.05, length=0.18),
        synthetic.Wrinkle(center=(-0.09, 0.09), angle=-0.6, height=0.005, width=0.025, length=0.12),
    ]
    f = perceive(_frame(truth)[0], PARAMS)
    found = _found(f)
    _check(found, truth)
    vols = [x["length"] * x["width"] * x["height"] for x in found]
    assert vols == sorted(vols, reverse=True)  # sorted by volume, largest first


@pytest.mark.parametrize("cross_deg", [30.0, 45.0, 60.0, 90.0])
def test_crossing_wrinkles_are_split_into_two(cross_deg):
    truth = [
        synthetic.Wrinkle(angle=0.0, height=0.01, width=0.04, length=0.3),
        synthetic.Wrinkle(angle=np.deg2rad(cross_deg), height=0.01, width=0.04, length=0.3),
    ]
    f = perceive(_frame(truth, shape=(200, 260), garment=(0.5, 0.38))[0], PARAMS)
    _check(_found(f), truth)


@pytest.mark.parametrize(
    "first_deg, cross_deg, offset, widths",
    [
        (12.0, -33.0, (0.03, -0.02), (0.04, 0.04)),
        (-20.0, 38.0, (-0.04, 0.01), (0.035, 0.045)),
        (-80.0, -30.0, (0.02, 0.02), (0.045, 0.03)),
        (65.0, 45.0, (0.014, 0.017), (0.038, 0.048)),
    ],
)
def test_crossing_off_centre_and_unequal_widths(first_deg, cross_deg, offset, widths):
    # the crests meet away from both centres; where two crests bend into each other the ridge
    # pixels form two rounded V's (no junction): corners cut them and the halves are re-linked
    truth = [
        synthetic.Wrinkle(angle=np.deg2rad(first_deg), height=0.01, width=widths[0], length=0.3),
        synthetic.Wrinkle(
            center=offset, angle=np.deg2rad(first_deg + cross_deg), height=0.01, width=widths[1], length=0.26
        ),
    ]
    f = perceive(_frame(truth, shape=(200, 260), garment=(0.5, 0.38))[0], PARAMS)
    _check(_found(f), truth)


@pytest.mark.parametrize("cross_deg", [-33.0, 30.0, 75.0])
def test_lower_wrinkle_crossing_under_a_higher_one_stays_one(cross_deg):
    # the higher wrinkle hides the lower one's crest over its width: the two visible parts are
    # re-linked because the surface over the gap stays above the lower crest
    truth = [
        synthetic.Wrinkle(angle=np.deg2rad(12.0), height=0.012, width=0.045, length=0.3),
        synthetic.Wrinkle(
            center=(0.03, -0.02), angle=np.deg2rad(12.0 + cross_deg), height=0.007, width=0.03, length=0.24
        ),
    ]
    f = perceive(_frame(truth, shape=(200, 260), garment=(0.5, 0.38))[0], PARAMS)
    _check(_found(f), truth)


def test_bridge_distance_zero_keeps_the_plain_relink():
    # bridge_distance = 0 turns bridging off; the halves of a 30° crossing are still re-linked
    truth = [
        synthetic.Wrinkle(angle=0.0, height=0.01, width=0.04, length=0.3),
        synthetic.Wrinkle(angle=np.deg2rad(30.0), height=0.01, width=0.04, length=0.3),
    ]
    f = perceive(_frame(truth, shape=(200, 260), garment=(0.5, 0.38))[0], PARAMS.replace(bridge_distance=0.0))
    _check(_found(f), truth)


def test_collinear_wrinkles_apart_on_flat_cloth_stay_two():
    truth = [
        synthetic.Wrinkle(center=(-0.11, 0.0), angle=0.1, height=0.01, width=0.04, length=0.14),
        synthetic.Wrinkle(center=(0.11, 0.022), angle=0.1, height=0.01, width=0.04, length=0.14),
    ]
    f = perceive(_frame(truth, shape=(200, 260), garment=(0.5, 0.38))[0], PARAMS)
    found = _found(f)
    assert len(found) == 2
    for w in found:
        assert w["length"] == pytest.approx(0.14, rel=0.1)


def test_random_crossings():
    # seeded random crossings: any first angle, crossing 30–90° either way, centres apart,
    # unequal widths, equal heights
    rng = np.random.default_rng(7)
    for _ in range(16):
        a0 = rng.uniform(-90.0, 90.0)
        cross = rng.uniform(30.0, 90.0) * rng.choice([-1.0, 1.0])
        height = rng.uniform(0.008, 0.012)
        w1, w2 = rng.uniform(0.03, 0.05, 2)
        truth = [
            synthetic.Wrinkle(angle=np.deg2rad(a0), height=height, width=w1, length=0.3),
            synthetic.Wrinkle(
                center=tuple(rng.uniform(-0.04, 0.04, 2)),
                angle=np.deg2rad(a0 + cross),
                height=height,
                width=w2,
                length=0.26,
            ),
        ]
        f = perceive(_frame(truth, shape=(200, 260), garment=(0.5, 0.38))[0], PARAMS)
        _check(_found(f), truth)


def test_flat_garment_has_no_wrinkle_and_halts():
    f = perceive(_frame([])[0], PARAMS)
    assert not bool(np.any(np.asarray(f.wrinkles.valid)))
    assert bool(f.halt)


def test_pull_distance_matches_arc_length_minus_chord():
    wr = synthetic.Wrinkle(angle=0.4, height=0.012, width=0.05, length=0.22)
    f = perceive(_frame([wr])[0], PARAMS)
    (w,) = _found(f)
    # profile z(s) = H (1 + cos(pi s / W)) between its inflection points s = ±W/2
    a = wr.height * np.pi / wr.width
    arc, _ = integrate.quad(
        lambda s: math.sqrt(1 + (a * math.sin(math.pi * s / wr.width)) ** 2), -wr.width / 2, wr.width / 2
    )
    expected = (arc - wr.width) * 1.10
    assert w["pull"] == pytest.approx(expected, rel=0.05)
    # Coeff_spring scales it, halting follows the threshold
    g = perceive(_frame([wr])[0], PARAMS.replace(coeff_spring=2.2, halt_distance=1.0))
    assert float(g.wrinkles.pull_distance[0]) == pytest.approx(2 * w["pull"], rel=1e-4)
    assert bool(g.halt)


@pytest.mark.parametrize("seed", [0, 1])
def test_geodesic_sigma_removes_the_noise_from_the_pull(seed):
    """White depth noise (1 mm on a 2 mm grid) lengthens the raw geodesic; on the height smoothed
    at ``geodesic_sigma`` = 1.5 mm the pull is the closed-form one again."""
    wr = synthetic.Wrinkle(angle=0.4, height=0.012, width=0.05, length=0.22)
    a = wr.height * np.pi / wr.width
    arc, _ = integrate.quad(
        lambda s: math.sqrt(1 + (a * math.sin(math.pi * s / wr.width)) ** 2), -wr.width / 2, wr.width / 2
    )
    expected = (arc - wr.width) * 1.10
    z = synthetic.wrinkled_surface(SHAPE, SP, [wr], garment=GARMENT)
    z = z + np.random.default_rng(seed).normal(0.0, 0.001, z.shape) * (z > 0)
    frame = synthetic.top_down_frame(z, SP)
    params = PARAMS.replace(sigma=0.008)
    (raw,) = _found(perceive(frame, params))
    (smooth,) = _found(perceive(frame, params.replace(geodesic_sigma=0.0015)))
    assert raw["pull"] > 1.1 * expected
    assert smooth["pull"] == pytest.approx(expected, rel=0.05)
    assert smooth["height"] == pytest.approx(raw["height"], rel=1e-6)  # the 3-D points keep the height


@pytest.mark.parametrize("bad", [-0.001, float("nan"), 0.5])
@pytest.mark.parametrize("name", ["geodesic_sigma", "crest_climb"])
def test_static_lengths_out_of_range_are_refused(name, bad):
    with pytest.raises(ValueError, match=name):
        perceive(_frame([])[0], PARAMS.replace(**{name: bad}))


def test_geodesic_matches_scikit_fmm():
    import skfmm

    wr = synthetic.Wrinkle(angle=0.0, height=0.012, width=0.05, length=0.25)
    frame, z = _frame([wr])
    f = perceive(frame, PARAMS)
    t = f.triplets
    ok = np.nonzero(np.asarray(t.valid))[0]
    rows = np.asarray(t.ridge[ok, 0])
    j = ok[np.argmin(np.abs(np.asarray(t.ridge[ok, 1]) - SHAPE[1] / 2) + 100 * (rows < 0))]  # mid-crest
    left, right = np.asarray(t.left[j]), np.asarray(t.right[j])
    h = np.asarray(f.height_map.height, np.float64)
    gy, gx = np.gradient(h, SP)
    speed = 1.0 / np.sqrt(1 + gx**2 + gy**2)
    r, c = np.mgrid[0 : h.shape[0], 0 : h.shape[1]].astype(float)
    r0 = 1.5
    phi = np.hypot(r - left[0], c - left[1]) - r0
    tt = skfmm.travel_time(phi, speed, dx=SP, order=2)
    # bilinear read at the right contour point, plus the start radius crossed at the source's slope
    from scipy.ndimage import map_coordinates

    t_right = float(map_coordinates(tt, [[right[0]], [right[1]]], order=1)[0])
    w_src = float(map_coordinates(1 / speed, [[left[0]], [left[1]]], order=1)[0])
    fmm = t_right + r0 * SP * w_src
    assert float(t.geodesic[j]) == pytest.approx(fmm, rel=0.02)


# --------------------------------------------------------------------------- grasp candidates


def test_mahalanobis_filter_removes_outliers_and_keeps_the_cluster():
    cluster = np.array([(r, c) for r in range(40, 60) for c in range(40, 60)])
    outliers = np.array([(5, 5), (100, 10), (10, 110), (65, 50)])  # the last one 6 px off the cluster
    rc = jnp.asarray(np.concatenate([cluster, outliers]), jnp.int32)
    valid = jnp.ones(len(rc), bool)
    keep, dist, _ = central_point_filter(rc, valid, (128, 128), window=32, threshold=0.5)
    keep = np.asarray(keep)
    assert not keep[len(cluster) :].any()
    centre = np.nonzero((cluster[:, 0] == 50) & (cluster[:, 1] == 50))[0][0]
    assert keep[centre]
    # 0.5 standard deviations keeps the cluster's central points (the paper's "central point
    # evaluation"); a looser threshold keeps most of it
    kept = cluster[keep[: len(cluster)]]
    assert np.all(np.abs(kept - 49.5) <= 6)
    loose = np.asarray(central_point_filter(rc, valid, (128, 128), window=32, threshold=2.0)[0])
    assert loose[: len(cluster)].mean() > 0.8 and not loose[len(cluster) :].any()
    # the threshold is a traced parameter: a huge one keeps every point with neighbours
    keep_all = np.asarray(central_point_filter(rc, valid, (128, 128), window=32, threshold=1e6)[0])
    assert keep_all[: len(cluster)].all() and not keep_all[len(cluster) : -1].any()


def test_grasp_normal_on_a_tilted_plane():
    from jaxcloth.geometry import height_map

    slope = np.tan(np.deg2rad(20.0))
    x, _ = synthetic.grid_coordinates((80, 100), SP)
    z = 0.05 + slope * x  # tilted 20° about the world y axis
    frame = synthetic.top_down_frame(z, SP)
    hm = height_map(frame, plane=jnp.array([0.0, 0.0, 1.0, 0.0]))
    rc = jnp.asarray([[40, 50], [20, 30], [60, 70]], jnp.int32)
    n = np.asarray(local_normals(hm.height, rc, hm.to_world, hm.normal, window=7))
    expected = np.array([-slope, 0.0, 1.0]) / math.hypot(slope, 1.0)
    ang = np.degrees(np.arccos(np.clip(n @ expected, -1, 1)))
    assert np.all(ang < 2.0)


def test_grasp_candidates_and_rankings():
    truth = [
        synthetic.Wrinkle(center=(-0.08, 0.0), angle=0.3, height=0.015, width=0.04, length=0.16),
        synthetic.Wrinkle(center=(0.1, 0.02), angle=-1.0, height=0.006, width=0.04, length=0.14),
    ]
    f = perceive(_frame(truth)[0], PARAMS)
    g = f.grasp
    n = int(g.n_valid)
    assert n > 0
    valid = np.asarray(g.valid)
    hgt = np.asarray(g.height)[np.asarray(g.by_height)[:n]]
    flat = np.asarray(g.flatness)[np.asarray(g.by_flatness)[:n]]
    assert np.all(np.diff(hgt) <= 1e-9) and np.all(np.diff(flat) <= 1e-9)
    assert valid[np.asarray(g.by_height)[:n]].all()
    nz = np.asarray(g.normal)[valid][:, 2]
    assert np.all(nz > 0)  # towards the camera (world +z)
    # the highest candidate is on the taller wrinkle's crest
    top = np.asarray(g.point)[int(g.by_height[0])]
    assert top[2] == pytest.approx(2 * 0.015 + 0.002, abs=2e-3)


# --------------------------------------------------------------------------- jit, vmap, sweeps, grad

SMALL = PerceptionParams(
    spacing=SP, plane=(0.0, 0.0, 1.0, 0.0), max_triplets=256, max_wrinkles=8, max_segments=24
)


def _small_frames():
    out = []
    for a in (0.2, -0.9):
        wr = synthetic.Wrinkle(angle=a, height=0.01, width=0.03, length=0.1)
        out.append(_frame([wr], shape=(72, 96), garment=(0.17, 0.13))[0])
    return out


@pytest.mark.slow  # ~2 min: the eager hierarchy runs op by op
def test_jit_equals_eager():
    frame = _small_frames()[0]
    a = perceive(frame, SMALL)
    with jax.disable_jit():
        b = perceive(frame, SMALL)
    # (ridge points of equal strength may come in another order: compare triplets as sets)
    for x, y in (
        (a.wrinkles.volume, b.wrinkles.volume),
        (a.wrinkles.length, b.wrinkles.length),
        (np.sort(a.triplets.height), np.sort(b.triplets.height)),
        (a.max_pull, b.max_pull),
    ):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=2e-4, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(a.ridges), np.asarray(b.ridges))


def test_vmap_over_frames_equals_a_loop():
    frames = _small_frames()
    batch = jax.tree.map(lambda *x: jnp.stack(x), *frames)
    fb = perceive_batch(batch, SMALL)
    for i, fr in enumerate(frames):
        fi = perceive(fr, SMALL)
        np.testing.assert_allclose(
            np.asarray(fb.wrinkles.volume[i]), np.asarray(fi.wrinkles.volume), rtol=2e-4, atol=1e-9
        )
        np.testing.assert_array_equal(np.asarray(fb.wrinkles.valid[i]), np.asarray(fi.wrinkles.valid))
        assert bool(fb.halt[i]) == bool(fi.halt)
    # a masked-out frame is skipped (all zeros); the others come out as without the mask
    assert np.asarray(fb.wrinkles.valid).any(axis=1).all()
    fm = perceive_batch(batch, SMALL, active=np.array([False, True]))
    assert not np.asarray(fm.wrinkles.valid[0]).any() and not bool(fm.halt[0])
    assert float(np.abs(np.asarray(fm.k_max[0])).max()) == 0.0
    for a, b in zip(jax.tree.leaves(fm), jax.tree.leaves(fb)):
        np.testing.assert_array_equal(np.asarray(a)[1], np.asarray(b)[1])
    with pytest.raises(ValueError, match="active must have shape"):
        perceive_batch(batch, SMALL, active=np.ones(3, bool))
    with pytest.raises(ValueError, match="active must be bool"):
        perceive_batch(batch, SMALL, active=np.ones(2, int))


def test_per_frame_parameters_in_one_batch_equal_separate_calls():
    frames = _small_frames()
    batch = jax.tree.map(lambda *x: jnp.stack(x), *frames)
    values = [0.9, 1.5][: len(frames)] + [1.1] * (len(frames) - 2)
    params = PerceptionParams.sweep(SMALL, coeff_spring=values)
    fb = perceive_batch(batch, params, per_frame=True)
    for i, fr in enumerate(frames):
        fi = perceive(fr, SMALL.replace(coeff_spring=values[i]))
        np.testing.assert_allclose(
            np.asarray(fb.wrinkles.pull_distance[i]),
            np.asarray(fi.wrinkles.pull_distance),
            rtol=2e-4,
            atol=1e-9,
        )
    with pytest.raises(ValueError, match="per_frame"):
        perceive_batch(batch, PerceptionParams.sweep(SMALL, coeff_spring=values + [1.0]), per_frame=True)


# ~50 s; the per-frame parameter batch (the sweeps' path) stays in the default run
@pytest.mark.slow
def test_vmapped_parameter_sweep_equals_separate_calls():
    frame = _small_frames()[0]
    values = [0.9, 1.1, 1.5]
    sweep = PerceptionParams.sweep(SMALL, coeff_spring=values, mahalanobis_threshold=[0.3, 0.5, 2.0])
    out = jax.vmap(perceive, in_axes=(None, 0))(frame, sweep)
    for i, (cs, mt) in enumerate(zip(values, [0.3, 0.5, 2.0])):
        single = perceive(frame, SMALL.replace(coeff_spring=cs, mahalanobis_threshold=mt))
        np.testing.assert_allclose(
            np.asarray(out.wrinkles.pull_distance[i]), np.asarray(single.wrinkles.pull_distance), rtol=1e-5
        )
        assert int(out.grasp.n_valid[i]) == int(single.grasp.n_valid)
    with pytest.raises(ValueError, match="not array leaves"):
        PerceptionParams.sweep(SMALL, max_wrinkles=[1, 2])


@pytest.mark.slow  # ~1.5 min; the curvature gradients' check stays in the default run
def test_gradients_of_volume_and_pull_match_finite_differences():
    frame = _small_frames()[0]
    d0 = jnp.asarray(frame.depth)
    base = 1.0 - d0  # the height field (camera 1 m above the table)
    shape_dir = -(base - 0.002) * (base > 0.0021)
    v = shape_dir / jnp.max(jnp.abs(shape_dir))

    def as_frame(d):
        return DepthFrame(d, frame.valid, frame.K, frame.T_world_cam)

    def total_volume(d):
        f = perceive(as_frame(d), SMALL)
        return jnp.sum(jnp.where(f.wrinkles.valid, f.wrinkles.volume, 0.0))

    def largest_pull(d):
        return perceive(as_frame(d), SMALL).max_pull

    for fn in (total_volume, largest_pull):
        g = jax.grad(fn)(d0)
        assert bool(jnp.all(jnp.isfinite(g)))
        eps = 2e-4
        fd = (fn(d0 + eps * v) - fn(d0 - eps * v)) / (2 * eps)
        assert float(jnp.sum(g * v)) == pytest.approx(float(fd), rel=0.02)


@pytest.mark.parametrize("angle_deg", [0.0, pytest.param(35.0, marks=pytest.mark.slow)])  # 35 deg: ~1.5 min
def test_wrinkle_with_its_far_flank_occluded_is_measured(angle_deg):
    """A band of missing depth along one flank, over its contour (an occlusion shadow, as an
    oblique camera sees behind a steep wrinkle): the triplet searches cross the gap on the filled
    height, and the wrinkle is measured as without the gap; with the strict test (no gap
    allowed) it gives no triplet."""
    wr = synthetic.Wrinkle(angle=np.deg2rad(angle_deg), height=0.01, width=0.04, length=0.2)
    frame, _ = _frame([wr])
    x, y = synthetic.grid_coordinates(SHAPE, SP)
    d = np.array([math.cos(wr.angle), math.sin(wr.angle)])
    s = (x - wr.center[0]) * -d[1] + (y - wr.center[1]) * d[0]  # signed distance from the crest
    shadow = (s > 0.35 * wr.width) & (s < 0.65 * wr.width)  # 12 mm over the contour at s = W/2
    holed = dataclasses.replace(frame, valid=frame.valid & jnp.asarray(~shadow))
    ref = _found(perceive(frame, PARAMS))
    (w,) = _found(perceive(holed, PARAMS))
    assert w["height"] == pytest.approx(ref[0]["height"], rel=0.05)
    assert w["width"] == pytest.approx(ref[0]["width"], rel=0.05)
    assert w["pull"] == pytest.approx(ref[0]["pull"], rel=0.10)
    assert not _found(perceive(holed, PARAMS.replace(occlusion_gap=0.0)))

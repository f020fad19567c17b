"""The stereo matcher, triangulation, calibration and segmentation (jaxcloth.stereo)."""

from __future__ import annotations

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcloth.stereo import (
    MatchParams,
    StereoCalibration,
    TableModel,
    calibrate_camera,
    chessboard_points,
    depth_from_disparity,
    find_chessboard,
    hand_eye,
    match,
    points_from_disparity,
    segment,
    triangulate,
)

H, W = 192, 256


def _texture(seed, shape=(H + 64, W + 128), sigma=1.2):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.uniform(0, 255, shape).astype(np.float32), (0, 0), sigma)


def _pair(dfun, dy=0.0, seed=0):
    """A pair with a known disparity field: left(x, y) = right(x − d, y − dy)."""
    tex = _texture(seed)
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    left = cv2.remap(tex, xs + 64, ys + 32, cv2.INTER_CUBIC)
    # right(u, v) = tex at the left x whose x − d(x) = u (fixed point), and y + dy
    x = xs.copy()
    for _ in range(40):
        x = xs + dfun(x, ys)
    right = cv2.remap(tex, (x + 64).astype(np.float32), (ys + 32 + dy).astype(np.float32), cv2.INTER_CUBIC)
    return left, right, dfun(xs, ys)


FIELDS = {
    "constant": (lambda x, y: 12.3 + 0 * x, 0.0),
    "slanted plane": (lambda x, y: 8.0 + 0.03 * x + 0.02 * y, 0.0),
    "sinusoid": (lambda x, y: 10.0 + 2.0 * np.sin(2 * np.pi * y / 80.0), 0.0),
    "vertical shift": (lambda x, y: 12.3 + 0 * x, 1.4),
}


@pytest.mark.parametrize("cost", ["census", "zncc"])
@pytest.mark.parametrize("name", list(FIELDS))
def test_known_disparity_fields_are_recovered_to_a_quarter_pixel(name, cost):
    f, dy = FIELDS[name]
    left, right, d = _pair(f, dy)
    p = MatchParams(
        max_disparity=32,
        levels=3,
        max_vertical=3 if dy else 0,
        cost=cost,
    )
    r = match(left, right, p)
    v = np.asarray(r.valid)
    assert v.mean() > 0.75
    err = np.abs(np.asarray(r.dx) - d)[v]
    assert err.mean() < 0.25, err.mean()
    assert np.median(err) < 0.2
    assert np.abs(np.asarray(r.dy)[v] - dy).mean() < 0.25
    field = np.asarray(r.field)
    assert field.shape == (H, W, 2) and field.dtype == np.float32
    assert np.all(np.isnan(field[~v])) and np.all(np.isfinite(field[v]))


def _sgm_reference(C, base, P1, P2):
    """Four-path SGM by loops: C (K, H, W) costs of the absolute disparities base + k."""
    K, H, W = C.shape
    total = np.zeros_like(C, dtype=np.float64)
    for dy, dx in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        L = np.zeros_like(total)
        ys = range(H) if dy >= 0 else range(H - 1, -1, -1)
        xs = range(W) if dx >= 0 else range(W - 1, -1, -1)
        for y in ys:
            for x in xs:
                py, px = y - dy, x - dx
                if not (0 <= py < H and 0 <= px < W):
                    L[:, y, x] = C[:, y, x]
                    continue
                prev = L[:, py, px]
                step = np.abs((base[y, x] + np.arange(K))[:, None] - (base[py, px] + np.arange(K))[None, :])
                pen = np.where(step == 0, 0.0, np.where(step == 1, P1, P2))
                L[:, y, x] = C[:, y, x] + np.min(prev[None, :] + pen, 1) - prev.min()
        total += L
    return total


def _stepped_base(rng, shape):
    """A smooth base of candidate disparities with steps of every size, up to far beyond the
    candidate window."""
    steps = np.where(rng.random(shape) < 0.15, 9, 0)
    return (np.cumsum(rng.integers(-1, 2, shape), 1) + steps).astype(np.int32)


@pytest.mark.parametrize("K", [1, 3, 5])
@pytest.mark.parametrize("shape", [(9, 11), (12, 7)])  # wide and tall: row and column paths differ in length
def test_sgm_on_residual_candidates_equals_loops_over_absolute_disparities(K, shape):
    from jaxcloth.stereo.sgm import sgm as _sgm

    rng = np.random.default_rng(K)
    C = rng.uniform(0, 20, (K, *shape)).astype(np.float32)
    base = _stepped_base(rng, shape)
    got = np.asarray(_sgm(jnp.asarray(C), jnp.asarray(base), 1.5, 9.0, shifted=True))
    np.testing.assert_allclose(got, _sgm_reference(C, base, 1.5, 9.0), rtol=1e-5, atol=1e-4)
    const = np.full_like(base, 4)
    got = np.asarray(_sgm(jnp.asarray(C), jnp.asarray(const), 1.5, 9.0, shifted=False))
    np.testing.assert_allclose(got, _sgm_reference(C, const, 1.5, 9.0), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("shifted", [True, False])
def test_int16_sgm_of_census_costs_equals_loops_over_absolute_disparities(shifted):
    """Census costs are box means of bit counts: int16 paths at scale 90 are exact."""
    from jaxcloth.stereo.sgm import int16_scale as _int16_scale
    from jaxcloth.stereo.sgm import sgm as _sgm

    p = MatchParams()  # window 7 (48 bits), aggregate 3, P1 1.1, P2 13
    assert _int16_scale(p) == 90
    rng = np.random.default_rng(7)
    K, shape = (3, (10, 13)) if shifted else (9, (13, 10))
    # the costs of a 3 x 3 box over 48-bit Hamming distances, including the 'outside' cost 48
    C = (rng.integers(0, 48 * 9 + 1, (K, *shape)) / 9.0).astype(np.float32)
    base = _stepped_base(rng, shape) if shifted else np.full(shape, 4, np.int32)
    got = np.asarray(_sgm(jnp.asarray(C), jnp.asarray(base), 1.1, 13.0, shifted=shifted, scale=90))
    np.testing.assert_allclose(got, _sgm_reference(C.astype(np.float64), base, 1.1, 13.0), rtol=0, atol=1e-3)
    # the largest costs with every step a discontinuity stay inside int16
    worst = np.full((K, *shape), 48.0, np.float32)
    far = np.cumsum(np.full(shape, 9), 1).astype(np.int32) if shifted else base
    got = np.asarray(_sgm(jnp.asarray(worst), jnp.asarray(far), 1.1, 13.0, shifted=shifted, scale=90))
    np.testing.assert_allclose(got, _sgm_reference(worst.astype(np.float64), far, 1.1, 13.0), atol=1e-3)


def test_int16_scale_is_used_only_where_exact_and_in_range():
    from jaxcloth.stereo.sgm import int16_scale as _int16_scale

    assert _int16_scale(MatchParams(P1=1.0, P2=12.0)) == 9
    assert _int16_scale(MatchParams(aggregate=1, P1=1.5, P2=10.0)) == 2
    assert _int16_scale(MatchParams(window=9)) is None  # 80 bits: the sum could reach 2^15
    assert _int16_scale(MatchParams(P1=1.0 / 7.0)) is None  # no scale makes P1 an integer
    assert _int16_scale(MatchParams(cost="zncc")) is None  # real-valued costs


@pytest.mark.parametrize("shape", [(12, 14), (13, 11)])
def test_pyramid_level_is_the_binomial_blur_at_the_even_pixels(shape):
    from scipy import ndimage

    from jaxcloth.stereo.pyramid import BINOMIAL as _BINOMIAL
    from jaxcloth.stereo.pyramid import pyramid_down as _down

    img = np.random.default_rng(2).uniform(0, 255, shape).astype(np.float32)
    rows = ndimage.correlate1d(img, _BINOMIAL, 0, mode="nearest")
    blur = ndimage.correlate1d(rows, _BINOMIAL, 1, mode="nearest")
    np.testing.assert_allclose(np.asarray(_down(jnp.asarray(img))), blur[::2, ::2], rtol=1e-6, atol=1e-4)


def test_census_costs_are_hamming_distances_of_the_windows():
    from jaxcloth.stereo.costs import census_transform as _census

    rng = np.random.default_rng(0)
    img = rng.integers(0, 6, (12, 14)).astype(np.float32)  # ties: equal is not darker
    codes = np.asarray(_census(jnp.asarray(img), 7))
    assert codes.shape == (2, 12, 14) and codes.dtype == np.uint32
    pad = np.pad(img, 3, mode="edge")
    for y, x in ((0, 0), (5, 7), (11, 13)):
        bits = [pad[y + i, x + j] < img[y, x] for i in range(7) for j in range(7) if (i, j) != (3, 3)]
        want = [sum(int(b) << k for k, b in enumerate(bits[w * 32 : (w + 1) * 32])) for w in range(2)]
        assert [int(c) for c in codes[:, y, x]] == want


def test_census_candidate_costs_match_a_direct_count_and_mask_the_outside():
    from jaxcloth.stereo import MatchParams
    from jaxcloth.stereo.costs import census_transform as _census
    from jaxcloth.stereo.costs import cost_model as _cost_model

    rng = np.random.default_rng(1)
    left, right = (rng.uniform(0, 9, (10, 13)).astype(np.float32) for _ in range(2))
    bx = rng.integers(-6, 6, (10, 13)).astype(np.int32)  # some beyond either side of the image
    by = rng.integers(-1, 2, (10, 13)).astype(np.int32)
    for window in (5, 7):
        p = MatchParams(window=window, aggregate=1)
        got = np.asarray(_cost_model(jnp.asarray(left), jnp.asarray(right), p).candidates(bx, by, 3))
        cl, cr = (np.asarray(_census(jnp.asarray(i), window)) for i in (left, right))
        for k in range(3):
            for y in range(10):
                for x in range(13):
                    xr, yr = x - bx[y, x] - k, y - by[y, x]
                    if 0 <= xr < 13 and 0 <= yr < 10:
                        want = sum(
                            bin(int(a) ^ int(b)).count("1") for a, b in zip(cl[:, y, x], cr[:, yr, xr])
                        )
                    else:
                        want = window * window - 1  # outside the right image
                    assert got[k, y, x] == want


def test_gathered_runs_are_the_clipped_pixels_of_each_candidate():
    from jaxcloth.stereo.costs import gather_run as _gather_run

    rng = np.random.default_rng(4)
    img = rng.uniform(0, 1, (2, 9, 11)).astype(np.float32)
    bx = rng.integers(-14, 14, (9, 11)).astype(np.int32)
    by = rng.integers(-3, 4, (9, 11)).astype(np.int32)
    for n in (1, 3, 4):
        g, inb = (np.asarray(a) for a in _gather_run(jnp.asarray(img), bx, by, n))
        assert g.shape == (2, 9, 11, n) and inb.shape == (9, 11, n)
        ys, xs = np.mgrid[:9, :11]
        for k in range(n):
            cx, cy = xs - bx - k, ys - by
            # every value (inside or not) is the clipped pixel: the ZNCC box sums read them all
            np.testing.assert_array_equal(g[..., k], img[:, np.clip(cy, 0, 8), np.clip(cx, 0, 10)])
            np.testing.assert_array_equal(inb[..., k], (cx >= 0) & (cx < 11) & (cy >= 0) & (cy < 9))


@pytest.mark.parametrize("size", [3, 5])
def test_median_filter_equals_scipy(size):
    import scipy.ndimage as ndi

    from jaxcloth.stereo.pyramid import median_filter as _median

    rng = np.random.default_rng(size)
    for shape in ((40, 53), (6, 5), (1, 9)):
        for x in (rng.integers(0, 5, shape), rng.normal(0, 3, shape)):  # with ties, without
            x = x.astype(np.float32)
            got = np.asarray(_median(jnp.asarray(x), size))
            np.testing.assert_array_equal(got, ndi.median_filter(x, size, mode="nearest"))


def test_compute_once_is_a_barrier_for_integer_only_inputs():
    from jaxcloth.xla_fusion import compute_once

    args = jnp.ones(4, jnp.uint32), jnp.ones(4, jnp.uint32)
    hlo = jax.jit(compute_once(lambda a, b: a ^ b)).lower(*args).as_text()
    assert "stablehlo.case" in hlo or "stablehlo.if" in hlo  # a conditional: XLA cannot fuse across it


def test_left_right_check_rejects_an_occluded_band():
    # a foreground strip (d = 20) over a background (d = 8): the 12 px of background just left
    # of the strip (left x in 98..110) map behind the strip in the right view
    def f(x, y):
        return np.where((x > 110) & (x < 170), 20.0, 8.0)

    tex_bg, tex_fg = _texture(1), _texture(2)
    xs, ys = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    fg = (xs > 110) & (xs < 170)
    left = np.where(
        fg,
        cv2.remap(tex_fg, xs + 64, ys + 32, cv2.INTER_CUBIC),
        cv2.remap(tex_bg, xs + 64, ys + 32, cv2.INTER_CUBIC),
    )
    # right image: background shifted by 8, foreground strip by 20 (drawn on top)
    right_bg = cv2.remap(tex_bg, xs + 64 + 8, ys + 32, cv2.INTER_CUBIC)
    right_fg = cv2.remap(tex_fg, xs + 64 + 20, ys + 32, cv2.INTER_CUBIC)
    fg_r = (xs + 20 > 110) & (xs + 20 < 170)
    right = np.where(fg_r, right_fg, right_bg)
    d = f(xs, ys)
    occluded = (xs > 99) & (xs < 110)  # background hidden behind the strip in the right view
    r = match(left, right, MatchParams(max_disparity=32, levels=3))
    v = np.asarray(r.valid)
    band = occluded
    assert v[band].mean() < 0.3, v[band].mean()
    far = (np.abs(xs - 110) > 12) & (np.abs(xs - 170) > 16) & (xs > 20)
    assert v[far].mean() > 0.8
    err = np.abs(np.asarray(r.dx) - d)[v & far]
    assert np.median(err) < 0.2
    r_nolr = match(left, right, MatchParams(max_disparity=32, levels=3, lr_check=False))
    assert np.asarray(r_nolr.valid)[band].mean() > v[band].mean() + 0.3
    # the uniqueness constraint alone: the band's right pixels are claimed by the strip (it is
    # weaker than the left-right check: a band pixel matched at the strip's disparity wins its
    # right pixel from the background instead)
    r_occ = match(left, right, MatchParams(max_disparity=32, levels=3, lr_check=False, occlusion_check=True))
    v_occ = np.asarray(r_occ.valid)
    assert v_occ[band].mean() < np.asarray(r_nolr.valid)[band].mean() - 0.4
    assert v_occ[far].mean() > 0.8


# ~45 s; the traced (vmapped) bands stay checked in the stripes test
@pytest.mark.slow
def test_vmap_over_pairs_equals_separate_calls():
    pairs = [_pair(FIELDS["constant"][0], seed=s)[:2] for s in (3, 4)]
    p = MatchParams(max_disparity=32, levels=3)
    L = jnp.stack([jnp.asarray(a) for a, _ in pairs])
    R = jnp.stack([jnp.asarray(b) for _, b in pairs])
    batched = jax.vmap(lambda a, b: match(a, b, p).dx)(L, R)
    for i, (a, b) in enumerate(pairs):
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(match(a, b, p).dx), atol=1e-5)


@pytest.mark.slow  # ~75 s on 2 cores (compiles of every stripe shape); kept out of the default run
def test_stripes_partition_the_rows_and_match_like_the_whole_image():
    from jaxcloth.stereo.matcher import row_bands

    for Hn, n, m in ((192, 2, 32), (375, 3, 16), (100, 4, 40), (50, 2, 100)):
        h, bands = row_bands(Hn, MatchParams(stripes=n, stripe_margin=m))
        assert [c0 for _, c0, _ in bands][0] == 0 and bands[-1][2] == Hn
        assert all(a[2] == b[1] for a, b in zip(bands, bands[1:]))  # cores tile the rows
        for s0, c0, c1 in bands:  # each band holds its core, with the margin unless at an edge
            assert 0 <= s0 and s0 + h <= Hn and s0 <= c0 and c1 <= s0 + h
            assert c0 - s0 >= min(m, c0) and s0 + h - c1 >= min(m, Hn - c1)
    for levels in (1, 2, 3):  # the default margin: two rows of the coarsest level
        assert row_bands(400, MatchParams(stripes=2, levels=levels))[0] == 200 + 2 * 2 * 2**levels
    left, right, d = _pair(FIELDS["slanted plane"][0])
    p = MatchParams(max_disparity=32, levels=3, stripes=2)
    r = match(left, right, p)
    v = np.asarray(r.valid)
    assert v.mean() > 0.75
    assert np.abs(np.asarray(r.dx) - d)[v].mean() < 0.25
    # traced, the bands run under vmap in one computation: the same numbers
    traced = jax.jit(lambda a, b: match(a, b, p).dx)(jnp.asarray(left), jnp.asarray(right))
    np.testing.assert_allclose(np.asarray(traced), np.asarray(r.dx), atol=1e-5)


def test_bad_inputs_are_refused():
    a = np.zeros((64, 64), np.float32)
    with pytest.raises(ValueError, match="differ in size"):
        match(a, np.zeros((64, 60), np.float32))
    with pytest.raises(ValueError, match="too small"):
        match(np.zeros((20, 20)), np.zeros((20, 20)), MatchParams(levels=3))
    with pytest.raises(ValueError, match="bands of 28 rows too small"):
        match(np.zeros((80, 80)), np.zeros((80, 80)), MatchParams(levels=3, stripes=4, stripe_margin=4))
    with pytest.raises(ValueError, match="stripes"):
        MatchParams(stripes=0)
    with pytest.raises(ValueError, match="max_disparity"):
        MatchParams(max_disparity=0)
    with pytest.raises(ValueError, match="cost must be one of"):
        MatchParams(cost="sad")
    with pytest.raises(ValueError, match="P1 <= P2"):
        MatchParams(P1=20.0, P2=10.0)
    with pytest.raises(ValueError, match="aggregate"):
        MatchParams(aggregate=4)
    with pytest.raises(ValueError, match="NaN"):
        b = a.copy()
        b[3, 3] = np.nan
        match(b, a)


def test_triangulation_rectified_and_unrectified_agree_with_the_geometry():
    K = np.array([[500.0, 0, 128], [0, 500.0, 96], [0, 0, 1]])
    B = 0.1
    d = np.full((H, W), 25.0)
    d[0, 0] = np.nan
    z = depth_from_disparity(d, 500.0, B)
    assert np.isnan(z[0, 0]) and np.allclose(z[1:, 1:], 2.0)
    pts = points_from_disparity(d, K, B)
    assert np.allclose(pts[96, 128], [0, 0, 2.0], atol=1e-6)
    # unrectified: a verged right camera; disparities from projecting known points
    rng = np.random.default_rng(0)
    X = np.stack([rng.uniform(-0.3, 0.3, 50), rng.uniform(-0.2, 0.2, 50), rng.uniform(1.5, 2.5, 50)], 1)
    R = cv2.Rodrigues(np.array([0.0, -0.08, 0.01]))[0]
    T = np.array([-0.25, 0.01, 0.02])
    u1 = (K @ X.T).T
    u1 = u1[:, :2] / u1[:, 2:]
    # put the points on a grid of integer left pixels: left pixel = round(u1), disparity exact
    dx = np.full((H, W), np.nan)
    dy = np.full((H, W), np.nan)
    keep = []
    for i, a in enumerate(u1):
        c, r_ = int(round(a[0])), int(round(a[1]))
        if 0 <= c < W and 0 <= r_ < H and np.isnan(dx[r_, c]):
            # shift the 3-D point so that it projects exactly on the pixel centre
            ray = np.linalg.inv(K) @ np.array([c, r_, 1.0])
            Xi = ray * X[i, 2]
            X[i] = Xi
            p2 = K @ (R @ Xi + T)
            dx[r_, c] = c - p2[0] / p2[2]
            dy[r_, c] = r_ - p2[1] / p2[2]
            keep.append((r_, c, i))
    P = triangulate(dx, dy, K, np.zeros(5), K, np.zeros(5), R, T)
    assert len(keep) >= 40  # most of the 50 points land on a pixel of their own
    for r_, c, i in keep:
        np.testing.assert_allclose(P[r_, c], X[i], atol=1e-6)
    kept = np.zeros((H, W), bool)
    kept[[k[0] for k in keep], [k[1] for k in keep]] = True
    assert np.isnan(P[~kept]).all()  # every pixel without a disparity is NaN


def _render_board(K, rvec, tvec, pattern, square, size):
    """A chessboard image seen by a pinhole camera (the board's squares warped by its homography)."""
    cols, rows = pattern
    px = 40  # board texture pixels per square
    board = np.zeros(((rows + 1) * px, (cols + 1) * px), np.uint8)
    for i in range(rows + 1):
        for j in range(cols + 1):
            if (i + j) % 2 == 0:
                board[i * px : (i + 1) * px, j * px : (j + 1) * px] = 255
    board = cv2.copyMakeBorder(board, px, px, px, px, cv2.BORDER_CONSTANT, value=255)
    # board texture pixel (u, v) is at board-frame metres ((u − 2 px) s / px, (v − 2 px) s / px)
    src = np.array(
        [[0, 0], [board.shape[1], 0], [board.shape[1], board.shape[0]], [0, board.shape[0]]], np.float32
    )
    m = (src - 2 * px) * square / px
    obj = np.hstack([m, np.zeros((4, 1))]).astype(np.float32)
    dst, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    Hm = cv2.getPerspectiveTransform(src, dst.reshape(4, 2).astype(np.float32))
    img = cv2.warpPerspective(board, Hm, size, flags=cv2.INTER_AREA, borderValue=128)
    return img


def test_calibration_recovers_intrinsics_from_rendered_chessboards():
    K = np.array([[620.0, 0, 330.0], [0, 615.0, 238.0], [0, 0, 1]])
    size = (640, 480)
    pattern, square = (8, 6), 0.03
    obj = chessboard_points(pattern, square)
    rng = np.random.default_rng(0)
    objs, imgs = [], []
    for _ in range(12):
        rvec = rng.uniform(-0.35, 0.35, 3)
        tvec = np.array([rng.uniform(-0.12, 0.0), rng.uniform(-0.1, 0.0), rng.uniform(0.5, 0.7)])
        img = _render_board(K, rvec, tvec, pattern, square, size)
        c = find_chessboard(img, pattern)
        if c is not None:
            objs.append(obj)
            imgs.append(c)
    assert len(imgs) >= 8
    K_est, dist, rms, _, _ = calibrate_camera(objs, imgs, size)
    assert rms < 0.5
    for a, b in ((K_est[0, 0], 620), (K_est[1, 1], 615), (K_est[0, 2], 330), (K_est[1, 2], 238)):
        assert abs(a - b) / b < 0.01, (a, b)


def _pose(rvec, t):
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float))[0]
    T[:3, 3] = t
    return T


def test_tsai_hand_eye_recovers_the_camera_mount_within_a_millimetre_and_a_tenth_of_a_degree():
    K = np.array([[900.0, 0, 640], [0, 900.0, 480], [0, 0, 1]])
    X = _pose([0.1, -0.2, 0.05], [0.03, -0.05, 0.12])  # camera in the gripper frame (eye-in-hand)
    T_base_target = _pose([0.0, 0.0, 0.3], [0.8, 0.1, 0.0])
    pattern, square = (9, 7), 0.025
    obj = chessboard_points(pattern, square).astype(np.float64)
    obj -= obj.mean(0)
    rng = np.random.default_rng(1)
    A, B = [], []
    for _ in range(20):
        # gripper poses looking down at the board from 0.5–0.7 m, well-spread rotations (Tsai)
        T_target_cam = _pose(
            np.array([np.pi, 0, 0]) + rng.uniform(-0.6, 0.6, 3),
            [rng.uniform(-0.08, 0.08), rng.uniform(-0.08, 0.08), 0.0],
        )
        T_target_cam[:3, 3] += T_target_cam[:3, :3] @ np.array([0, 0, -rng.uniform(0.5, 0.7)])
        T_base_cam = T_base_target @ T_target_cam
        T_base_gripper = T_base_cam @ np.linalg.inv(X)
        T_cam_target = np.linalg.inv(T_target_cam)
        # the board seen in the image (0.1 px noise), its pose back by solvePnP
        pts, _ = cv2.projectPoints(obj, cv2.Rodrigues(T_cam_target[:3, :3])[0], T_cam_target[:3, 3], K, None)
        pts = pts.reshape(-1, 2) + rng.normal(0, 0.1, (len(obj), 2))
        ok, rv, tv = cv2.solvePnP(obj, pts, K, None, flags=cv2.SOLVEPNP_ITERATIVE)
        assert ok
        A.append(T_base_gripper)
        B.append(_pose(rv.ravel(), tv.ravel()))
    X_est = hand_eye(np.array(A), np.array(B), "tsai")
    assert np.linalg.norm(X_est[:3, 3] - X[:3, 3]) < 1e-3
    dR = X_est[:3, :3] @ X[:3, :3].T
    angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    assert angle < 0.1, angle
    with pytest.raises(ValueError, match="method"):
        hand_eye(np.array(A), np.array(B), "magic")


@pytest.mark.parametrize("suffix", [".yml", ".json"])
def test_stereo_calibration_files_round_trip(tmp_path, suffix):
    c = StereoCalibration(
        np.diag([900.0, 901.0, 1.0]),
        np.arange(5) * 0.01,
        np.diag([905.0, 906.0, 1.0]),
        np.zeros(5),
        cv2.Rodrigues(np.array([0.0, 0.1, 0.0]))[0],
        np.array([-0.287, 0.0, 0.01]),
        (616, 408),
        0.2,
    )
    c.save(tmp_path / f"calib{suffix}")
    d = StereoCalibration.load(tmp_path / f"calib{suffix}")
    for k in ("K1", "D1", "K2", "D2", "R", "T"):
        np.testing.assert_allclose(getattr(d, k), getattr(c, k), atol=1e-12)
    assert d.image_size == (616, 408) and d.baseline == pytest.approx(np.linalg.norm(c.T))
    with pytest.raises(FileNotFoundError):
        StereoCalibration.load(tmp_path / "missing.yml")


def test_segmentation_of_rendered_garments_on_the_table():
    import mujoco

    from envs import make_scene, make_simulator
    from envs.initial_states import single_wrinkle
    from envs.sensors import pose_state

    scene = make_scene("tshirt", resolution=17)
    sim = make_simulator(scene, 1, nthread=1)
    single_wrinkle(sim, 0.4, 0.03, 0.08, settle_steps=30)
    m = scene.model
    d = mujoco.MjData(m)
    r = mujoco.Renderer(m, 240, 320)
    opt = mujoco.MjvOption()
    opt.geomgroup[3] = 0

    def render(qpos, seg=False):
        pose_state(m, d, qpos)
        if seg:
            r.enable_segmentation_rendering()
        r.update_scene(d, camera="top", scene_option=opt)
        out = r.render().copy()
        if seg:
            r.disable_segmentation_rendering()
        return out

    # the empty table: the garment moved away below the table
    q_empty = sim.qpos_rows([0])[0].copy()
    q_empty[scene.vertex_qpos[:, 2]] -= 5.0
    table_img = render(q_empty)
    img = render(sim.qpos_rows([0])[0])
    seg = render(sim.qpos_rows([0])[0], seg=True)
    truth = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_FLEX)  # object type channel
    r.close()
    assert truth.mean() > 0.1
    tm = TableModel(seed=0).fit(table_img)
    mask = segment(img, tm)
    iou = (mask & truth).sum() / (mask | truth).sum()
    assert iou >= 0.95, iou


def test_cli_match_writes_the_disparity_and_refuses_bad_inputs(tmp_path, capsys):
    from jaxcloth.cli import main

    left, right, d = _pair(FIELDS["constant"][0])
    cv2.imwrite(str(tmp_path / "l.png"), np.clip(left, 0, 255).astype(np.uint8))
    cv2.imwrite(str(tmp_path / "r.png"), np.clip(right, 0, 255).astype(np.uint8))
    out = tmp_path / "out"
    assert (
        main(
            [
                "match",
                str(tmp_path / "l.png"),
                str(tmp_path / "r.png"),
                "--max-disparity",
                "32",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    field = np.load(out / "disparity.npy")
    assert field.shape == (H, W, 2) and field.dtype == np.float32
    ok = np.isfinite(field[..., 0])
    assert ok.mean() > 0.75
    assert np.abs(field[..., 0][ok] - 12.3).mean() < 0.3  # 8-bit quantised images
    assert np.abs(field[..., 1][ok]).mean() < 0.3
    assert (out / "disparity.png").exists()
    assert main(["match", str(tmp_path / "nope.png"), str(tmp_path / "r.png"), "--out", str(out)]) == 2
    cv2.imwrite(str(tmp_path / "small.png"), np.zeros((100, 120), np.uint8))
    assert main(["match", str(tmp_path / "l.png"), str(tmp_path / "small.png"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "not found" in err[0] and "differ in size" in err[1]


def test_stereo_head_depth_agrees_with_the_ideal_depth():
    from envs import IDEAL, DepthSensor, make_scene, make_simulator
    from envs.initial_states import single_wrinkle
    from envs.stereo_sensor import StereoHeadSensor

    scene = make_scene("towel", resolution=17)
    sim = make_simulator(scene, 1, nthread=1)
    single_wrinkle(sim, 0.5, 0.03, 0.08, settle_steps=30)
    stereo = StereoHeadSensor(scene)
    fr = stereo.frames(sim)
    ideal = DepthSensor(scene, IDEAL)
    ref = ideal.frames(sim)
    z_ideal = np.asarray(ref.depth[0])
    K, T = np.asarray(fr.K[0], float), np.asarray(fr.T_world_cam[0], float)
    depth, valid = np.asarray(fr.depth[0], float), np.asarray(fr.valid[0])
    assert valid.mean() > 0.3  # the table and garment fill about half the view; the rest is dark
    v, u = np.nonzero(valid)
    pc = np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]) * depth[v, u]
    pw = T[:3, :3] @ pc + T[:3, 3:4]
    # into the ideal camera: its depth at the pixel the point projects to
    Ki, Ti = np.asarray(ref.K[0], float), np.asarray(ref.T_world_cam[0], float)
    q = Ti[:3, :3].T @ (pw - Ti[:3, 3:4])
    uv = Ki @ q
    ui, vi = np.round(uv[0] / uv[2]).astype(int), np.round(uv[1] / uv[2]).astype(int)
    ok = (ui >= 0) & (ui < z_ideal.shape[1]) & (vi >= 0) & (vi < z_ideal.shape[0])
    err = np.abs(q[2][ok] - z_ideal[vi[ok], ui[ok]])
    err = err[np.isfinite(err)]
    # depth resolution of the simulated head (a fraction of the DSLRs): one pixel of disparity is
    # Z² / (f B), 12 mm at 2 m at 1/8 of their size, 3 mm at 1/2; ask for a third of a pixel
    # (median) and 1 px (90 %)
    px = np.median(depth[valid]) ** 2 / (K[0, 0] * stereo.baseline)
    assert np.median(err) < 0.35 * px, (np.median(err), px)
    assert np.percentile(err, 90) < 1.0 * px
    # the garment is there: points up to the wrinkle's height above the table
    assert np.percentile(pw[2], 99.5) - scene.table_z > 0.015
    stereo.close()
    ideal.close()


def test_median_filter_matches_scipy_for_3_and_5():
    """The min/max-network medians equal scipy.ndimage's (edge-replicated), ties included."""
    from scipy import ndimage

    from jaxcloth.stereo.pyramid import median_filter, merge_sort_network

    rng = np.random.default_rng(3)
    for shape in ((40, 57), (9, 6)):
        for x in (rng.normal(size=shape), rng.integers(0, 3, size=shape)):
            x = x.astype(np.float32)
            for size in (3, 5):
                got = np.asarray(jax.jit(lambda a, s=size: median_filter(a, s))(x))
                np.testing.assert_array_equal(got, ndimage.median_filter(x, size=size, mode="nearest"))
    # the network sorts every 0/1 input of 16 (the 0-1 principle: then it sorts any input)
    bits = (np.arange(2**16)[:, None] >> np.arange(16)) & 1
    v = [bits[:, i] for i in range(16)]
    for i, j in merge_sort_network(16):
        v[i], v[j] = np.minimum(v[i], v[j]), np.maximum(v[i], v[j])
    assert np.all(np.diff(np.stack(v, 1), axis=1) >= 0)


def test_the_off_screen_buffer_holds_the_stereo_head_at_its_scale():
    from envs import make_scene
    from envs.stereo_sensor import StereoPair

    for scale, size in ((0.125, (408, 616)), (0.5, (1632, 2464))):
        scene = make_scene("towel", resolution=9, stereo_scale=scale)
        g = scene.model.vis.global_
        assert g.offwidth >= max(1280, size[1]) and g.offheight >= max(960, size[0])
        pair = StereoPair(scene)
        assert pair.size == size
        left, _ = pair.render(scene.model.qpos0)
        assert left.shape == (*size, 3) and left.std() > 0  # rendered, not blank
        pair.close()


def test_refine_removes_the_pixel_locking_of_the_cost_fit():
    """A smooth texture shifted by a known sub-pixel disparity: the cost fit alone is pulled
    towards the whole pixel (0.3 px off at 5.3 px); one Gauss-Newton step on the images is
    within 0.06 px at 5.3 and 7.75 px."""
    from scipy import ndimage

    rng = np.random.default_rng(0)
    left = (ndimage.gaussian_filter(rng.normal(size=(96, 160)), 1.5) * 400 + 128).astype(np.float32)
    for true in (5.3, 7.75):
        right = ndimage.shift(left, (0, -true), order=3, mode="nearest")  # left x = right x - d
        err = []
        for refine in (0, 1):
            d = match(left, right, MatchParams(max_disparity=16, levels=1, refine=refine)).dx
            err.append(float(np.nanmean(np.abs(np.asarray(d)[8:-8, 24:-8] - true))))
        assert err[1] < 0.06, (true, err)
        if true == 5.3:
            assert err[0] > 0.2 and err[1] < 0.25 * err[0], err
    with pytest.raises(ValueError, match="refine"):
        MatchParams(refine=-1)

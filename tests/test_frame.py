"""Depth frames, table-plane fitting and orthographic height maps; bad inputs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import REAL_DATA

from jaxcloth import synthetic
from jaxcloth.geometry import (
    DepthFrame,
    fit_table_plane,
    height_map,
    intrinsics_matrix,
    ridges,
    surface_curvatures,
    wrinkle_contours,
)

SP = 0.002
K = intrinsics_matrix(500.0, 500.0, 31.5, 23.5)


def _garment(shape=(120, 150), wrinkles=None):
    wrinkles = wrinkles or [synthetic.Wrinkle(angle=0.4, height=0.01, width=0.04, length=0.15)]
    return synthetic.wrinkled_surface(shape, SP, wrinkles, garment=(0.22, 0.17))


# --------------------------------------------------------------------------- validation


def test_from_depth_masks_missing_depth():
    d = np.full((48, 64), 1.0)
    d[0, 0], d[1, 1], d[2, 2], d[3, 3] = np.nan, np.inf, 0.0, -1.0
    f = DepthFrame.from_depth(d, K)
    assert f.valid.sum() == d.size - 4
    assert not f.valid[0, 0] and not f.valid[1, 1] and not f.valid[2, 2] and not f.valid[3, 3]
    assert np.all(np.isfinite(f.depth))


def test_integer_millimetres_need_a_scale():
    d = np.full((48, 64), 1054, np.uint16)
    with pytest.raises(TypeError, match="depth_scale"):
        DepthFrame.from_depth(d, K)
    f = DepthFrame.from_depth(d, K, depth_scale=0.001)
    np.testing.assert_allclose(f.depth, 1.054, rtol=1e-6)
    with pytest.raises(ValueError, match="millimetres"):
        DepthFrame.from_depth(d.astype(np.float32), K)


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(depth=np.ones((4, 48, 64, 1))), ValueError, "2-D"),
        (dict(depth=np.ones(64)), ValueError, "2-D"),
        (dict(K=np.eye(4)), ValueError, "K must be"),
        (dict(K=np.diag([0.0, 500.0, 1.0])), ValueError, "focal"),
        (dict(K=np.full((3, 3), np.nan)), ValueError, "non-finite"),
        (dict(depth=np.zeros((48, 64))), ValueError, "no valid depth"),
        (dict(depth=np.full((48, 64), np.nan)), ValueError, "no valid depth"),
        (dict(T_world_cam=np.diag([1.0, 1.0, 1.0, 1.0]) * 2), ValueError, "rotation"),
        (dict(depth=np.ones((48, 64), bool)), TypeError, "numeric"),
    ],
)
def test_bad_frames_raise_named_errors(kwargs, exc, match):
    args = dict(depth=np.ones((48, 64)), K=K, T_world_cam=None) | kwargs
    with pytest.raises(exc, match=match):
        DepthFrame.from_depth(args["depth"], args["K"], args["T_world_cam"])


def test_direct_constructor_validates_and_is_a_pytree():
    f = DepthFrame.from_depth(np.ones((48, 64)), K)
    with pytest.raises(TypeError, match="bool"):
        DepthFrame(f.depth, f.valid.astype(np.uint8), f.K, f.T_world_cam)
    leaves, tree = jax.tree.flatten(f)
    assert len(leaves) == 4
    g = jax.jit(lambda fr: fr.depth.sum())(f)
    assert float(g) == 48 * 64


def test_kernels_reject_bad_arrays():
    with pytest.raises(ValueError, match="2-D"):
        surface_curvatures(jnp.zeros((2, 3, 4, 5)), SP)
    with pytest.raises(TypeError, match="float"):
        surface_curvatures(jnp.zeros((20, 20), jnp.int32), SP)
    with pytest.raises(ValueError, match="metres per pixel"):
        surface_curvatures(jnp.zeros((20, 20)), 2.0)  # millimetres by mistake
    with pytest.raises(ValueError, match="positive"):
        surface_curvatures(jnp.zeros((20, 20)), -0.001)
    with pytest.raises(ValueError, match="method"):
        surface_curvatures(jnp.zeros((20, 20)), SP, method="fft")


def test_nan_inf_in_height_give_masked_outputs_never_nan():
    h = _garment().astype(np.float32)
    h[10:20, 30:50] = np.nan
    h[60, 60] = np.inf
    for method in ("gaussian", "bspline"):
        c = surface_curvatures(jnp.asarray(h), SP, method=method)
        for f in ("k_max", "k_min", "mean", "gaussian", "direction", "height"):
            assert bool(jnp.all(jnp.isfinite(getattr(c, f)))), (method, f)
        assert not bool(c.valid[15, 40]) and not bool(c.valid[60, 60])
        assert float(c.k_max[15, 40]) == 0.0
        assert not bool(ridges(c)[10:20, 30:50].any())
    assert not bool(wrinkle_contours(jnp.asarray(h), SP)[10:20, 30:50].any())


# --------------------------------------------------------------------------- height maps


def test_height_map_recovers_the_surface_seen_from_above():
    z = _garment()
    frame = synthetic.top_down_frame(z, SP, camera_height=0.9, table_z=0.7)
    # clean depth: a threshold below the 2 mm cloth thickness keeps flat cloth off the table plane
    hm = height_map(frame, plane_fit=dict(inlier_threshold=0.0015))
    assert hm.spacing == pytest.approx((SP, SP), rel=1e-3)
    np.testing.assert_allclose(np.asarray(hm.plane), [0, 0, 1, -0.7], atol=2e-3)
    err = np.abs(np.asarray(hm.height) - z)[np.asarray(hm.valid)]
    assert np.median(err) < 5e-4 and np.percentile(err, 99) < 2.5e-3
    # with the true plane the resampling itself is exact to the ray casting
    hm2 = height_map(frame, plane=jnp.array([0.0, 0.0, 1.0, -0.7]))
    err2 = np.abs(np.asarray(hm2.height) - z)[np.asarray(hm2.valid)]
    assert np.percentile(err2, 99) < 5e-4
    # grid cell -> world -> grid
    pts = hm2.to_world(jnp.array([10.0, 50.0]), jnp.array([20.0, 70.0]), jnp.array([0.01, 0.0]))
    r, c, hh = hm2.from_world(pts)
    np.testing.assert_allclose(np.asarray(r), [10, 50], atol=1e-3)
    np.testing.assert_allclose(np.asarray(c), [20, 70], atol=1e-3)
    np.testing.assert_allclose(np.asarray(hh), [0.01, 0.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(pts[1, 2]), 0.7, atol=1e-6)


def _rotation(axis, angle):
    import cv2

    return cv2.Rodrigues(np.asarray(axis, float) * angle)[0]


def _render_tilted(height_fn, K, T_world_cam, shape, iterations=60):
    """Depth of the surface z = height_fn(x, y) (world, table at z = 0) by bisection along rays."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w].astype(float)
    rays_c = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z = 1 per unit depth
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    rays_w = rays_c @ R.T
    lo = np.zeros((h, w))
    hi = np.full((h, w), (t[2] + 0.1) / -rays_w[..., 2])  # below the table
    for _ in range(iterations):
        mid = (lo + hi) / 2
        p = t + rays_w * mid[..., None]
        above = p[..., 2] > height_fn(p[..., 0], p[..., 1])
        lo = np.where(above, mid, lo)
        hi = np.where(above, hi, mid)
    return (lo + hi) / 2  # depth along the optical axis (rays have unit z)


def test_height_map_handles_a_tilted_camera():
    R = _rotation([1, 0, 0], np.pi) @ _rotation([1, 0, 0], np.deg2rad(25))  # down, tilted 25°
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [0.0, -0.35, 0.8]
    Kc = intrinsics_matrix(450.0, 450.0, 79.5, 59.5)

    def bump(x, y):
        return 0.03 * np.exp(-((x - 0.0) ** 2 + (y - 0.0) ** 2) / (2 * 0.04**2))

    depth = _render_tilted(bump, Kc, T, (120, 160))
    frame = DepthFrame.from_depth(depth, Kc, T)
    hm = height_map(frame)
    # the bump's wide tails (under 1 mm beyond 10 cm) lean on the plane a little: < 0.3°
    np.testing.assert_allclose(np.asarray(hm.plane), [0, 0, 1, 0], atol=5e-3)
    rows, cols = np.mgrid[0:120, 0:160]
    pts = np.asarray(hm.to_world(rows, cols))
    truth = bump(pts[..., 0], pts[..., 1])
    ok = np.asarray(hm.valid)
    assert ok.mean() > 0.5
    err = np.abs(np.asarray(hm.height) - truth)[ok]
    assert np.percentile(err, 95) < 1e-3


def test_plane_fit_is_robust_and_seeded(rng):
    z = _garment((100, 120))
    frame = synthetic.top_down_frame(z, SP, camera_height=1.0)
    d = np.array(frame.depth)
    bad = rng.uniform(size=d.shape) < 0.05
    d[bad] = rng.uniform(0.3, 1.2, bad.sum())  # 5 % wild outliers
    noisy = DepthFrame.from_depth(d, frame.K, frame.T_world_cam)
    p1 = fit_table_plane(noisy, seed=3)
    p2 = fit_table_plane(noisy, seed=3)
    np.testing.assert_array_equal(np.asarray(p1), np.asarray(p2))
    assert np.degrees(np.arccos(min(1.0, float(p1[2])))) < 0.2
    assert abs(float(p1[3])) < 3e-3


def test_height_map_jit_and_vmap_with_static_spacing():
    frames = [
        synthetic.top_down_frame(_garment(wrinkles=[synthetic.Wrinkle(angle=a)]), SP) for a in (0.1, 1.2)
    ]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *frames)
    plane = jnp.array([0.0, 0.0, 1.0, 0.0])
    f = jax.jit(jax.vmap(lambda fr: height_map(fr, plane=plane, spacing=SP).height))
    out = f(batch)
    for i, fr in enumerate(frames):
        np.testing.assert_allclose(out[i], height_map(fr, plane=plane, spacing=SP).height, atol=1e-6)
    with pytest.raises(ValueError, match="spacing"):
        jax.jit(lambda fr: height_map(fr).height)(frames[0])


# --------------------------------------------------------------------------- real data


@pytest.mark.skipif(not (REAL_DATA / "clopema_ctu").exists(), reason="shared real data not present")
@pytest.mark.parametrize("sample, tilt_deg", [("00023", 11.5), ("01158", 1.7), ("02321", 15.7)])
def test_real_kinect_depth_maps(sample, tilt_deg):
    import cv2

    raw = cv2.imread(str(REAL_DATA / "clopema_ctu" / f"cloD{sample}.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.ndim == 2
    # nominal Kinect-v1 intrinsics (the dataset ships none)
    frame = DepthFrame.from_depth(raw, intrinsics_matrix(580.0, 580.0, 319.5, 239.5), depth_scale=0.001)
    assert 0.8 < frame.valid.mean() < 0.99  # zero border and holes are masked
    hm = height_map(frame, plane_fit=dict(inlier_threshold=0.01))
    n = np.asarray(hm.plane[:3])
    assert np.degrees(np.arccos(abs(n[2]))) == pytest.approx(tilt_deg, abs=1.0)
    # the same plane from a wider band
    n2 = np.asarray(fit_table_plane(frame, inlier_threshold=0.02)[:3])
    assert np.degrees(np.arccos(min(1.0, abs(float(n @ n2))))) < 0.5
    h = np.asarray(hm.height)[np.asarray(hm.valid)]
    assert np.all(np.isfinite(np.asarray(hm.height)))
    assert np.percentile(np.abs(h), 50) < 0.03  # mostly table and flat cloth, a few cm at most
    c = surface_curvatures(hm.height, hm.spacing, sigma=0.01, valid=hm.valid, filled=True)
    assert bool(jnp.all(jnp.isfinite(c.k_max)))

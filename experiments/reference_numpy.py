"""NumPy / SciPy / scikit-image implementation of the low- and mid-level perception stages.

The benchmark's reference: the same stages as ``jaxcloth.geometry`` (same corrected kernels, same
formulas, same thresholds) written the way a user would with the standard scientific stack, one
frame at a time. Not used by the package.
"""

from __future__ import annotations

# isort: off
import jaxcloth  # noqa: F401 - first: it fixes the numerical libraries' code paths before they load
# isort: on

import numpy as np
from scipy import ndimage
from skimage.filters.rank import majority
from skimage.morphology import footprint_rectangle

from jaxcloth.geometry.filters import gaussian_kernels


def derivatives(z, sigma_px):
    g, g1, g2 = gaussian_kernels(float(sigma_px), 3.5)  # as surface_curvatures
    a = ndimage.correlate1d(z, g, axis=0, mode="reflect")
    b = ndimage.correlate1d(z, g1, axis=0, mode="reflect")
    c = ndimage.correlate1d(z, g2, axis=0, mode="reflect")
    fx = ndimage.correlate1d(a, g1, axis=1, mode="reflect")
    fxx = ndimage.correlate1d(a, g2, axis=1, mode="reflect")
    fy = ndimage.correlate1d(b, g, axis=1, mode="reflect")
    fxy = ndimage.correlate1d(b, g1, axis=1, mode="reflect")
    fyy = ndimage.correlate1d(c, g, axis=1, mode="reflect")
    return fx, fy, fxx, fxy, fyy


def curvatures(h, spacing, sigma):
    fx, fy, fxx, fxy, fyy = derivatives(h - h.mean(), sigma / spacing)
    p, q = fx / spacing, fy / spacing
    r, s, t = fxx / spacing**2, fxy / spacing**2, fyy / spacing**2
    g = 1 + p * p + q * q
    mean = -((1 + q * q) * r - 2 * p * q * s + (1 + p * p) * t) / (2 * g**1.5)
    gauss = (r * t - s * s) / g**2
    root = np.sqrt(np.maximum(mean**2 - gauss, 0))
    k_max, k_min = mean + root, mean - root
    # k_max eigenvector of the shape operator: columns of S - k_min I
    w3 = g**-1.5
    a = (1 + q * q) * r - p * q * s
    b = (1 + q * q) * s - p * q * t
    c = (1 + p * p) * s - p * q * r
    d = (1 + p * p) * t - p * q * s
    c1 = np.stack([-w3 * a - k_min, -w3 * c], -1)
    c2 = np.stack([-w3 * b, -w3 * d - k_min], -1)
    v = np.where((np.sum(c1**2, -1) >= np.sum(c2**2, -1))[..., None], c1, c2)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    v = np.where(n > 1e-12, v / np.maximum(n, 1e-30), [1.0, 0.0])
    v = np.where((v[..., :1] < 0), -v, v)
    return k_max, k_min, v


def shape_types(k_max, k_min, plane_eps=0.5, window=5):
    s = (2 / np.pi) * np.arctan2(k_max + k_min, k_max - k_min)
    t = np.clip(np.floor(4 * s + 4.5), 0, 8).astype(np.uint8)
    t[np.sqrt((k_max**2 + k_min**2) / 2) < plane_eps] = 9
    return majority(t, footprint_rectangle((window, window)))


def _interp(k, px, py):
    kp = np.pad(k, 1, mode="edge")
    h, w = k.shape
    rows, cols = np.mgrid[0:h, 0:w]
    sx = np.where(px >= 0, 1, -1)
    sy = np.where(py >= 0, 1, -1)
    ax, ay = np.abs(px), np.abs(py)
    mostly_x = ax >= ay
    kx = kp[rows + 1, cols + 1 + sx]
    ky = kp[rows + 1 + sy, cols + 1]
    kd = kp[rows + 1 + sy, cols + 1 + sx]
    t = np.where(mostly_x, ay / np.maximum(ax, 1e-12), ax / np.maximum(ay, 1e-12))
    return np.where(mostly_x, kx, ky) * (1 - t) + kd * t


def ridges(k_max, direction, types, spacing, min_k_max=1.0, ratio=0.1):
    px, py = direction[..., 0], direction[..., 1]
    f, b = _interp(k_max, px, py), _interp(k_max, -px, -py)
    ahead, behind = _interp(k_max, -py, px), _interp(k_max, py, -px)
    k_dd = (f + b - 2 * k_max) / spacing**2
    k_t = (ahead - behind) / (2 * spacing)
    sharp = np.abs(k_t) < ratio * np.pi * np.sqrt(np.maximum(k_max, 0) * np.abs(k_dd))
    is_max = (k_max >= f) & (k_max > b) & (k_max - 0.5 * (f + b) > 1e-5 * np.abs(k_max))
    out = is_max & sharp & (types == 6) & (k_max > min_k_max)
    out[[0, -1], :] = False
    out[:, [0, -1]] = False
    return out


def contours(h, spacing, window=16, min_slope=5.0):
    g, _, g2 = gaussian_kernels(window / 8.0)
    z = h - h.mean()
    lap = (
        ndimage.correlate1d(ndimage.correlate1d(z, g, axis=0), g2, axis=1)
        + ndimage.correlate1d(ndimage.correlate1d(z, g2, axis=0), g, axis=1)
    ) / spacing**2
    out = np.zeros(h.shape, bool)
    a = np.abs(lap)
    lp = np.pad(lap, 1, mode="edge")
    hh, ww = h.shape
    for (oy, ox), le in (((0, 1), True), ((1, 0), True), ((0, -1), False), ((-1, 0), False)):
        q = lp[1 + oy : 1 + oy + hh, 1 + ox : 1 + ox + ww]
        nearer = a <= np.abs(q) if le else a < np.abs(q)
        out |= (lap * q < 0) & nearer & (np.abs(lap - q) >= min_slope * spacing)
    out[[0, -1], :] = False
    out[:, [0, -1]] = False
    return out


def low_mid_level(h, spacing, sigma=0.002):
    """Curvatures, shape types, ridges and contours of one height map (NumPy, float64)."""
    k_max, k_min, direction = curvatures(h, spacing, sigma)
    types = shape_types(k_max, k_min)
    return types, ridges(k_max, direction, types, spacing), contours(h, spacing)


# --------------------------------------------------------------------------- the full perceive


def grid_axes(K, T, plane, spacing):
    """World ``origin`` of cell (0, 0) and unit ``ex`` (columns), ``ey`` (rows) of the grid."""
    R, t = T[:3, :3], T[:3, 3]
    n, d = plane[:3], plane[3]
    ez = R[:, 2]
    s = -(n @ t + d) / (n @ ez)
    centre = t + s * ez
    ex = R[:, 0] - (n @ R[:, 0]) * n
    ex /= np.linalg.norm(ex)
    ey = R[:, 1] - (n @ R[:, 1]) * n - (ex @ R[:, 1]) * ex
    ey /= np.linalg.norm(ey)
    return centre - K[0, 2] * spacing * ex - K[1, 2] * spacing * ey, ex, ey


def height_map(depth, valid, K, T, plane, spacing, iterations=3):
    """Orthographic table-relative height on the default grid (SciPy map_coordinates)."""
    h, w = depth.shape
    R, t = T[:3, :3], T[:3, 3]
    n, d = plane[:3], plane[3]
    origin, ex, ey = grid_axes(K, T, plane, spacing)
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    p0 = origin + cols[..., None] * spacing * ex + rows[..., None] * spacing * ey
    dz = np.where(valid, depth, 0.0)
    hgt = np.zeros((h, w))
    for _ in range(iterations):
        pc = (p0 + hgt[..., None] * n - t) @ R
        uvw = pc @ K.T
        u, v = uvw[..., 0] / uvw[..., 2], uvw[..., 1] / uvw[..., 2]
        dep = ndimage.map_coordinates(dz, [v, u], order=1, mode="constant")
        ok = dep > 0
        ray = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
        q = (ray * dep[..., None]) @ R.T + t
        hgt = np.where(ok, q @ n + d, hgt)
    return hgt, ok


def _laplacian(h, spacing, window=16):
    g, _, g2 = gaussian_kernels(window / 8.0)
    z = h - h.mean()
    return (
        ndimage.correlate1d(ndimage.correlate1d(z, g, axis=0), g2, axis=1)
        + ndimage.correlate1d(ndimage.correlate1d(z, g2, axis=0), g, axis=1)
    ) / spacing**2


def _poly(xy):
    c = xy.mean(0)
    evals, evecs = np.linalg.eigh(np.cov((xy - c).T) + 1e-18 * np.eye(2))
    axis = evecs[:, 1] * (1 if evecs[0, 1] >= 0 else -1)
    perp = np.array([-axis[1], axis[0]])
    u, v = (xy - c) @ axis, (xy - c) @ perp
    us = max(np.abs(u).max(), 1e-9)
    coeffs = np.polyfit(u / us, v, 5) if len(u) > 6 else np.polyfit(u / us, v, 1)
    rmse = float(np.sqrt(np.mean((np.polyval(coeffs, u / us) - v) ** 2)))
    return c, axis, us, coeffs, rmse


def _hough_split(xy, spacing):
    from skimage.transform import hough_line, hough_line_peaks

    pix = np.round((xy - xy.min(0)) / spacing).astype(int)
    img = np.zeros(pix.max(0)[::-1] + 1, bool)
    img[pix[:, 1], pix[:, 0]] = True
    acc, angles, dists = hough_line(img, theta=np.linspace(-np.pi / 2, np.pi / 2, 60, endpoint=False))
    _, a, r = hough_line_peaks(acc, angles, dists, num_peaks=10, min_angle=7)
    if len(a) < 2:
        return None
    for j in range(1, len(a)):
        da = abs(np.degrees(a[j] - a[0])) % 180
        if min(da, 180 - da) >= 20:
            d1 = np.abs(pix[:, 0] * np.cos(a[0]) + pix[:, 1] * np.sin(a[0]) - r[0])
            d2 = np.abs(pix[:, 0] * np.cos(a[j]) + pix[:, 1] * np.sin(a[j]) - r[j])
            return d2 < d1
    return None


def perceive(depth, valid, K, T, plane, spacing, sigma=0.002, max_points=2048):
    """The full hierarchy for one frame, NumPy/SciPy/skimage, Python loops over wrinkles."""
    from skimage.measure import label as cc_label

    h, hv = height_map(depth, valid, K, T, plane, spacing)
    origin, ex, ey = grid_axes(K, T, plane, spacing)
    k_max, k_min, direction = curvatures(h, spacing, sigma)
    types = shape_types(k_max, k_min)
    crest = ridges(k_max, direction, types, spacing)
    lap = _laplacian(h, spacing)
    garment = hv & (h > 0.001)
    crest &= ~ndimage.binary_dilation(~garment, np.ones((7, 7), bool))
    # junctions (crossing number >= 3), segments, strongest points
    ring = [(-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1)]
    cp = np.pad(crest, 1)
    occ = [cp[1 + a : 1 + a + crest.shape[0], 1 + b : 1 + b + crest.shape[1]] for a, b in ring]
    crossing = sum((~occ[i]) & occ[(i + 1) % 8] for i in range(8))
    seg = cc_label(crest & (crossing < 3), connectivity=2)
    segments = []
    for lab in range(1, seg.max() + 1):
        rr, cc = np.nonzero(seg == lab)
        if len(rr) >= 3:
            segments.append(np.stack([cc * spacing, rr * spacing], -1))
    # link segment ends (greedy, nearest straight continuation)
    wrinkles = [s for s in segments]
    merged = True
    while merged:
        merged = False
        fits = [_poly(s) for s in wrinkles]
        for i in range(len(wrinkles)):
            for j in range(i + 1, len(wrinkles)):
                ai, aj = fits[i][1], fits[j][1]
                if abs(ai @ aj) < np.cos(np.deg2rad(25)):
                    continue
                di = np.min(np.linalg.norm(wrinkles[i][:, None] - wrinkles[j][None], axis=-1))
                if di < 0.03:
                    wrinkles[i] = np.concatenate([wrinkles[i], wrinkles[j]])
                    del wrinkles[j]
                    merged = True
                    break
            if merged:
                break
    out = []
    for pts in wrinkles:
        if len(pts) < 6:
            continue
        c, axis, us, coeffs, rmse = _poly(pts)
        parts = [pts]
        if rmse > 0.0005 and len(pts) >= 12:
            second = _hough_split(pts, spacing)
            if second is not None and 6 <= second.sum() <= len(pts) - 6:
                parts = [pts[~second], pts[second]]
        for part in parts:
            c, axis, us, coeffs, rmse = _poly(part)
            perp = np.array([-axis[1], axis[0]])
            u = (part - c) @ axis / us
            slope = np.polyval(np.polyder(coeffs), u) / us
            t = axis[None] + slope[:, None] * perp[None]
            nrm = np.stack([-t[:, 1], t[:, 0]], -1) / np.linalg.norm(t, axis=-1, keepdims=True)
            trip = _triplets(h, lap, part / spacing, nrm, spacing)
            if trip is None:
                continue
            wid, hei, g, e = trip
            uu = np.linspace(u.min(), u.max(), 33)
            curve = c + (uu * us)[:, None] * axis + np.polyval(coeffs, uu)[:, None] * perp
            length = np.sum(np.linalg.norm(np.diff(curve, axis=0), axis=1))
            # jaxcloth's defaults (PerceptionParams): at least 3 triplets, 1 mm high, as long as wide
            if len(wid) < 3 or hei.mean() < 0.001 or length < wid.mean():
                continue
            out.append(
                dict(
                    length=length,
                    width=wid.mean(),
                    height=hei.mean(),
                    volume=length * np.mean(wid * hei),
                    pull=np.mean(g - e) * 1.1,
                    angle=np.arctan2(axis[1], axis[0]),
                    centroid=c,
                    world=origin + c[0] * ex + c[1] * ey,
                    world_axis=axis[0] * ex + axis[1] * ey,
                )
            )
    out.sort(key=lambda w: -w["volume"])
    return out, _grasp(h, crest, k_max)


def _triplets(h, lap, xy_px, nrm, spacing, max_steps=80, step=0.5):
    start = xy_px[:, ::-1]  # (row, col)
    d = nrm[:, ::-1] * step
    ends = []
    for sign in (1, -1):
        pos = start.copy()
        prev_h = ndimage.map_coordinates(h, pos.T, order=1)
        prev_l = ndimage.map_coordinates(lap, pos.T, order=1)
        found = np.full(len(pos), np.nan)
        active = np.ones(len(pos), bool)
        for k in range(max_steps):
            nxt = start + sign * (k + 1) * d
            hk = ndimage.map_coordinates(h, nxt.T, order=1)
            lk = ndimage.map_coordinates(lap, nxt.T, order=1)
            hit = active & (lk * prev_l < 0)
            frac = prev_l / np.where(prev_l - lk != 0, prev_l - lk, 1)
            found[hit] = k + frac[hit]
            active &= ~hit & (hk <= prev_h + 1e-9)
            prev_h, prev_l = hk, lk
        ends.append(start + sign * found[:, None] * d)
    ok = np.isfinite(ends[0][:, 0]) & np.isfinite(ends[1][:, 0])
    if not ok.any():
        return None
    a, b, r = ends[0][ok], ends[1][ok], start[ok]

    def world(p):
        return np.stack([p[:, 1] * spacing, p[:, 0] * spacing, ndimage.map_coordinates(h, p.T, order=1)], -1)

    pa, pb, pr = world(a), world(b), world(r)
    e = np.linalg.norm(pb - pa, axis=1)
    hei = np.linalg.norm(np.cross(pr - pa, pb - pa), axis=1) / np.maximum(e, 1e-12)
    g = 0.0
    for p, q in ((a, r), (r, b)):
        tt = np.linspace(0, 1, 33)
        pts = p[:, None] + tt[None, :, None] * (q - p)[:, None]
        z = ndimage.map_coordinates(h, [pts[..., 0].ravel(), pts[..., 1].ravel()], order=1).reshape(
            pts.shape[:2]
        )
        g = g + np.sum(
            np.sqrt(np.sum(np.diff(pts, axis=1) ** 2, -1) * spacing**2 + np.diff(z, axis=1) ** 2), 1
        )
    return e, hei, g, e


def _grasp(h, crest, k_max, window=32, threshold=0.5):
    from scipy.spatial import cKDTree

    rr, cc = np.nonzero(crest)
    if len(rr) == 0:
        return 0
    pts = np.stack([cc, rr], -1).astype(float)
    tree = cKDTree(pts)
    keep = 0
    for i, nb in enumerate(tree.query_ball_point(pts, r=window / 2 * np.sqrt(2), p=np.inf)):
        q = pts[nb]
        if len(q) < 3:
            continue
        mu = q.mean(0)
        cov = np.cov(q.T, bias=True) + 0.25 * np.eye(2)
        dd = pts[i] - mu
        if np.sqrt(dd @ np.linalg.solve(cov, dd)) <= threshold:
            patch = h[max(rr[i] - 3, 0) : rr[i] + 4, max(cc[i] - 3, 0) : cc[i] + 4]
            yy, xx = np.mgrid[0 : patch.shape[0], 0 : patch.shape[1]]
            cloud = np.stack([xx.ravel(), yy.ravel(), patch.ravel()], -1)
            np.linalg.eigh(np.cov(cloud.T))
            keep += 1
    return keep

"""NumPy / SciPy / scikit-image implementation of the low- and mid-level perception stages.

The benchmark's reference: the same stages as ``jaxcloth.geometry`` (same corrected kernels, same
formulas, same thresholds) written the way a user would with the standard scientific stack, one
frame at a time. Not used by the package.
"""

from __future__ import annotations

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

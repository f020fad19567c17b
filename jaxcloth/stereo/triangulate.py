"""Disparity → depth and point clouds (metres, camera frame of the left camera).

* :func:`depth_from_disparity`: a rectified pair: ``Z = f · B / (d + doffs)``.
* :func:`points_from_disparity`: the 3-D point of every valid left pixel, ``(H, W, 3)``, rectified.
* :func:`triangulate`: an unrectified pair: left pixel ``(x, y)`` and its match
  ``(x − d, y − d_y)`` in the right image, triangulated with the two cameras' projection matrices
  (OpenCV ``triangulatePoints``, after undistorting both points) — the 2-D disparity of a verged
  head without rectifying.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["depth_from_disparity", "points_from_disparity", "triangulate", "depth_of_match"]


def depth_from_disparity(disparity, focal: float, baseline: float, doffs: float = 0.0) -> np.ndarray:
    """``(H, W)`` depth Z (m) of a rectified pair; NaN where the disparity is invalid or ≤ 0.

    Args:
      disparity: ``(H, W)`` horizontal disparity, px (NaN invalid).
      focal: focal length, px; baseline: camera distance, m (must be > 0).
      doffs: x difference of the principal points (Middlebury's ``doffs``), px.
    """
    if not (focal > 0 and baseline > 0):
        raise ValueError(f"focal (px) and baseline (m) must be positive, got {focal}, {baseline}")
    d = np.asarray(disparity, np.float64) + doffs
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(np.isfinite(d) & (d > 0), focal * baseline / d, np.nan)
    return z.astype(np.float32)


def points_from_disparity(disparity, K, baseline: float, doffs: float = 0.0) -> np.ndarray:
    """``(H, W, 3)`` points (m) in the left rectified camera's frame (x right, y down, z forward)."""
    K = np.asarray(K, float)
    if K.shape != (3, 3):
        raise ValueError(f"K must be (3, 3), got {K.shape}")
    z = depth_from_disparity(disparity, K[0, 0], baseline, doffs).astype(np.float64)
    H, W = z.shape
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    return np.stack([x, y, z], -1).astype(np.float32)


def triangulate(dx, dy, K1, D1, K2, D2, R, T) -> np.ndarray:
    """``(H, W, 3)`` points (m) in the left camera's frame from a 2-D disparity of an unrectified pair.

    Args:
      dx, dy: ``(H, W)`` disparity channels (left ``(x, y)`` ↔ right ``(x − dx, y − dy)``), NaN invalid.
      K1, D1, K2, D2: intrinsics and distortion of the left and right cameras (OpenCV).
      R, T: the right camera's pose relative to the left (OpenCV ``stereoCalibrate``:
        ``X_right = R · X_left + T``), T in metres.

    Returns NaN for invalid pixels and for points behind either camera.
    """
    dx, dy = np.asarray(dx, np.float64), np.asarray(dy, np.float64)
    if dx.shape != dy.shape or dx.ndim != 2:
        raise ValueError(f"dx and dy must be the same (H, W) shape, got {dx.shape}, {dy.shape}")
    H, W = dx.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    ok = np.isfinite(dx) & np.isfinite(dy)
    out = np.full((H, W, 3), np.nan, np.float32)
    if not ok.any():
        return out
    p1 = np.stack([u[ok], v[ok]], -1)[:, None, :]
    p2 = np.stack([u[ok] - dx[ok], v[ok] - dy[ok]], -1)[:, None, :]
    n1 = cv2.undistortPoints(p1, np.asarray(K1, float), np.asarray(D1, float)).reshape(-1, 2)
    n2 = cv2.undistortPoints(p2, np.asarray(K2, float), np.asarray(D2, float)).reshape(-1, 2)
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([np.asarray(R, float), np.asarray(T, float).reshape(3, 1)])
    X = cv2.triangulatePoints(P1, P2, n1.T, n2.T)
    X = (X[:3] / X[3]).T
    z2 = (np.asarray(R, float) @ X.T).T[:, 2] + np.asarray(T, float).reshape(3)[2]
    X[(X[:, 2] <= 0) | (z2 <= 0)] = np.nan
    out[ok] = X.astype(np.float32)
    return out


def depth_of_match(field, calib, rectification: dict | None = None) -> np.ndarray:
    """``(H, W)`` depth Z (m) of the left camera from a 2-D disparity ``field`` ``(H, W, 2)`` (px)
    and the pair's :class:`~jaxcloth.stereo.StereoCalibration`: by the rectified focal length
    and baseline when the images were rectified (``rectification``: what
    :func:`~jaxcloth.stereo.rectify` returned), else triangulated with both channels. NaN where
    invalid."""
    field = np.asarray(field, np.float64)
    if field.ndim != 3 or field.shape[-1] != 2:
        raise ValueError(f"field must be (H, W, 2) (d, d_y), got shape {field.shape}")
    if rectification is not None:
        return depth_from_disparity(field[..., 0], rectification["P1"][0, 0], calib.baseline)
    points = triangulate(
        field[..., 0], field[..., 1], calib.K1, calib.D1, calib.K2, calib.D2, calib.R, calib.T
    )
    return points[..., 2]

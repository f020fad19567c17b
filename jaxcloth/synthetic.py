"""Synthetic garments on a table with known wrinkles, and top-down depth frames of them.

Used by the tests, the demo and the benchmarks; useful to anyone checking the perception on
surfaces with a known answer. Everything is NumPy (float64) and deterministic given its seed.

A wrinkle is a raised-cosine ridge around a straight crest segment (a "capsule"): at distance
``s`` from the segment the height is ``height * (1 + cos(π s / width))`` for ``s < width``, 0 beyond.
Its inflection lines, the wrinkle contours, lie at ``s = width / 2``, so the paper's triplet
(crest point and the two contour points) has exactly **width** ``width`` and **height**
``height`` (the crest stands ``2 * height`` above the surrounding cloth). The crest (ridge) has
length ``length``, direction ``angle`` (radians, in the image: x = column right, y = row down) and
curvature ``height * π² / width²`` across it.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import ndimage

from jaxcloth.geometry.frame import DepthFrame, intrinsics_matrix

__all__ = [
    "Wrinkle",
    "wrinkle_height",
    "wrinkled_surface",
    "random_wrinkles",
    "top_down_frame",
    "grid_coordinates",
]


@dataclasses.dataclass(frozen=True)
class Wrinkle:
    """One straight wrinkle.

    Attributes:
      center: ``(x, y)`` of the crest's midpoint, metres from the grid centre (x right, y down).
      angle: crest direction, radians, in the image's (x right, y down) frame.
      height: triplet height (crest above the contour line), metres.
      width: triplet width (contour to contour), metres.
      length: crest length, metres.
    """

    center: tuple[float, float] = (0.0, 0.0)
    angle: float = 0.0
    height: float = 0.01
    width: float = 0.04
    length: float = 0.2

    @property
    def crest_curvature(self) -> float:
        """``k_max`` on the crest, 1/m."""
        return self.height * np.pi**2 / self.width**2

    def endpoints(self) -> np.ndarray:
        """``(2, 2)`` crest end points ``(x, y)`` in metres from the grid centre."""
        d = np.array([np.cos(self.angle), np.sin(self.angle)])
        c = np.asarray(self.center, float)
        return np.stack([c - d * self.length / 2, c + d * self.length / 2])


def grid_coordinates(shape: tuple[int, int], spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """``(x, y)`` metres of every cell of a grid, relative to its centre (each ``(H, W)``)."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    return (x - (w - 1) / 2) * spacing, (y - (h - 1) / 2) * spacing


def wrinkle_height(x: np.ndarray, y: np.ndarray, wr: Wrinkle) -> np.ndarray:
    """Height (m) of one wrinkle at points ``(x, y)`` (metres from the grid centre)."""
    d = np.array([np.cos(wr.angle), np.sin(wr.angle)])
    px, py = x - wr.center[0], y - wr.center[1]
    along = np.clip(px * d[0] + py * d[1], -wr.length / 2, wr.length / 2)
    s = np.hypot(px - along * d[0], py - along * d[1])
    return np.where(s < wr.width, wr.height * (1 + np.cos(np.pi * s / wr.width)), 0.0)


def wrinkled_surface(
    shape: tuple[int, int],
    spacing: float,
    wrinkles: list[Wrinkle] | tuple[Wrinkle, ...],
    *,
    combine: str = "max",
    base: float = 0.002,
    garment: tuple[float, float] | None = None,
    noise: float = 0.0,
    seed: int = 0,
) -> np.ndarray:
    """Height map (m) of a garment with wrinkles lying on a table.

    Args:
      shape: grid ``(H, W)``.
      spacing: metres per cell.
      wrinkles: the wrinkles.
      combine: ``"max"`` (overlapping folds, the higher wins) or ``"sum"``.
      base: garment thickness, metres.
      garment: ``(width, height)`` metres of a rectangular garment centred on the grid; None: the
        garment covers the whole grid.
      noise: standard deviation (m) of white Gaussian height noise.
      seed: noise seed.

    Returns:
      ``(H, W)`` float64 heights above the table; 0 off the garment.
    """
    x, y = grid_coordinates(shape, spacing)
    z = np.zeros(shape)
    for wr in wrinkles:
        hw = wrinkle_height(x, y, wr)
        z = np.maximum(z, hw) if combine == "max" else z + hw
    z = z + base
    if garment is not None:
        inside = (np.abs(x) <= garment[0] / 2) & (np.abs(y) <= garment[1] / 2)
        z = np.where(inside, z, 0.0)
    if noise > 0:
        z = z + np.random.default_rng(seed).normal(0.0, noise, shape)
    return z


def random_wrinkles(n: int, seed: int, *, extent: float = 0.3) -> list[Wrinkle]:
    """``n`` random wrinkles (0.5–3 cm high, 2–8 cm wide, 8–25 cm long) within ``±extent/2`` m."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        out.append(
            Wrinkle(
                center=tuple(rng.uniform(-extent / 2, extent / 2, 2)),
                angle=float(rng.uniform(-np.pi / 2, np.pi / 2)),
                height=float(rng.uniform(0.005, 0.03)),
                width=float(rng.uniform(0.02, 0.08)),
                length=float(rng.uniform(0.08, 0.25)),
            )
        )
    return out


def top_down_frame(
    height: np.ndarray,
    spacing: float,
    *,
    camera_height: float = 1.0,
    table_z: float = 0.0,
    noise: float = 0.0,
    seed: int = 0,
    iterations: int = 8,
) -> DepthFrame:
    """Perspective depth frame of a height map seen by a camera looking straight down.

    The camera sits ``camera_height`` above the table (world z up) at the grid centre, its x
    axis along world x (the grid's columns) and its y axis along world −y (the rows), looking
    down −z. Its focal length ``camera_height / spacing`` makes the table sampled at exactly
    ``spacing``: ``height_map`` of the frame recovers ``height`` on the same grid. Depth is
    ray-cast into the bilinearly interpolated height field by a fixed-point iteration.

    Args:
      height: ``(H, W)`` heights (m) above the table.
      spacing: metres per cell of ``height``.
      camera_height: metres above the table.
      table_z: world z of the table top.
      noise: standard deviation (m) of Gaussian depth noise.
      seed: noise seed.
      iterations: ray-casting iterations.

    Returns:
      A :class:`DepthFrame` of the same shape as ``height``.
    """
    h, w = height.shape
    f = camera_height / spacing
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    K = intrinsics_matrix(f, f, cx, cy)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rx, ry = (u - cx) / f, (v - cy) / f  # ray slope per metre of depth
    depth = np.full((h, w), camera_height)
    for _ in range(iterations):
        # the ray hits lateral position depth * (rx, ry); the grid coordinate of that point
        col = cx + depth * rx / spacing
        row = cy + depth * ry / spacing
        hz = ndimage.map_coordinates(height, [row, col], order=1, mode="nearest")
        depth = camera_height - hz
    if noise > 0:
        depth = depth + np.random.default_rng(seed).normal(0.0, noise, depth.shape)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, table_z + camera_height]
    return DepthFrame.from_depth(depth, K, T)

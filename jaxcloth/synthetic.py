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
    "separated_wrinkles",
    "faceted",
    "excess_length",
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


def separated_wrinkles(
    n: int,
    seed: int,
    *,
    extent: float = 0.4,
    height: tuple[float, float] = (0.005, 0.02),
    width: tuple[float, float] = (0.02, 0.06),
    length: tuple[float, float] = (0.1, 0.25),
    gap: float = 0.02,
    tries: int = 2000,
) -> list[Wrinkle]:
    """Up to ``n`` random wrinkles whose footprints stay ``gap`` metres apart (ground truth that
    matches one to one). Heights, widths and lengths (m) are drawn uniformly from the ranges,
    lengths at least twice the width; crests lie within ``±extent/2`` m of the centre. Fewer
    than ``n`` come back when ``tries`` draws cannot place them all."""
    rng = np.random.default_rng(seed)
    out: list[Wrinkle] = []
    for _ in range(tries):
        if len(out) == n:
            break
        w = float(rng.uniform(*width))
        wr = Wrinkle(
            center=tuple(rng.uniform(-extent / 2, extent / 2, 2)),
            angle=float(rng.uniform(-np.pi / 2, np.pi / 2)),
            height=float(rng.uniform(*height)),
            width=w,
            length=float(max(rng.uniform(*length), 2 * w)),
        )
        if np.abs(wr.endpoints()).max() > extent / 2 + wr.width:
            continue
        if all(_segment_distance(wr.endpoints(), o.endpoints()) > wr.width + o.width + gap for o in out):
            out.append(wr)
    return out


def _segment_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance (m) between 2-D segments ``a`` and ``b`` (each ``(2, 2)``)."""

    def point_seg(p, s):
        d = s[1] - s[0]
        t = np.clip(np.dot(p - s[0], d) / max(np.dot(d, d), 1e-18), 0.0, 1.0)
        return float(np.hypot(*(p - s[0] - t * d)))

    def cross(o, p, q):
        return (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0])

    if (
        cross(a[0], a[1], b[0]) * cross(a[0], a[1], b[1]) < 0
        and cross(b[0], b[1], a[0]) * cross(b[0], b[1], a[1]) < 0
    ):
        return 0.0
    return min(point_seg(a[0], b), point_seg(a[1], b), point_seg(b[0], a), point_seg(b[1], a))


def excess_length(wr: Wrinkle, n: int = 4001) -> float:
    """The wrinkle's ``G − E`` (m): arc length across the crest between its two contours (the
    inflection lines at ``s = ±width/2``) minus their distance ``width``; the pull distance of
    :func:`~jaxcloth.geometry.perceive` is ``coeff_spring`` times this."""
    s = np.linspace(-wr.width / 2, wr.width / 2, n)
    dz = -wr.height * np.pi / wr.width * np.sin(np.pi * np.abs(s) / wr.width)
    f = np.sqrt(1 + dz**2)
    return float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(s)) - wr.width)


def faceted(
    height: np.ndarray, spacing: float, *, facet: float = 0.02, diagonal: str = "rising", sample=None
) -> np.ndarray:
    """A height map (m) made of flat triangles, like a rendered cloth mesh.

    The surface ``sample(x, y)`` (metres from the grid centre, x right, y down; default: the
    bilinear interpolation of ``height``) is sampled on a square vertex grid of pitch ``facet``
    (m) through the grid centre, and each square is split along one diagonal: ``"rising"`` (from
    its lower-left to its upper-right corner in the image), ``"falling"`` (the other one) or
    ``"alternate"`` (a chequerboard of both, like :func:`envs.garments.garment_mesh`). Within a
    triangle the height is linear, so the curvature lives on the edges between facets.

    Returns:
      ``(H, W)`` float64 heights on the grid of ``height`` (``spacing`` m per cell).
    """
    if diagonal not in ("rising", "falling", "alternate"):
        raise ValueError(f"diagonal must be 'rising', 'falling' or 'alternate', got {diagonal!r}")
    if not facet > 2 * spacing:
        raise ValueError(f"facet ({facet} m) must span more than two cells of {spacing} m")
    x, y = grid_coordinates(height.shape, spacing)
    if sample is None:

        def sample(px, py):
            h, w = height.shape
            rc = [py / spacing + (h - 1) / 2, px / spacing + (w - 1) / 2]
            return ndimage.map_coordinates(height, rc, order=1, mode="nearest")

    fi, fj = x / facet, y / facet
    i, j = np.floor(fi), np.floor(fj)
    u, v = fi - i, fj - j  # position in the square, v down

    def corner(di, dj):
        return sample((i + di) * facet, (j + dj) * facet)

    z00, z10, z01, z11 = corner(0, 0), corner(1, 0), corner(0, 1), corner(1, 1)
    # "falling" joins (0, 0) (top left) and (1, 1); "rising" joins (0, 1) (bottom left) and (1, 0)
    falling = np.full(x.shape, diagonal == "falling")
    if diagonal == "alternate":
        falling = (i + j).astype(int) % 2 == 0
    upper = u >= v  # above the falling diagonal
    zf = np.where(upper, z00 + u * (z10 - z00) + v * (z11 - z10), z00 + v * (z01 - z00) + u * (z11 - z01))
    left = u + v <= 1  # above-left of the rising diagonal
    zr = np.where(
        left, z00 + u * (z10 - z00) + v * (z01 - z00), z11 + (1 - u) * (z01 - z11) + (1 - v) * (z10 - z11)
    )
    return np.where(falling, zf, zr)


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

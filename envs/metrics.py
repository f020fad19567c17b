"""Cloth-flattening metrics, batched over worlds (REFERENCE §5).

* **coverage**: the area the garment's top-down projection covers on the table divided by its
  flat area (SoftGym, FlingBot): the triangles' projected areas (exact) less the area where
  layers of cloth overlap, counted on a grid of table cells (:class:`CoverageGrid`);
* **normalized improvement**: ``(C_t − C_0) / (C_max − C_0)`` with ``C_max = 1`` (SoftGym, VCD);
* **IoU** of the covered mask with the flat garment's mask where the scene laid it out;
* **max wrinkle height**: the highest vertex above the resting cloth (table top + flex radius), m.

What is wrong with the cloth, and whether it is truly flat, is :mod:`envs.flatness`'s.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "CoverageGrid",
    "coverage",
    "overlap_area",
    "triangle_areas",
    "normalized_improvement",
    "iou_with_flat",
    "max_wrinkle_height",
]


class CoverageGrid:
    """A raster of the table plane for one scene (cell size ``cell`` m).

    A triangle covers the cells whose centres lie in its top-down projection, by a half-open
    rule (a centre on an edge two triangles share belongs to exactly one of them), so the mesh's
    triangles partition the cells they cover and :meth:`layers` counts the layers of cloth over
    each cell exactly where the cloth lies in one layer. Sampling at the centres is unbiased:
    the covered area of a garment lying flat is its area to within half a cell along its outline.
    """

    def __init__(self, scene, cell: float = 0.00125, margin: float = 0.6):
        self.scene = scene
        self.cell = cell
        c = scene.flat_positions[:, :2].mean(0)
        self.origin = c - margin
        self.size = int(np.ceil(2 * margin / cell))
        self.triangles = scene.mesh.triangles
        self.flat_area = scene.mesh.area
        self.flat_mask = self.masks(scene.flat_positions[None])[0]

    def layers(self, vertices: np.ndarray) -> np.ndarray:
        """``(n, S, S)`` int: how many triangles of each world's cloth ``vertices`` ``(n, V, 3)``
        m cover each cell (row = y, column = x)."""
        s = self.size
        out = np.empty((len(vertices), s, s), np.int32)
        for w, v in enumerate(vertices):
            out[w] = np.bincount(self._cells(np.asarray(v, float)), minlength=s * s).reshape(s, s)
        return out

    def masks(self, vertices: np.ndarray) -> np.ndarray:
        """``(n, S, S)`` bool covered cells of each world's cloth ``vertices`` ``(n, V, 3)`` m."""
        return self.layers(vertices) > 0

    def _cells(self, v: np.ndarray) -> np.ndarray:
        """Flat indices of the cells each triangle of ``v`` ``(V, 3)`` covers (with repeats)."""
        s = self.size
        p = (v[:, :2] - self.origin) / self.cell - 0.5  # cell (row j, column i) is centred at (i, j)
        t = p[self.triangles]  # (T, 3, 2)
        # each triangle's corners by (y, x): every edge is then taken from the same end in both
        # triangles that share it, so both compute its crossings to the same bits
        order = np.lexsort((t[..., 0], t[..., 1]), axis=-1)
        t = np.take_along_axis(t, order[..., None], axis=1)
        y0, y1, y2 = t[:, 0, 1], t[:, 1, 1], t[:, 2, 1]
        r0 = np.clip(np.ceil(y0), 0, s).astype(np.int64)
        r2 = np.clip(np.ceil(y2), 0, s).astype(np.int64)
        rows = np.maximum(r2 - r0, 0)
        tri = np.repeat(np.arange(len(t)), rows)
        j = (np.arange(rows.sum()) - np.repeat(np.cumsum(rows) - rows, rows) + r0[tri]).astype(float)

        def cross(a, b):  # x where row j crosses the edge from corner a to corner b of tri
            ta, tb = t[tri, a], t[tri, b]
            dy = tb[:, 1] - ta[:, 1]
            return ta[:, 0] + (j - ta[:, 1]) * (tb[:, 0] - ta[:, 0]) / np.where(dy > 0, dy, 1.0)

        x_long = cross(0, 2)
        x_short = np.where(j < y1[tri], cross(0, 1), cross(1, 2))
        c0 = np.clip(np.ceil(np.minimum(x_long, x_short)), 0, s).astype(np.int64)
        c1 = np.clip(np.ceil(np.maximum(x_long, x_short)), 0, s).astype(np.int64)
        cols = np.maximum(c1 - c0, 0)
        start = j.astype(np.int64) * s + c0
        return np.repeat(start - np.cumsum(cols) + cols, cols) + np.arange(cols.sum())


def triangle_areas(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(a, p)``, each ``(n, T)`` m²: the area of each triangle of the worlds' meshes
    ``vertices`` ``(n, V, 3)`` m (``triangles`` ``(T, 3)`` vertex indices), and of its
    projection onto the table plane (z up)."""
    v = np.asarray(vertices, float)
    if v.ndim != 3 or v.shape[-1] != 3:
        raise ValueError(f"vertices must be (n, V, 3) metres, got shape {v.shape}")
    t = v[:, triangles]  # (n, T, 3, 3)
    cross = np.cross(t[:, :, 1] - t[:, :, 0], t[:, :, 2] - t[:, :, 0])
    return 0.5 * np.linalg.norm(cross, axis=-1), 0.5 * np.abs(cross[..., 2])


def overlap_area(grid: CoverageGrid, vertices: np.ndarray) -> np.ndarray:
    """``(n,)`` m²: the table area under more than one layer of cloth, each layer past the first
    counted (``∫ max(layers − 1, 0)``, from :meth:`CoverageGrid.layers`)."""
    extra = np.maximum(grid.layers(vertices) - 1, 0)
    return extra.reshape(len(extra), -1).sum(1) * grid.cell**2


def coverage(grid: CoverageGrid, vertices: np.ndarray) -> np.ndarray:
    """``(n,)`` covered area / flat area. The covered area is the sum of the triangles'
    projected areas (exact) less the area their layers overlap (:func:`overlap_area`), which is
    the union of the projections with the raster's error confined to where layers overlap."""
    _, p = triangle_areas(vertices, grid.triangles)
    return (p.sum(1) - overlap_area(grid, vertices)) / grid.flat_area


def normalized_improvement(c_t: np.ndarray, c_0: np.ndarray, c_max: float = 1.0) -> np.ndarray:
    """``(C_t − C_0) / (C_max − C_0)``; 0 where the start was already at ``C_max``."""
    c_t, c_0 = np.asarray(c_t, float), np.asarray(c_0, float)
    den = c_max - c_0
    return np.where(den > 1e-9, (c_t - c_0) / np.where(den > 1e-9, den, 1.0), 0.0)


def iou_with_flat(grid: CoverageGrid, vertices: np.ndarray) -> np.ndarray:
    """``(n,)`` IoU of the covered mask with the flat garment's mask (same place on the table)."""
    m = grid.masks(vertices)
    f = grid.flat_mask[None]
    inter = (m & f).reshape(len(m), -1).sum(1)
    union = (m | f).reshape(len(m), -1).sum(1)
    return inter / np.maximum(union, 1)


def max_wrinkle_height(scene, vertices: np.ndarray) -> np.ndarray:
    """``(n,)`` highest vertex above the resting cloth (table top + flex radius), m."""
    return np.max(vertices[..., 2], axis=-1) - scene.rest_z

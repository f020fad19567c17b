"""Cloth-flattening metrics, batched over worlds (REFERENCE §5).

* **coverage**: the area the garment's top-down projection covers on the table divided by its
  flat area (SoftGym, FlingBot): every mesh triangle is rasterised onto a table grid on its own
  (OpenCV convex-polygon filling with sub-pixel vertices; one polygon fill of all triangles would
  cancel where layers overlap) and the covered cells counted;
* **normalized improvement**: ``(C_t − C_0) / (C_max − C_0)`` with ``C_max = 1`` (SoftGym, VCD);
* **IoU** of the covered mask with the flat garment's mask where the scene laid it out;
* **max wrinkle height**: the highest vertex above the resting cloth, m;
* **flat by the simulator** (:func:`truly_flat`, the records' ``rni_true``): the max wrinkle
  height within :data:`FLAT_HEIGHT_TOLERANCE` (3 mm) of the same garment lying flat, and
  coverage ≥ :data:`FLAT_COVERAGE` (0.98). The flat garment's own max height is the baseline:
  ``rest_z`` is where its vertices rest, so the baseline is 0 by construction
  (``tests/test_envs.py`` checks a settled flat towel within 0.3 mm of it).
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = [
    "CoverageGrid",
    "FLAT_COVERAGE",
    "FLAT_HEIGHT_TOLERANCE",
    "coverage",
    "normalized_improvement",
    "iou_with_flat",
    "max_wrinkle_height",
    "truly_flat",
]

#: the simulator's flatness: the highest vertex at most this above the flat garment's, m
FLAT_HEIGHT_TOLERANCE = 0.003
#: ... and at least this coverage
FLAT_COVERAGE = 0.98

_SHIFT = 4  # OpenCV fixed-point bits for sub-pixel polygon vertices


class CoverageGrid:
    """A raster of the table plane for one scene (cell size ``cell`` m)."""

    def __init__(self, scene, cell: float = 0.00125, margin: float = 0.6):
        self.scene = scene
        self.cell = cell
        c = scene.flat_positions[:, :2].mean(0)
        self.origin = c - margin
        self.size = int(np.ceil(2 * margin / cell))
        self.triangles = scene.mesh.triangles
        self.flat_area = scene.mesh.area
        self.flat_mask = self.masks(scene.flat_positions[None])[0]

    def masks(self, vertices: np.ndarray) -> np.ndarray:
        """``(n, S, S)`` bool covered cells of each world's cloth ``vertices`` ``(n, V, 3)``."""
        out = np.zeros((len(vertices), self.size, self.size), np.uint8)
        for i, v in enumerate(vertices):
            # cell i spans [i, i + 1) cells from the origin: its centre is at i + 0.5
            pix = np.round(((v[:, :2] - self.origin) / self.cell - 0.5) * (1 << _SHIFT)).astype(np.int32)
            img = out[i]
            for tri in pix[self.triangles]:  # (3, 2) each
                cv2.fillConvexPoly(img, tri, 1, lineType=cv2.LINE_8, shift=_SHIFT)
        return out.astype(bool)


def coverage(grid: CoverageGrid, vertices: np.ndarray) -> np.ndarray:
    """``(n,)`` covered area / flat area."""
    m = grid.masks(vertices)
    return m.reshape(len(m), -1).sum(1) * grid.cell**2 / grid.flat_area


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


def truly_flat(scene, vertices: np.ndarray, cover: np.ndarray) -> np.ndarray:
    """``(n,)`` bool: flat by the simulator's own measure (module docstring) for worlds'
    ``vertices`` ``(n, V, 3)`` m and their ``cover`` ``(n,)`` (:func:`coverage`)."""
    height = max_wrinkle_height(scene, vertices)
    return (height <= FLAT_HEIGHT_TOLERANCE) & (np.asarray(cover) >= FLAT_COVERAGE)

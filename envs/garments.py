"""Garments as triangulated flex meshes from parametric outlines.

Each garment is a flat outline (a polygon in metres, x to the right, y away from the robot), a
size scale and cloth parameters for MuJoCo's flex. The mesh is the regular grid of vertices
inside the outline, triangulated cell by cell, with the spacing chosen so that the garment has
about ``resolution²`` vertices (the "25 × 25-vertex equivalent" default), so every garment costs
about the same to simulate.

Outlines (adult, typical sizes; measured flat):

* **towel**: 0.50 × 0.50 m square (the paper's square towel);
* **t-shirt**: chest 0.44 m, body length 0.62 m, short sleeves 0.14 m long and 0.16 m wide, neck
  0.16 m wide and 0.07 m deep (a small adult size: 0.72 m across the sleeves, so that it lies
  flat on the cell's 0.8 m table);
* **shorts**: waist 0.40 m, length 0.50 m, legs 0.28 m wide at the hem, crotch 0.28 m below the
  waist.

The grasping experiment's categories share these outlines with other sizes and cloth (ours,
documented here): **shirt** = t-shirt outline ×1.02, stiffer and thinner (cotton shirting);
**sweater** = t-shirt ×1.04, thicker, softer, heavier (knit); **jacket** = t-shirt ×1.06, stiff
and heavy; **jeans** = shorts outline ×1.20, stiff and heavy denim. All fit the 0.8 m table.
Stiffness is the flex Young's modulus of the bending model; "yield" is the plastic bending
threshold that keeps wrinkles (DESIGN §3).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = ["GarmentSpec", "GarmentMesh", "GARMENTS", "garment", "garment_mesh", "outline"]


@dataclasses.dataclass(frozen=True)
class GarmentSpec:
    """A garment category: outline, scale and cloth parameters (SI units).

    Attributes:
      name: registry name.
      outline: name of the parametric outline ("towel", "tshirt", "shorts").
      scale: size factor applied to the outline.
      mass: total mass, kg.
      young: Young's modulus of the bending model, Pa (DESIGN §3: 2e5 for a towel).
      thickness: cloth thickness, m.
      yield_strain: plastic bending yield (DESIGN §3: 0.005 keeps wrinkles).
      friction: sliding friction with the table.
    """

    name: str
    outline: str
    scale: float = 1.0
    mass: float = 0.15
    young: float = 2e5
    thickness: float = 0.002
    yield_strain: float = 0.005
    friction: float = 0.6


GARMENTS: dict[str, GarmentSpec] = {
    g.name: g
    for g in (
        GarmentSpec("towel", "towel", 1.0, mass=0.15, young=2e5, thickness=0.002),
        GarmentSpec("tshirt", "tshirt", 1.0, mass=0.16, young=1.5e5, thickness=0.0015),
        GarmentSpec("shorts", "shorts", 1.0, mass=0.20, young=2.5e5, thickness=0.002),
        GarmentSpec("shirt", "tshirt", 1.02, mass=0.20, young=3e5, thickness=0.0012),
        GarmentSpec("sweater", "tshirt", 1.04, mass=0.35, young=1e5, thickness=0.003),
        GarmentSpec("jacket", "tshirt", 1.06, mass=0.45, young=5e5, thickness=0.003),
        GarmentSpec("jeans", "shorts", 1.20, mass=0.45, young=5e5, thickness=0.0025),
    )
}


def garment(name: str) -> GarmentSpec:
    """The registered garment ``name``."""
    try:
        return GARMENTS[name]
    except KeyError:
        raise ValueError(f"unknown garment {name!r}; registered: {sorted(GARMENTS)}") from None


def outline(name: str, scale: float = 1.0) -> np.ndarray:
    """``(M, 2)`` polygon (metres, counter-clockwise, centred on its bounding box)."""
    if name == "towel":
        p = np.array([[-0.25, -0.25], [0.25, -0.25], [0.25, 0.25], [-0.25, 0.25]])
    elif name == "tshirt":
        cw, bl, sl, sw, nw, nd = 0.44, 0.62, 0.14, 0.16, 0.16, 0.07
        top = bl / 2
        sh = top - 0.02  # shoulder line, slightly below the collar
        p = np.array(
            [
                [-cw / 2, -top],
                [cw / 2, -top],  # hem
                [cw / 2, sh - sw],
                [cw / 2 + sl, sh - sw + 0.03],  # armpit, sleeve end (lower)
                [cw / 2 + sl, sh + 0.03],
                [nw / 2, top],  # sleeve end (upper), shoulder to neck
                [0.0, top - nd],
                [-nw / 2, top],  # collar
                [-cw / 2 - sl, sh + 0.03],
                [-cw / 2 - sl, sh - sw + 0.03],
                [-cw / 2, sh - sw],
            ]
        )
    elif name == "shorts":
        ww, ln, hem, crotch = 0.40, 0.50, 0.28, 0.28
        top = ln / 2
        half_hem = max(hem, ww / 2)
        p = np.array(
            [
                [-ww / 2, top],
                [-half_hem - 0.02, -top],
                [-0.02, -top],  # left leg
                [0.0, top - crotch],  # crotch
                [0.02, -top],
                [half_hem + 0.02, -top],
                [ww / 2, top],  # right leg, waist
            ]
        )
        p = p[::-1]
    else:
        raise ValueError(f"unknown outline {name!r}")
    p = p * scale
    p = p - (p.max(0) + p.min(0)) / 2
    if _signed_area(p) < 0:
        p = p[::-1]
    return p


def _signed_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _inside(poly: np.ndarray, pts: np.ndarray, eps: float) -> np.ndarray:
    """Points inside (or within ``eps`` of) the polygon."""
    from matplotlib.path import Path

    return Path(poly).contains_points(pts, radius=eps) | Path(poly[::-1]).contains_points(pts, radius=eps)


@dataclasses.dataclass(frozen=True)
class GarmentMesh:
    """A flat garment mesh.

    Attributes:
      vertices: ``(V, 3)`` flat positions, metres (z = 0), centred on the outline's box.
      triangles: ``(T, 3)`` int vertex indices, counter-clockwise seen from +z.
      texcoord: ``(V, 2)`` in [0, 1].
      spacing: grid spacing, m.
      grid_shape: ``(rows, cols)`` of the grid, when the garment is a full rectangle, else None.
      outline: ``(M, 2)`` polygon.
      area: flat area, m² (sum of triangle areas).
      boundary: ``(V,)`` bool, vertices on the mesh boundary.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    texcoord: np.ndarray
    spacing: float
    grid_shape: tuple[int, int] | None
    outline: np.ndarray
    area: float
    boundary: np.ndarray


def garment_mesh(spec: GarmentSpec | str, resolution: int = 25, diagonal: str = "alternate") -> GarmentMesh:
    """Triangulated flat mesh of a garment with about ``resolution²`` vertices.

    ``diagonal`` splits each grid square: ``"alternate"`` (a chequerboard of both diagonals,
    the default: the mesh is symmetric under reflections), ``"rising"`` (every square from its
    (−x, −y) corner to its (+x, +y) corner) or ``"falling"`` (the other diagonal everywhere).
    """
    spec = garment(spec) if isinstance(spec, str) else spec
    if diagonal not in ("alternate", "rising", "falling"):
        raise ValueError(f"diagonal must be 'alternate', 'rising' or 'falling', got {diagonal!r}")
    if resolution < 3:
        raise ValueError(f"resolution must be >= 3 vertices per side, got {resolution}")
    poly = outline(spec.outline, spec.scale)
    area = abs(_signed_area(poly))
    lo, hi = poly.min(0), poly.max(0)
    if spec.outline == "towel":
        nx = ny = resolution
        xs = np.linspace(lo[0], hi[0], nx)
        ys = np.linspace(lo[1], hi[1], ny)
        spacing = (hi[0] - lo[0]) / (nx - 1)
    else:
        spacing = math.sqrt(area) / (resolution - 1)
        nx = int(math.floor((hi[0] - lo[0]) / spacing)) + 1
        ny = int(math.floor((hi[1] - lo[1]) / spacing)) + 1
        xs = (np.arange(nx) - (nx - 1) / 2) * spacing
        ys = (np.arange(ny) - (ny - 1) / 2) * spacing
    gx, gy = np.meshgrid(xs, ys)  # (ny, nx)
    pts = np.stack([gx.ravel(), gy.ravel()], -1)
    inside = _inside(poly, pts, 0.25 * spacing).reshape(ny, nx)
    idx = -np.ones((ny, nx), int)
    tris = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            c = [(j, i), (j, i + 1), (j + 1, i + 1), (j + 1, i)]  # counter-clockwise (y up)
            ok = [inside[a] for a in c]
            if all(ok):
                # diagonals alternate like a chequerboard: the mesh is symmetric under
                # reflections, so a crest bends the same way at +a and -a (one diagonal
                # everywhere facets crests along one diagonal and not the other)
                if diagonal == "rising" or (diagonal == "alternate" and (i + j) % 2 == 0):
                    tris += [(c[0], c[1], c[2]), (c[0], c[2], c[3])]
                else:
                    tris += [(c[0], c[1], c[3]), (c[1], c[2], c[3])]
            elif sum(ok) == 3:
                tris.append(tuple(q for q, o in zip(c, ok) if o))
    used = sorted({v for t in tris for v in t})
    for n, v in enumerate(used):
        idx[v] = n
    vertices = np.array([[gx[v], gy[v], 0.0] for v in used])
    triangles = np.array([[idx[a], idx[b], idx[c]] for a, b, c in tris], dtype=np.int32)
    e1 = vertices[triangles[:, 1], :2] - vertices[triangles[:, 0], :2]
    e2 = vertices[triangles[:, 2], :2] - vertices[triangles[:, 0], :2]
    tri_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    # boundary vertices: on an edge used by one triangle
    edges = np.sort(
        np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1
    )
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = np.zeros(len(vertices), bool)
    boundary[uniq[counts == 1].ravel()] = True
    tex = (vertices[:, :2] - lo) / np.maximum(hi - lo, 1e-9)
    full = spec.outline == "towel"
    return GarmentMesh(
        vertices=vertices,
        triangles=triangles,
        texcoord=tex,
        spacing=float(spacing),
        grid_shape=(ny, nx) if full else None,
        outline=poly,
        area=float(tri_area.sum()),
        boundary=boundary,
    )

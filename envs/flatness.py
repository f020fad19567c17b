"""The cloth's true flatness from the simulator's mesh: what is wrong with it, as area deficits.

One minus coverage (:func:`envs.metrics.coverage`, the union of the triangles' top-down
projections over the garment's flat area ``A``) splits into three deficits, each a fraction of
``A``, that say what is wrong with the cloth. With ``a_i`` the area of mesh triangle ``i`` now and
``p_i`` the area of its projection onto the table plane:

* **wrinkle deficit** ``Σ (a_i − p_i) / A`` ≥ 0: cloth tilted out of the table plane (wrinkles,
  ridges, cloth hanging over the table's edge). A triangle tilted by ``θ`` loses
  ``a_i (1 − cos θ)``; a ridge that runs across the garment and holds an excess length ``e``
  across it loses ``e / L`` of a garment ``L`` long across the ridge (a 5 mm pull, the paper's
  halting distance, on a 0.5 m towel: 0.01);
* **fold deficit** ``(Σ p_i − U) / A`` ≥ 0 (``U`` the covered area): layers over each other. A
  flap folded flat over the rest of the garment counts its own area once;
* **strain deficit** ``(A − Σ a_i) / A``: cloth missing from its footprint because the mesh itself
  shrank (in-plane compression of the flex; negative where it is stretched).

Their sum is ``1 − coverage`` exactly (the three telescope). The areas ``a_i``, ``p_i`` are
exact; the overlap ``Σ p_i − U`` is counted on the coverage grid's cells
(:func:`envs.metrics.overlap_area`), so the fold deficit's raster error lies only along the
edges of overlapping layers: it is 0 on a garment lying flat.

A fourth measure is the paper's own halting criterion put on the true surface: the
**largest excess length** ``max_excess_length`` (m), the pull the largest wrinkle still needs.
Along the mesh's straight lines (the rows and columns of its grid), a wrinkle is a run of raised
cloth between two points where the cloth lies on the table (within :data:`CONTACT_HEIGHT`); its
excess length is the run's length in 3-D less the length of its projection, what a pull across
it must remove. A ridge across the lines with excess ``e`` gives ``e``; one at 45° to them
``e / √2`` on both. ``max_inner_excess_length`` is the same over the wrinkles that do not reach
the garment's outline (a raised or curled edge is not among them): the paper's heuristic pulls
wrinkles, and its perception drops ridges on the outline (``PerceptionParams.edge_margin``).

A fifth says where the cloth is rather than its shape: ``off_table_share``, the share of the
garment's area (each triangle's area now, over ``A``) whose triangle's centroid lies beyond the
edge of the table top (:attr:`~jaxcloth.policy.cell.CellSpec.table_centre` and ``table_size``):
cloth dragged over the table's edge, which hangs down from it. That cloth is tilted, so it is
also in the wrinkle deficit and, where it hangs, in the excess length; the share names it.

**Truly flat** (:func:`truly_flat`): the largest excess length at most
:data:`FLAT_EXCESS_LENGTH`, 5 mm (the paper's halting distance, which it took from garments a
person had flattened, measured here on the cloth instead of on a sensor's depth), and the fold
deficit at most :data:`FLAT_FOLD_DEFICIT`, 0.001 (a corner about 2 cm on a side folded over,
2.5 cm² of a towel; at the default 25-vertex resolution one mesh triangle is 0.0009 of the
garment, so the smallest fold the mesh can hold passes and any larger does not).
``experiments/true_flatness.py`` measures garments laid and dropped flat and the final states of
flattening episodes against them, and ranks the latter on a contact sheet.
"""

from __future__ import annotations

import numpy as np

from envs.metrics import overlap_area, triangle_areas

__all__ = [
    "DEFICITS",
    "MEASURES",
    "FLAT_EXCESS_LENGTH",
    "FLAT_FOLD_DEFICIT",
    "CONTACT_HEIGHT",
    "mesh_lines",
    "excess_lengths",
    "off_table_share",
    "flatness_measures",
    "truly_flat",
    "FLAWS",
    "flaw",
    "shape_deficit",
    "action_effects",
    "EFFECT_TOLERANCE",
]

#: the deficits' names, as the records' fields carry them
DEFICITS = ("wrinkle_deficit", "fold_deficit", "strain_deficit")
#: every measure of :func:`flatness_measures`
MEASURES = DEFICITS + ("max_excess_length", "max_inner_excess_length", "off_table_share")
#: truly flat: the largest excess length at most this, m (module docstring)
FLAT_EXCESS_LENGTH = 0.005
#: ... and the fold deficit at most this
FLAT_FOLD_DEFICIT = 0.001
#: a vertex at most this above the resting cloth lies on the table: it ends a wrinkle's run, m
#: (a garment lying flat rests within 0.3 mm of it)
CONTACT_HEIGHT = 0.001
#: an action changes the cloth's flatness when its wrinkle + fold deficit moves by more than this:
#: one mesh triangle's share of the garment at the default resolution (``experiments/true_flatness.py``
#: measures how little a resting garment's deficits move)
EFFECT_TOLERANCE = 0.001


def mesh_lines(mesh) -> tuple[np.ndarray, np.ndarray]:
    """The straight lines of a garment's mesh (a :class:`~envs.garments.GarmentMesh`): its rows
    and columns of grid edges, each unbroken run of cloth one line.

    Returns:
      ``(edges (E, 2), line (E,))``: the row and column edges as vertex pairs, each from its
      lower end to its higher (in x for a row, y for a column), in order along their lines; and
      each edge's line, ascending.
    """
    tri = mesh.triangles
    e = np.unique(np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1), axis=0)
    p = mesh.vertices[:, :2] / mesh.spacing  # grid units
    d = p[e[:, 1]] - p[e[:, 0]]
    parts = []
    for axis in (0, 1):  # rows (edges along x), then columns (along y)
        idx = np.flatnonzero((np.abs(d[:, 1 - axis]) < 1e-6) & (np.abs(d[:, axis]) > 0.5))
        pair = np.where((d[idx, axis] > 0)[:, None], e[idx], e[idx][:, ::-1])  # lower end first
        key = np.round(2 * p[pair[:, 0], 1 - axis])  # grid coordinates may be half-integers
        parts.append((np.full(len(idx), axis), key, p[pair[:, 0], axis], pair))
    axis, key, lo, pair = (np.concatenate(x) for x in zip(*parts))
    order = np.lexsort((lo, key, axis))
    axis, key, lo, pair = axis[order], key[order], lo[order], pair[order]
    # a new line where the row or column changes or the run of edges breaks
    new = np.r_[True, (np.diff(axis) != 0) | (np.diff(key) != 0) | (np.diff(lo) > 1.5)]
    return pair, np.cumsum(new) - 1


def excess_lengths(scene, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(largest, inner)``, each ``(n,)`` m: each world's largest excess length (module
    docstring) of the cloth ``vertices`` ``(n, V, 3)`` m of ``scene``'s garment, over all its
    wrinkles and over those that do not reach the garment's outline."""
    edges, line = mesh_lines(scene.mesh)
    v = np.asarray(vertices, float)
    n, ne = len(v), len(edges)
    step = v[:, edges[:, 1]] - v[:, edges[:, 0]]  # (n, E, 3)
    excess = np.linalg.norm(step, axis=-1) - np.linalg.norm(step[..., :2], axis=-1)
    # a wrinkle's run starts at a line's start or where the cloth before it lies on the table
    on_table = v[:, edges[:, 0], 2] - scene.rest_z <= CONTACT_HEIGHT
    start = on_table | np.r_[True, np.diff(line) != 0][None]
    run = np.cumsum(start, axis=1) - 1 + (np.arange(n) * ne)[:, None]  # (n, E), distinct per world
    per_run = np.bincount(run.ravel(), weights=excess.ravel(), minlength=n * ne).reshape(n, ne)
    rim = scene.mesh.boundary[edges].any(1)  # (E,) edges with an end on the outline
    at_rim = np.bincount(run.ravel(), weights=np.broadcast_to(rim, (n, ne)).ravel(), minlength=n * ne)
    inner = np.where(at_rim.reshape(n, ne) > 0, 0.0, per_run)
    return per_run.max(1), inner.max(1)


def off_table_share(scene, vertices: np.ndarray, areas: np.ndarray | None = None) -> np.ndarray:
    """``(n,)``: the share of the garment's flat area lying beyond the table top's edge (module
    docstring) in each world's cloth ``vertices`` ``(n, V, 3)`` m of ``scene``'s garment
    (``areas``: the triangles' areas ``(n, T)`` m² if already computed)."""
    v = np.asarray(vertices, float)
    tri = scene.mesh.triangles
    a = triangle_areas(v, tri)[0] if areas is None else areas
    cell = scene.config.cell
    centroid = v[:, tri, :2].mean(2)  # (n, T, 2)
    half = np.asarray(cell.table_size, float) / 2
    beyond = np.any(np.abs(centroid - np.asarray(cell.table_centre, float)) > half, axis=-1)
    return (a * beyond).sum(1) / scene.mesh.area


def flatness_measures(grid, vertices: np.ndarray, cover: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The worlds' deficits, each ``(n,)`` as a fraction of the flat area, and their largest
    excess length ``(n,)`` m (module docstring).

    Args:
      grid: the scene's :class:`~envs.metrics.CoverageGrid`.
      vertices: ``(n, V, 3)`` the worlds' cloth vertices, m.
      cover: ``(n,)`` their coverage if already computed (:func:`envs.metrics.coverage`).

    Returns:
      ``{"wrinkle_deficit", "fold_deficit", "strain_deficit", "max_excess_length",
      "max_inner_excess_length", "off_table_share"}`` (:data:`MEASURES`), each ``(n,)``; the
      three deficits sum to ``1 − coverage``.
    """
    a, p = triangle_areas(vertices, grid.triangles)
    largest, inner = excess_lengths(grid.scene, vertices)
    flat = grid.flat_area
    fold = (
        p.sum(1) / flat - np.asarray(cover, float)
        if cover is not None
        else overlap_area(grid, vertices) / flat
    )
    return {
        "wrinkle_deficit": (a - p).sum(1) / flat,
        "fold_deficit": fold,
        "strain_deficit": 1.0 - a.sum(1) / flat,
        "max_excess_length": largest,
        "max_inner_excess_length": inner,
        "off_table_share": off_table_share(grid.scene, vertices, a),
    }


def truly_flat(measures: dict) -> np.ndarray:
    """``(n,)`` bool: flat by the cloth (module docstring), from :func:`flatness_measures`'
    result (or any mapping with its ``max_excess_length`` and ``fold_deficit``)."""
    e = np.asarray(measures["max_excess_length"], float)
    f = np.asarray(measures["fold_deficit"], float)
    return (e <= FLAT_EXCESS_LENGTH) & (f <= FLAT_FOLD_DEFICIT)


#: what keeps cloth from being truly flat (:func:`flaw`), in the order they are checked
FLAWS = ("none", "off_table", "fold", "outline", "wrinkle")


def flaw(measures: dict) -> np.ndarray:
    """``(n,)`` str, one of :data:`FLAWS`: what keeps each world's cloth from being truly flat,
    the first that holds of: ``"none"`` (truly flat), ``"off_table"`` (more than
    :data:`EFFECT_TOLERANCE` of the garment beyond the table's edge), ``"fold"`` (a fold deficit
    above :data:`FLAT_FOLD_DEFICIT`), ``"outline"`` (every wrinkle of more than
    :data:`FLAT_EXCESS_LENGTH` reaches the garment's outline: a raised or curled edge or corner),
    ``"wrinkle"`` (one inside the outline). From :func:`flatness_measures`' result or one
    world's values."""
    flat = truly_flat(measures)
    off = np.asarray(measures["off_table_share"], float) > EFFECT_TOLERANCE
    fold = np.asarray(measures["fold_deficit"], float) > FLAT_FOLD_DEFICIT
    inner = np.asarray(measures["max_inner_excess_length"], float) > FLAT_EXCESS_LENGTH
    out = np.select([flat, off, fold, ~inner], list(FLAWS[:4]), FLAWS[4])
    return np.asarray(out, dtype=str)


def shape_deficit(deficits: dict) -> np.ndarray:
    """The wrinkle + fold deficit (what flattening removes; the strain deficit is the flex's
    own), from :func:`flatness_measures`' result or one world's values."""
    return np.asarray(deficits["wrinkle_deficit"], float) + np.asarray(deficits["fold_deficit"], float)


def action_effects(before: np.ndarray, after: np.ndarray, tolerance: float = EFFECT_TOLERANCE) -> np.ndarray:
    """``(k,)`` str, each ``"flatter"``, ``"unchanged"`` or ``"worse"``: what each action did to
    the cloth's wrinkle + fold deficit, from ``before`` to ``after`` (each ``(k,)``), judged
    against ``tolerance``."""
    d = np.asarray(after, float) - np.asarray(before, float)
    return np.where(d < -tolerance, "flatter", np.where(d > tolerance, "worse", "unchanged"))

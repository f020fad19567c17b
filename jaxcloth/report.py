"""The JSON report of one frame's perception (:func:`features_to_json`)."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["features_to_json"]


def _f(x, nd=6):
    return round(float(x), nd)


def features_to_json(
    features, *, source: str = "", notes: list[str] | None = None, mask_method: str = "depth"
) -> dict:
    """The JSON-ready report of one frame's :class:`~jaxcloth.geometry.Features`.

    ``wrinkles`` are sorted by volume (largest first); directions are the principal axis in the
    image (x = column right, y = row down) in degrees in [−90, 90); pixel coordinates are
    ``[x, y]`` on the height-map grid; ``grasp_candidates`` are ranked by flatness priority and
    ``grasp_by_height`` lists the same candidates' indices by height priority; ``garment`` gives
    the garment mask's method (``mask_method``), area (m²), bounding box (grid rows and columns,
    inclusive, −1 if empty), height threshold and noise (m).
    """
    import jax

    f = jax.tree.map(np.asarray, features)  # one transfer per array, not one per element
    hm = f.height_map
    dy, dx = hm.spacing
    px = 0.5 * (dx + dy)
    w = f.wrinkles
    valid = np.asarray(w.valid)
    wrinkles = []
    for i in np.nonzero(valid)[0]:
        ends = np.asarray(w.endpoints[i])
        cen = np.asarray(w.centroid[i])
        wrinkles.append(
            {
                "direction_deg": _f(math.degrees(float(w.direction[i])), 3),
                "length_m": _f(w.length[i]),
                "width_m": _f(w.width[i]),
                "height_m": _f(w.height[i]),
                "volume_m3": _f(w.volume[i], 9),
                "pull_distance_m": _f(w.pull_distance[i]),
                "endpoints_px": [[_f(e[1], 2), _f(e[0], 2)] for e in ends],
                "polynomial": {
                    "coefficients_px": [_f(c / px, 6) for c in np.asarray(w.polynomial[i])],
                    "centroid_px": [_f(cen[0] / dx, 3), _f(cen[1] / dy, 3)],
                    "axis": [_f(a, 6) for a in np.asarray(w.axis[i])],
                    "u_scale_px": _f(w.u_scale[i] / px, 3),
                    "form": "p = centroid + (u·u_scale)·axis + v(u)·axis⊥, v(u) = Σ c_k u^k, u ∈ [-1, 1]",
                    "fit_rmse_px": _f(w.rmse_px[i], 4),
                },
                "n_triplets": int(w.n_triplets[i]),
                "n_ridge_points": int(w.n_points[i]),
            }
        )
    g = f.grasp
    n = int(g.n_valid)
    order = np.asarray(g.by_flatness)[:n]
    rank_h = {int(j): r for r, j in enumerate(np.asarray(g.by_height)[:n])}
    cands = []
    for j in order:
        cands.append(
            {
                "point_m": [_f(v) for v in np.asarray(g.point[j])],
                "normal": [_f(v) for v in np.asarray(g.normal[j])],
                "rotation_deg": _f(math.degrees(float(g.rotation[j])), 3),
                "height_m": _f(g.height[j]),
                "flatness": _f(g.flatness[j]),
                "height_rank": rank_h[int(j)],
            }
        )
    by_height = sorted(range(len(cands)), key=lambda i: cands[i]["height_rank"])
    return {
        "source": source,
        "notes": notes or [],
        "grid": {
            "shape": list(np.asarray(hm.height).shape),
            "spacing_m": [_f(dy, 7), _f(dx, 7)],
            "table_plane": [_f(v) for v in np.asarray(hm.plane)],
            "valid_fraction": _f(np.mean(np.asarray(hm.valid)), 4),
        },
        "garment": {
            "method": mask_method,
            "area_m2": _f(f.segmentation.area),
            "bbox_rows_cols": [int(v) for v in f.segmentation.bbox],
            "threshold_m": _f(f.segmentation.threshold),
            "noise_m": _f(f.segmentation.noise),
        },
        "halt": bool(f.halt),
        "max_pull_distance_m": _f(f.max_pull),
        "wrinkles": wrinkles,
        "grasp_candidates": cands,
        "grasp_by_height": by_height,
        "n_triplets": int(np.sum(np.asarray(f.triplets.valid))),
        "n_ridge_pixels": int(np.sum(np.asarray(f.ridges))),
    }

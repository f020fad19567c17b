"""Perception scored against the truth: found wrinkles matched to true ones, recall, precision, errors.

A found wrinkle matches a true one when its centroid lies within max(true width,
:data:`MATCH_DISTANCE`) of the true crest segment and its direction within :data:`MATCH_ANGLE`;
each truth takes its nearest match, other found wrinkles count against precision.
:func:`summarise` gives recall, precision and, over the matches, the direction, height and width
errors and two pull errors:

* ``pull_rel``: the **pull** against what it must remove, ``|pull − e| / e`` with ``e`` the
  true excess length across the wrinkle (from the mesh: :func:`envs.frame_truth.cross_excess`),
  where the truth has one (``truth["pull_excess"]``), and ``pull_ratio`` its signed form
  ``pull / e`` (above 1: the pull overshoots);
* ``ge_rel``: the measured ``G − E`` (the pull over ``coeff_spring``) against the placed
  profile's excess between its inflection lines (``truth["excess"]``), the measure of the
  perception's length alone.

Truths are dicts of world quantities (metres, radians): ``ends`` ``(2, 2)`` the crest segment's
``(x, y)`` ends, ``direction``, ``height``, ``width``, ``excess`` and optionally ``pull_excess``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MATCH_ANGLE", "MATCH_DISTANCE", "angle_error", "found_wrinkles", "match", "summarise"]

MATCH_ANGLE = 15.0  # degrees
MATCH_DISTANCE = 0.02  # m, at least


def angle_error(a, b):
    """Unsigned difference of two line directions (rad), degrees in [0, 90]."""
    return np.abs((np.rad2deg(a) - np.rad2deg(b) + 90.0) % 180.0 - 90.0)


def _point_segment(p, a, b):
    d = b - a
    t = np.clip(np.dot(p - a, d) / max(np.dot(d, d), 1e-18), 0.0, 1.0)
    return float(np.linalg.norm(p - a - t * d))


def found_wrinkles(features, coeff_spring: float) -> list[dict]:
    """The valid wrinkles of one frame's features in world coordinates: centroid ``(x, y)``,
    direction (rad), height, width (m), ``G − E`` (``excess``, m) and the pull (m)."""
    w = features.wrinkles
    hm = features.height_map
    dy, dx = hm.spacing
    out = []
    for k in np.flatnonzero(np.asarray(w.valid)):
        cx, cy = (float(v) for v in np.asarray(w.centroid[k]))
        p = np.asarray(hm.to_world(cy / dy, cx / dx))
        ax = np.asarray(w.axis[k])
        vec = ax[0] * np.asarray(hm.u_axis) + ax[1] * np.asarray(hm.v_axis)
        pull = float(w.pull_distance[k])
        out.append(
            dict(
                xy=p[:2],
                direction=float(np.arctan2(vec[1], vec[0])),
                height=float(w.height[k]),
                width=float(w.width[k]),
                excess=pull / coeff_spring,
                pull=pull,
            )
        )
    return out


def match(truth: list[dict], found: list[dict]) -> list[tuple[dict, dict | None]]:
    """Each true wrinkle with its nearest matching found one (or None); see the module docstring."""
    pairs, used = [], set()
    for t in truth:
        best, best_d = None, np.inf
        for i, f in enumerate(found):
            if i in used:
                continue
            d = _point_segment(f["xy"], *t["ends"])
            if (
                d <= max(t["width"], MATCH_DISTANCE)
                and angle_error(f["direction"], t["direction"]) <= MATCH_ANGLE
            ):
                if d < best_d:
                    best, best_d = i, d
        if best is not None:
            used.add(best)
        pairs.append((t, None if best is None else found[best]))
    return pairs


def summarise(cases: list[tuple[list[dict], list[dict]]]) -> dict:
    """Recall, precision and error statistics over ``(truth, found)`` cases (module docstring)."""
    n_true = sum(len(t) for t, _ in cases)
    n_found = sum(len(f) for _, f in cases)
    m = [(t, f) for tr, fo in cases for t, f in match(tr, fo) if f is not None]
    dir_err = np.array([angle_error(f["direction"], t["direction"]) for t, f in m])
    h_err = np.array([abs(f["height"] - t["height"]) * 1e3 for t, f in m])
    w_err = np.array([abs(f["width"] - t["width"]) * 1e3 for t, f in m])
    ge_err = np.array([abs(f["excess"] - t["excess"]) / t["excess"] for t, f in m])
    p_ratio = np.array([f["pull"] / t["pull_excess"] for t, f in m if "pull_excess" in t])
    p_err = np.abs(p_ratio - 1.0)

    def q(a, p):
        return float(np.percentile(a, p)) if len(a) else None

    return dict(
        truths=n_true,
        found=n_found,
        matched=len(m),
        recall=len(m) / max(n_true, 1),
        precision=len(m) / max(n_found, 1),
        direction_deg_median=q(dir_err, 50),
        direction_deg_p90=q(dir_err, 90),
        height_mm_median=q(h_err, 50),
        height_mm_p90=q(h_err, 90),
        width_mm_median=q(w_err, 50),
        width_mm_p90=q(w_err, 90),
        pull_rel_median=q(p_err, 50),
        pull_ratio_median=q(p_ratio, 50),
        pull_rel_p90=q(p_err, 90),
        ge_rel_median=q(ge_err, 50),
        ge_rel_p90=q(ge_err, 90),
    )

"""Wrinkles from ridge points: linking, grouping, polynomial fits and Hough splitting (paper §IV-E).

All on a padded list of ``N`` ridge points (static), with static maxima for segments and wrinkles:

The ridge-point graph is ``geometry/ridge_graph.py``, the polynomial ``geometry/polyfit.py``,
the Hough split ``geometry/hough.py``; this module links and groups.

1. **segments**: ridge points are 8-connected through an index image; junctions (crossing number
   ≥ 3 around the pixel) are removed, and the rest is split into connected components by label
   propagation with pointer jumping (JAX, no Python loop over points). Ridge pixels exist only in
   the ridge shape type, so the paper's split at rut and dome junctions happens there already.
2. **linking**: segment ends closer than ``link_distance`` whose outward tangents are opposite
   within ``link_angle`` (and point along the gap) are joined, mutual best matches only; linked
   segments form one wrinkle.
3. **polynomial**: each wrinkle's ridge points are fitted with a 5th-order polynomial
   ``v = Σ c_k u^k`` in its PCA frame (``u`` along the principal axis normalised to [−1, 1],
   ``v`` across it, metres), by weighted least squares; its RMSE is reported in pixels.
4. **Hough splitting** (paper Algorithm 1): a wrinkle whose fit RMSE exceeds ``split_rmse`` is
   transformed to Hough space; the two largest peaks at least ``hough_min_angle`` apart give two
   lines and each point joins the nearer line; the second peak must hold more points than a
   line across a wrinkle can (ours; see :func:`~jaxcloth.geometry.hough.hough_split`).
   Repeated ``split_depth`` times (a split needs a free wrinkle slot); then parts that continue
   each other straight are linked again, which
   reunites the two halves of each wrinkle at a crossing where two crests had bent into each
   other. Ridge points carry sub-pixel positions, so a straight wrinkle's RMSE is far below a
   pixel and the metric threshold separates one wrinkle from two joined ones.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.geometry.hough import hough_split
from jaxcloth.geometry.polyfit import poly_eval, poly_fit, poly_slope
from jaxcloth.geometry.ridge_graph import (
    RidgePoints,
    compact_labels,
    components,
    corner_points,
    crossing_number,
    neighbours,
    select_ridge_points,
)

# RidgePoints, select_ridge_points and the polynomial helpers are re-exported: the pipeline's names
__all__ = [
    "RidgePoints",
    "WrinkleGroups",
    "select_ridge_points",
    "group_wrinkles",
    "poly_fit",
    "poly_eval",
    "poly_slope",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class WrinkleGroups:
    """Wrinkle slot of each ridge point and the per-slot polynomial frames.

    Attributes:
      label: ``(N,)`` int32 wrinkle slot in ``[0, K)``, −1 for points in no wrinkle.
      centroid: ``(K, 2)`` PCA centre ``(x, y)``, metres on the grid.
      axis: ``(K, 2)`` unit principal axis ``(x, y)``.
      u_scale: ``(K,)`` metres mapping ``u`` to [−1, 1].
      coeffs: ``(K, 6)`` polynomial coefficients, lowest order first (metres).
      rmse_px: ``(K,)`` fit RMSE, pixels.
      n_points: ``(K,)`` int32 ridge points per slot.
    """

    label: jnp.ndarray
    centroid: jnp.ndarray
    axis: jnp.ndarray
    u_scale: jnp.ndarray
    coeffs: jnp.ndarray
    rmse_px: jnp.ndarray
    n_points: jnp.ndarray


#: the lowest the surface may sink, as a fraction of the lower crest end's height above the
#: table, along a gap longer than the linking distance that the re-link joins: two crests
#: nearly in line that meet over a saddle, where the surface sinks deeper, stay two wrinkles
CREST_FLOOR = 0.8


def _link_ends(
    label,
    xy,
    tangent_xy,
    n_slots,
    spacing_px,
    link_distance,
    link_angle,
    origin=None,
    whole=False,
    bridge=None,
    free_distance=0.0,
):
    """Join slots (segments or wrinkle parts) whose ends continue each other.

    Each slot's two ends are its extreme points along its mean tangent; an end's outward
    tangent points from the centroid of the slot's points within 6 px to the end. Two ends of
    different slots are candidates when closer than ``link_distance`` (m), their outward tangents
    are opposite within ``link_angle`` (deg), so are the slots' mean directions, and the gap runs
    along both; each end takes its best
    candidate (distance and bend, each against its limit) and only mutual best pairs are joined.

    ``origin`` (S,) forbids joining slots of one origin (the two parts of a Hough split);
    ``whole`` uses each slot's own line (centroid and mean direction) for its ends and outward
    tangents (straight parts).

    ``bridge = (height, spacing, distance, samples)``: a gap longer than ``free_distance`` (m),
    up to ``link_distance`` or, beyond it, up to ``distance`` (m), must keep the surface
    ``height`` (H, W) at :data:`CREST_FLOOR` of the lower end's height or more: the crest
    continues through the gap (over the dome where two crests add up, or under a higher wrinkle
    that occludes this one) instead of ending in flat cloth or in the saddle between two crests.

    Returns the joined labels in [0, N) (the smallest slot of each group), −1 kept.
    """
    s = n_slots
    big = 1e9
    in_slot = (label[None, :] == jnp.arange(s)[:, None]) & (label >= 0)[None, :]  # (S, N)
    wseg = in_slot.astype(jnp.float32)
    cnt = wseg.sum(1)
    px, py = xy[:, 0], xy[:, 1]
    cen_x = (wseg @ px) / jnp.maximum(cnt, 1.0)
    cen_y = (wseg @ py) / jnp.maximum(cnt, 1.0)
    # mean direction from the doubled-angle tangents (sign-free average)
    tx, ty = tangent_xy[:, 0], tangent_xy[:, 1]
    ang = 0.5 * jnp.arctan2(wseg @ (2 * tx * ty), wseg @ (tx * tx - ty * ty))
    sdx, sdy = jnp.cos(ang), jnp.sin(ang)
    # (S, N) planes throughout (XLA:CPU is slow on trailing axes of 2)
    rel_x = px[None, :] - cen_x[:, None]
    rel_y = py[None, :] - cen_y[:, None]
    proj = rel_x * sdx[:, None] + rel_y * sdy[:, None]
    i_lo = jnp.argmin(jnp.where(in_slot, proj, big), axis=1)
    i_hi = jnp.argmax(jnp.where(in_slot, proj, -big), axis=1)
    if whole:  # ends on each part's own line (its points near a junction may bend away)
        p_lo = jnp.take_along_axis(proj, i_lo[:, None], 1)[:, 0]
        p_hi = jnp.take_along_axis(proj, i_hi[:, None], 1)[:, 0]
        ends_x = jnp.concatenate([cen_x + p_lo * sdx, cen_x + p_hi * sdx])
        ends_y = jnp.concatenate([cen_y + p_lo * sdy, cen_y + p_hi * sdy])
    else:
        ends_x = jnp.concatenate([px[i_lo], px[i_hi]])
        ends_y = jnp.concatenate([py[i_lo], py[i_hi]])
    local_r2 = (6.0 * spacing_px) ** 2

    def outward(e_idx, sign):
        ex, ey = px[e_idx], py[e_idx]
        near = in_slot & ((px[None, :] - ex[:, None]) ** 2 + (py[None, :] - ey[:, None]) ** 2 < local_r2)
        wn = near.astype(jnp.float32)
        nn = jnp.maximum(wn.sum(1), 1.0)
        vx, vy = ex - (wn @ px) / nn, ey - (wn @ py) / nn
        nv = jnp.sqrt(vx * vx + vy * vy)
        ok = nv > 1e-9
        return (
            jnp.where(ok, vx / jnp.maximum(nv, 1e-12), sign * sdx),
            jnp.where(ok, vy / jnp.maximum(nv, 1e-12), sign * sdy),
        )

    if whole:
        to_x, to_y = jnp.concatenate([-sdx, sdx]), jnp.concatenate([-sdy, sdy])
    else:
        (lx, ly), (hx, hy) = outward(i_lo, -1.0), outward(i_hi, 1.0)
        to_x, to_y = jnp.concatenate([lx, hx]), jnp.concatenate([ly, hy])
    end_ok = jnp.concatenate([cnt > 0, cnt > 0])
    end_slot = jnp.concatenate([jnp.arange(s), jnp.arange(s)])
    gx = ends_x[None, :] - ends_x[:, None]  # (2S, 2S): from end i to end j
    gy = ends_y[None, :] - ends_y[:, None]
    dist = jnp.sqrt(gx * gx + gy * gy)
    cos_lim = jnp.cos(jnp.deg2rad(link_angle))
    anti = -(to_x[:, None] * to_x[None, :] + to_y[:, None] * to_y[None, :])  # 1: straight continuation
    # ... and the two slots' mean directions agree too (the ends of two crests that bend into
    # each other at a crossing continue each other locally, their lines do not)
    e_dx, e_dy = sdx[end_slot], sdy[end_slot]
    line_cos = jnp.abs(e_dx[:, None] * e_dx[None, :] + e_dy[:, None] * e_dy[None, :])
    # the gap must run along both tangents: the far end lies close to each end's tangent line
    # (ends may also overlap a little, when the gap is backwards)
    lat_i = jnp.abs(gx * to_y[:, None] - gy * to_x[:, None])
    lat_j = jnp.abs(gx * to_y[None, :] - gy * to_x[None, :])
    lat_tol = jnp.maximum(
        jnp.maximum(2.5 * spacing_px, link_distance / 6), dist * jnp.sin(jnp.deg2rad(link_angle))
    )
    ahead = gx * to_x[:, None] + gy * to_y[:, None] > -6.0 * spacing_px
    aligned = (lat_i <= lat_tol) & (lat_j <= lat_tol) & ahead
    reach = dist < link_distance
    scale = link_distance
    if bridge is not None:
        height, (dy, dx), bridge_distance, samples = bridge
        h_img, w_img = height.shape
        flat_h = height.reshape(-1)

        def h_at(x, y):  # nearest cell, clamped
            r = jnp.clip(jnp.round(y / dy), 0, h_img - 1).astype(jnp.int32)
            c = jnp.clip(jnp.round(x / dx), 0, w_img - 1).astype(jnp.int32)
            return flat_h[r * w_img + c]

        h_end = h_at(ends_x, ends_y)
        floor_h = CREST_FLOOR * jnp.minimum(h_end[:, None], h_end[None, :])
        lowest = jnp.full(dist.shape, jnp.inf, height.dtype)
        for t in np.linspace(0.0, 1.0, samples + 2)[1:-1]:
            lowest = jnp.minimum(lowest, h_at(ends_x[:, None] + t * gx, ends_y[:, None] + t * gy))
        continues = (lowest >= floor_h) & (floor_h > 0)
        # a longer gap where the surface sinks is a saddle between two crests
        reach = (reach & ((dist < free_distance) | continues)) | ((dist < bridge_distance) & continues)
        scale = jnp.maximum(link_distance, bridge_distance)  # bridge_distance 0: plain links
    cand = (
        end_ok[:, None]
        & end_ok[None, :]
        & (end_slot[:, None] != end_slot[None, :])
        & reach
        & (True if origin is None else (origin[end_slot][:, None] != origin[end_slot][None, :]))
        & (anti > cos_lim)
        & (line_cos > cos_lim)
        & aligned
    )
    cost = jnp.where(cand, dist / scale + (1 - anti) / (1 - cos_lim + 1e-6), big)
    best = jnp.argmin(cost, axis=1)
    has = jnp.min(cost, axis=1) < big
    mutual = has & has[best] & (best[best] == jnp.arange(2 * s))
    side = jnp.concatenate([jnp.zeros(s, jnp.int32), jnp.ones(s, jnp.int32)])
    slot_nbr = (
        jnp.full((s, 2), -1, jnp.int32)
        .at[end_slot, side]
        .set(jnp.where(mutual, end_slot[best], -1).astype(jnp.int32))
    )
    comp = components(slot_nbr, cnt > 0, max_rounds=s)
    return jnp.where(label >= 0, comp[jnp.clip(label, 0, s - 1)], -1)


def group_wrinkles(
    points: RidgePoints,
    xy: jnp.ndarray,
    tangent_xy: jnp.ndarray,
    spacing: tuple[float, float],
    *,
    max_segments: int,
    max_wrinkles: int,
    link_distance: float,
    link_angle: float,
    split_rmse: float,
    hough_min_angle: float,
    split_depth: int,
    min_points: int,
    hough_angles: int = 60,
    corner_radius: float = 0.0,
    height: jnp.ndarray | None = None,
    bridge_distance: float = 0.0,
) -> WrinkleGroups:
    """Segments, links and Hough-split wrinkles of ridge points.

    Args:
      points: the ridge points (their integer pixels define the 8-neighbour graph).
      xy: ``(N, 2)`` sub-pixel point positions ``(x, y)``, metres on the grid.
      tangent_xy: ``(N, 2)`` unit ridge tangent ``(x, y)`` (⟂ the max-curvature direction).
      spacing: ``(dy, dx)`` metres per pixel.
      max_segments, max_wrinkles: static slot counts.
      link_distance: metres between ends that may be linked.
      link_angle: degrees of tangent disagreement allowed when linking (and between
        neighbouring points of one segment).
      split_rmse: polynomial fit RMSE (metres) above which a wrinkle is Hough-split.
      hough_min_angle: degrees between the two Hough peaks.
      split_depth: static number of splitting rounds; after them, split parts that continue
        each other straight (the two halves of one wrinkle across a crossing) are re-linked.
      min_points: ridge points a wrinkle needs.
      hough_angles: static number of Hough angle bins over 180°.
      corner_radius: static, metres: a ridge point where the tangents of the ridge points
        within this radius spread over more than ``link_angle`` is a corner and, like a
        junction, ends its segment (0: off). This cuts two crests that bend into each other at
        a crossing (the ridge pixels there form two rounded V's, not an X with a junction); a
        smoothly curved crest is cut only where its radius of curvature is below about
        ``2 · corner_radius / link_angle`` (3.4 cm for 7.5 mm and 25°).
      height, bridge_distance: the height map (H, W), m, and a distance, m: the final re-link
        also joins straight parts up to ``bridge_distance`` apart when the crest continues over
        the gap (see :func:`_link_ends`); off without a height map or at distance 0.

    Returns:
      :class:`WrinkleGroups`.
    """
    dy, dx = spacing
    spacing_px = 0.5 * (dx + dy)
    n = points.rc.shape[0]
    k = max_wrinkles
    nbr = neighbours(points)
    junction = crossing_number(points, nbr) >= 3
    cos_lim = jnp.cos(jnp.deg2rad(link_angle))
    tx, ty = tangent_xy[:, 0], tangent_xy[:, 1]
    if corner_radius > 0:
        junction = junction | corner_points(
            points, tx, ty, int(round(corner_radius / spacing_px)), jnp.deg2rad(link_angle)
        )
    active = points.valid & ~junction
    # neighbours join one segment only if their ridge tangents agree: cuts sharp bends
    nb = jnp.clip(nbr, 0, n - 1)
    agree = jnp.abs(tx[nb] * tx[:, None] + ty[nb] * ty[:, None]) > cos_lim
    seg = components(nbr, active, edge_ok=agree)
    seg_slot = compact_labels(seg, active.astype(jnp.float32), max_segments)
    label = _link_ends(
        seg_slot,
        xy,
        tangent_xy,
        max_segments,
        spacing_px,
        link_distance,
        link_angle,
    )
    label = compact_labels(label, (label >= 0).astype(jnp.float32), k)

    def fit_all(label):
        w = (label[None, :] == jnp.arange(k)[:, None]).astype(jnp.float32)  # (K, N)
        c, axis, u_scale, coeffs, _, _, resid = poly_fit(xy, w)
        npts = w.sum(1)
        rmse = jnp.sqrt(jnp.sum(w * resid**2, 1) / jnp.maximum(npts, 1.0))
        return w, c, axis, u_scale, coeffs, rmse, npts

    before_split = label

    def split_round(label, rmse, npts):
        second, ok = hough_split(xy, label, k, spacing_px, hough_angles, hough_min_angle, 3.0)
        pt_slot = jnp.clip(label, 0, k - 1)
        n2 = jax.ops.segment_sum(((label >= 0) & second).astype(jnp.float32), pt_slot, num_segments=k)
        want = (
            (rmse > split_rmse)
            & (npts >= 2 * min_points)
            & ok
            & (n2 >= min_points)
            & (npts - n2 >= min_points)
        )
        free = npts == 0
        # the j-th splitting wrinkle takes the j-th free slot
        rank_want = jnp.cumsum(want) - 1
        free_slots = jnp.argsort(~free, stable=True)  # free slots first
        n_free = jnp.sum(free)
        target = jnp.where(want & (rank_want < n_free), free_slots[jnp.clip(rank_want, 0, k - 1)], -1)
        move = (label >= 0) & (target[pt_slot] >= 0) & second
        return jnp.where(move, target[pt_slot], label)

    before_split = label
    for _ in range(split_depth):
        _, _, _, _, _, rmse, npts = fit_all(label)
        # the Hough transform only runs when some wrinkle fits badly (a real skip per frame;
        # under vmap both branches run)
        label = jax.lax.cond(
            jnp.any((rmse > split_rmse) & (npts >= 2 * min_points)),
            lambda lab, rmse=rmse, npts=npts: split_round(lab, rmse, npts),
            lambda lab: lab,
            label,
        )
    if split_depth:
        # re-link split parts that continue each other straight across a crossing (the gap at
        # a crossing is about one wrinkle width: twice the linking distance), never two parts
        # of one split
        origin = (
            jnp.full((k,), -1, jnp.int32).at[jnp.where(label >= 0, label, k)].set(before_split, mode="drop")
        )
        bridge = None if height is None else (height, spacing, bridge_distance, 16)
        label = _link_ends(
            label,
            xy,
            tangent_xy,
            k,
            spacing_px,
            2 * link_distance,
            link_angle,
            origin=origin,
            whole=True,
            bridge=bridge,
            free_distance=link_distance,
        )
        label = compact_labels(label, (label >= 0).astype(jnp.float32), k)

    w, c, axis, u_scale, coeffs, rmse, npts = fit_all(label)
    keep = npts >= min_points
    label = jnp.where((label >= 0) & keep[jnp.clip(label, 0, k - 1)], label, -1)
    return WrinkleGroups(
        label=label.astype(jnp.int32),
        centroid=c,
        axis=axis,
        u_scale=u_scale,
        coeffs=coeffs,
        rmse_px=jnp.where(keep, rmse / spacing_px, 0.0),
        n_points=jnp.where(keep, npts, 0).astype(jnp.int32),
    )

"""Quantification: from a frame's triplets and wrinkle groups to measured, ranked wrinkles.

Each wrinkle's width, height and pull distance are means over its symmetric, consistent
triplets (paper §IV-E, with the tolerances of :class:`~jaxcloth.geometry.PerceptionParams`);
its length is the arc length of its polynomial between its outermost ridge points, its volume
length × mean(width × height); wrinkles too low, too short for their width or with too few
triplets are dropped, and the rest ranked by volume (largest first, paper §V-A).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxcloth.geometry.wrinkles import poly_eval

__all__ = ["Wrinkles", "quantify_wrinkles"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Wrinkles:
    """Wrinkles padded to ``K`` slots, sorted by volume (largest first); metres and radians.

    Attributes:
      valid: ``(K,)`` bool.
      polynomial: ``(K, 6)`` coefficients (lowest order first) of ``v(u)`` in the PCA frame:
        ``point = centroid + u_scale·u·axis + v·axis⊥`` for ``u`` in [−1, 1] (metres on the grid,
        x = column, y = row).
      centroid: ``(K, 2)``; axis: ``(K, 2)`` unit principal direction ``(x, y)``; u_scale: ``(K,)``.
      direction: ``(K,)`` principal direction angle in the image, radians in [−π/2, π/2).
      rmse_px: ``(K,)`` polynomial fit RMSE, pixels.
      length, width, height, volume: ``(K,)`` m, m, m, m³.
      pull_distance: ``(K,)`` m.
      endpoints: ``(K, 2, 2)`` the curve's ends ``(row, col)``, pixels.
      n_points, n_triplets: ``(K,)`` int32.
      midpoints: ``(K, 3, 2)`` points of the curve at u = −½, 0, +½ ``(row, col)`` (the middle
        of each half and of the whole wrinkle), pixels.
    """

    valid: jnp.ndarray
    polynomial: jnp.ndarray
    centroid: jnp.ndarray
    axis: jnp.ndarray
    u_scale: jnp.ndarray
    direction: jnp.ndarray
    rmse_px: jnp.ndarray
    length: jnp.ndarray
    width: jnp.ndarray
    height: jnp.ndarray
    volume: jnp.ndarray
    pull_distance: jnp.ndarray
    endpoints: jnp.ndarray
    midpoints: jnp.ndarray
    n_points: jnp.ndarray
    n_triplets: jnp.ndarray


def _wrap_angle(a):
    return jnp.where(a >= jnp.pi / 2, a - jnp.pi, jnp.where(a < -jnp.pi / 2, a + jnp.pi, a))


def _curve_points(groups, k_idx_u, spacing):
    """Points ``(row, col)`` of each wrinkle's curve at normalised ``u`` values (K, M)."""
    dy, dx = spacing
    u = k_idx_u
    v = poly_eval(groups.coeffs[:, None, :], u)
    perp = jnp.stack([-groups.axis[:, 1], groups.axis[:, 0]], -1)
    xy = (
        groups.centroid[:, None, :]
        + (u * groups.u_scale[:, None])[..., None] * groups.axis[:, None, :]
        + v[..., None] * perp[:, None, :]
    )
    return jnp.stack([xy[..., 1] / dy, xy[..., 0] / dx], -1)


def quantify_wrinkles(trip, groups, u, params, spacing, noise=0.0):
    """Measure and rank the wrinkles of one frame.

    Args:
      trip: the frame's :class:`~jaxcloth.geometry.Triplets` (``N`` slots).
      groups: its :class:`~jaxcloth.geometry.wrinkles.WrinkleGroups` (``K = params.max_wrinkles``).
      u: ``(N,)`` each ridge point's normalised coordinate along its wrinkle's axis.
      params: :class:`~jaxcloth.geometry.PerceptionParams`.
      spacing: static ``(dy, dx)`` m per cell.
      noise: the table's height spread, m (scalar): wrinkles lower than
        ``params.wrinkle_noise_factor`` times it are dropped.

    Returns:
      ``(wrinkles, triplet_wrinkle)``: :class:`Wrinkles` sorted by volume and ``(N,)`` int32,
      each triplet's wrinkle index in it (−1: none).
    """
    sg = jax.lax.stop_gradient
    dy, dx = spacing
    k = params.max_wrinkles
    lab = groups.label
    slot = jnp.clip(lab, 0, k - 1)
    in_w = lab >= 0

    # ---- quantification per wrinkle: means over its symmetric, consistent triplets (within 25 %
    # of the wrinkle's median width and height: near a crossing or an occlusion a triplet
    # measures another profile)
    def side(p):
        return jnp.sqrt(((p[:, 0] - trip.ridge[:, 0]) * dy) ** 2 + ((p[:, 1] - trip.ridge[:, 1]) * dx) ** 2)

    d_left, d_right = side(trip.left), side(trip.right)
    symmetric = jnp.abs(d_left - d_right) <= params.triplet_symmetry * (d_left + d_right)
    in_trip = in_w & trip.valid
    n_sym = jax.ops.segment_sum((in_trip & symmetric).astype(jnp.int32), slot, num_segments=k)
    use = sg(in_trip & (symmetric | (n_sym[slot] == 0)))
    onehot = (lab[None, :] == jnp.arange(k)[:, None]) & use[None, :]  # (K, N)
    trip_lab = jnp.where(use, lab, -1)
    med_w = _group_median(sg(trip.width), trip_lab, k)
    med_h = _group_median(sg(trip.height), trip_lab, k)
    consistent = (
        jnp.abs(trip.width[None, :] - med_w[:, None]) <= params.triplet_tolerance * med_w[:, None]
    ) & (jnp.abs(trip.height[None, :] - med_h[:, None]) <= params.triplet_tolerance * med_h[:, None])
    onehot = (onehot & jax.lax.stop_gradient(consistent)).astype(jnp.float32)
    tw = jnp.ones_like(trip.width)
    n_trip = onehot @ tw
    denom = jnp.maximum(n_trip, 1.0)
    width = onehot @ trip.width / denom
    height = onehot @ trip.height / denom
    wh = onehot @ (trip.width * trip.height) / denom
    pull = onehot @ (trip.geodesic - trip.euclidean) / denom * params.coeff_spring
    # length: sum of distances between consecutive fitted ridge points along the curve
    m_samples = 33
    us = jnp.linspace(-1.0, 1.0, m_samples)
    member = lab[None, :] == jnp.arange(k)[:, None]
    u_lo = jnp.min(jnp.where(member, u[None, :], jnp.inf), axis=1)
    u_hi = jnp.max(jnp.where(member, u[None, :], -jnp.inf), axis=1)
    has_pts = groups.n_points > 0
    u_lo = jnp.where(has_pts, u_lo, -1.0)
    u_hi = jnp.where(has_pts, u_hi, 1.0)
    uu = u_lo[:, None] + (us[None, :] + 1.0) / 2.0 * (u_hi - u_lo)[:, None]
    curve = _curve_points(groups, uu, spacing)  # (K, M, 2) row/col
    seg = jnp.diff(curve, axis=1)
    length = jnp.sum(jnp.sqrt((seg[..., 0] * dy) ** 2 + (seg[..., 1] * dx) ** 2 + 1e-30), axis=1)
    volume = length * wh
    ok = (
        has_pts
        & (n_trip >= params.min_wrinkle_triplets)
        & (height >= jnp.maximum(params.min_wrinkle_height, params.wrinkle_noise_factor * sg(noise)))
        & (length >= params.min_wrinkle_aspect * width)
    )
    ends = curve[:, jnp.array([0, m_samples - 1])]
    mids = _curve_points(
        groups, u_lo[:, None] + (jnp.array([0.25, 0.5, 0.75]) * (u_hi - u_lo)[:, None]), spacing
    )
    direction_angle = _wrap_angle(jnp.arctan2(groups.axis[:, 1] * 1.0, groups.axis[:, 0]))

    order = jnp.argsort(jnp.where(ok, -volume, jnp.inf), stable=True)
    rank = jnp.zeros(k, jnp.int32).at[order].set(jnp.arange(k, dtype=jnp.int32))

    def srt(a):
        return jnp.where(jnp.reshape(ok[order], (k,) + (1,) * (a.ndim - 1)), a[order], 0)

    wrinkles = Wrinkles(
        valid=ok[order],
        polynomial=srt(groups.coeffs),
        centroid=srt(groups.centroid),
        axis=srt(groups.axis),
        u_scale=srt(groups.u_scale),
        direction=srt(direction_angle),
        rmse_px=srt(groups.rmse_px),
        length=srt(length),
        width=srt(width),
        height=srt(height),
        volume=srt(volume),
        pull_distance=srt(pull),
        endpoints=srt(ends),
        midpoints=srt(mids),
        n_points=srt(groups.n_points),
        n_triplets=srt(n_trip.astype(jnp.int32)),
    )
    trip_w = jnp.where(in_w & ok[slot], rank[slot], -1).astype(jnp.int32)
    return wrinkles, trip_w


def _group_median(values, label, k):
    """Median of ``values`` (N,) within each group ``label`` (N,) in [0, k) (−1: none); one sort."""
    n = values.shape[0]
    key = jnp.where(label >= 0, label, k).astype(values.dtype)
    order = jnp.lexsort((values, key))
    sv = values[order]
    cnt = jax.ops.segment_sum(jnp.ones(n), jnp.where(label >= 0, label, k), num_segments=k + 1)[:k]
    start = jnp.cumsum(cnt) - cnt
    lo = start + jnp.clip((cnt - 1) // 2, 0, None)
    hi = start + cnt // 2
    lo_i = jnp.clip(lo, 0, n - 1).astype(jnp.int32)
    hi_i = jnp.clip(hi, 0, n - 1).astype(jnp.int32)
    return jnp.where(cnt > 0, 0.5 * (sv[lo_i] + sv[hi_i]), 0.0)

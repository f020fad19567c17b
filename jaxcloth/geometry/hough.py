"""Hough splitting of a wrinkle that is two (paper Algorithm 1).

A wrinkle whose polynomial fit is poor is two crests joined: its ridge points are voted into
(θ, ρ) space; the two largest peaks at least ``min_angle`` apart give two lines and each point
joins the nearer one. The second peak must hold more points than a line across a wrinkle can.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["hough_split"]


def hough_split(xy, label, k, spacing_px, n_angles, min_angle, rho_bin, n_rho=160):
    """Two-line Hough split of every wrinkle at once (paper Algorithm 1).

    Each point votes once per angle into its own wrinkle's ``(angle, rho)`` accumulator (rho
    measured from the wrinkle's centroid, pixels); the two largest peaks at least ``min_angle``
    degrees apart give two lines, and each point joins the nearer one. A line that crosses a
    wrinkle at ``min_angle`` or more collects the points of at most ``rho_bin / sin(min_angle)``
    pixels of it (≈ 9 px at 20°, whatever the wrinkle's length), so the second peak must hold
    more than twice that many points: it is then a second direction the points run along
    (paper: "the two main directions of the joined wrinkles"), not a line across one long,
    slightly wavy wrinkle (a 45 cm crest faceted by a 2 cm mesh fits with an RMSE just above
    ``split_rmse`` and has a 12-point peak across it, against 203 along it).

    Args:
      xy: ``(N, 2)`` points, metres; label: ``(N,)`` slot in [0, k) or −1.

    Returns:
      ``(second (N,) bool: the point is on the second line, ok (k,) bool: two peaks found)``.
    """
    w = (label >= 0).astype(jnp.float32)
    slot = jnp.clip(label, 0, k - 1)
    cnt = jax.ops.segment_sum(w, slot, num_segments=k)
    cen = jax.ops.segment_sum(xy * w[:, None], slot, num_segments=k) / jnp.maximum(cnt, 1.0)[:, None]
    p = (xy - cen[slot]) / spacing_px
    angles = jnp.arange(n_angles) * (np.pi / n_angles)
    rho = p[:, 0:1] * jnp.cos(angles) + p[:, 1:2] * jnp.sin(angles)  # (N, A)
    rbin = jnp.clip(jnp.round(rho / rho_bin) + n_rho // 2, 0, n_rho - 1).astype(jnp.int32)
    flat = (slot[:, None] * n_angles + jnp.arange(n_angles)[None, :]) * n_rho + rbin
    acc = jax.ops.segment_sum(
        jnp.broadcast_to(w[:, None], flat.shape).reshape(-1),
        flat.reshape(-1),
        num_segments=k * n_angles * n_rho,
    ).reshape(k, n_angles, n_rho)

    min_votes = 2.0 * rho_bin / jnp.sin(jnp.radians(jnp.maximum(min_angle, 1.0)))

    def peaks(a):
        best = jnp.argmax(a)
        a1, r1 = best // n_rho, best % n_rho
        da = jnp.abs(jnp.arange(n_angles) - a1)
        da = jnp.minimum(da, n_angles - da) * (180.0 / n_angles)
        a2m = jnp.where((da >= min_angle)[:, None], a, -1.0)
        second = jnp.argmax(a2m)
        return a1, r1, second // n_rho, second % n_rho, a2m.reshape(-1)[second] > min_votes

    a1, r1, a2, r2, ok = jax.vmap(peaks)(acc)

    def dist(a, r):
        th = angles[a[slot]]
        return jnp.abs(p[:, 0] * jnp.cos(th) + p[:, 1] * jnp.sin(th) - (r[slot] - n_rho // 2) * rho_bin)

    return dist(a2, r2) < dist(a1, r1), ok


# --------------------------------------------------------------------------- grouping

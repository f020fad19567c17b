"""The ridge-point graph: a padded list of ridge points, their 8-neighbourhood, junctions,
corners and connected components (paper §IV-E, the segments before linking).

Ridge points are kept in a fixed-size list (static ``N``) with an index image, so every step is
a gather: 8-connected neighbours through the index image, junctions by the crossing number of
the ring around a pixel, corners where the ridge tangents within a radius spread over more than
an angle, components by min-label propagation with pointer jumping (no Python loop over
points), and labels compacted to the largest groups.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "RidgePoints",
    "select_ridge_points",
    "neighbours",
    "components",
    "corner_points",
    "crossing_number",
    "compact_labels",
]

_NBR = ((-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1))  # clockwise ring


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class RidgePoints:
    """``N`` ridge points (padded). ``rc`` ``(N, 2)`` int32 row/col; ``valid`` ``(N,)``;
    ``index`` ``(H, W)`` int32 image of point indices (−1 elsewhere)."""

    rc: jnp.ndarray
    valid: jnp.ndarray
    index: jnp.ndarray


def _first_true(mask: jnp.ndarray, n: int) -> jnp.ndarray:
    """Flat (raster-order) indices of the first ``n`` True cells of the ``(H, W)`` ``mask``, 0
    beyond them: ``jnp.nonzero(mask.ravel(), size=n, fill_value=0)``, from per-row prefix
    counts (an associative scan) and row offsets: XLA:CPU runs this faster than ``jnp.nonzero``'s
    flat cumulative sum."""
    h, w = mask.shape
    m = mask.astype(jnp.int32)
    row = jax.lax.associative_scan(jnp.add, m, axis=1)
    offset = jnp.cumsum(row[:, -1]) - row[:, -1]
    rank = (row + offset[:, None]).reshape(-1) - 1
    slot = jnp.where(mask.reshape(-1) & (rank < n), rank, n)
    return jnp.zeros(n, jnp.int32).at[slot].set(jnp.arange(h * w, dtype=jnp.int32), mode="drop")


def select_ridge_points(ridge_mask: jnp.ndarray, strength: jnp.ndarray, n: int) -> RidgePoints:
    """The ``n`` strongest ridge pixels (by ``strength``, e.g. ``k_max``), padded (all of them,
    in raster order, when there are at most ``n``).

    Args:
      ridge_mask: ``(H, W)`` bool.
      strength: ``(H, W)`` ranking score.
      n: static number of points.
    """
    h, w = ridge_mask.shape
    n = min(n, h * w)
    flat_mask = ridge_mask.reshape(-1)

    def strongest(_):
        score = jnp.where(flat_mask, strength.reshape(-1), -jnp.inf)
        top, flat = jax.lax.top_k(score, n)
        return flat.astype(jnp.int32), jnp.isfinite(top)

    def all_of_them(_):  # fewer ridge pixels than slots: no ranking needed
        return _first_true(ridge_mask, n), jnp.arange(n) < jnp.sum(flat_mask)

    flat, valid = jax.lax.cond(jnp.sum(flat_mask) > n, strongest, all_of_them, None)
    rc = jnp.stack([flat // w, flat % w], -1).astype(jnp.int32)
    index = jnp.full((h * w,), -1, jnp.int32)
    index = index.at[jnp.where(valid, flat, h * w)].set(jnp.arange(n, dtype=jnp.int32), mode="drop")
    return RidgePoints(rc=rc, valid=valid, index=index.reshape(h, w))


def neighbours(points: RidgePoints) -> jnp.ndarray:
    """``(N, 8)`` indices of each point's 8 neighbours in ring order (−1: none)."""
    h, w = points.index.shape
    out = []
    for dr, dc in _NBR:
        r = points.rc[:, 0] + dr
        c = points.rc[:, 1] + dc
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        j = points.index[jnp.clip(r, 0, h - 1), jnp.clip(c, 0, w - 1)]
        out.append(jnp.where(inside & points.valid, j, -1))
    return jnp.stack(out, -1)


def components(nbr: jnp.ndarray, active: jnp.ndarray, max_rounds: int = 64, edge_ok=None) -> jnp.ndarray:
    """Connected components of the graph ``nbr`` (N, M) on ``active`` nodes: min-index labels.

    ``edge_ok`` (N, M) optionally removes edges."""
    n = nbr.shape[0]
    idx = jnp.arange(n, dtype=jnp.int32)
    ok = (nbr >= 0) & active[:, None] & active[jnp.clip(nbr, 0, n - 1)]
    if edge_ok is not None:
        ok = ok & edge_ok
    big = jnp.int32(n)

    def step(lab):
        nb = jnp.min(jnp.where(ok, lab[jnp.clip(nbr, 0, n - 1)], big), axis=1)
        m = jnp.minimum(lab, nb)
        lab = lab.at[lab].min(m)  # hook each root under the smallest label it sees
        lab = jnp.minimum(lab, m)
        for _ in range(3):  # pointer jumping
            lab = lab[lab]
        return lab

    def cond(state):
        lab, prev, k = state
        return jnp.any(lab != prev) & (k < max_rounds)

    def body(state):
        lab, _, k = state
        return step(lab), lab, k + 1

    lab0 = jnp.where(active, idx, idx)
    lab, _, _ = jax.lax.while_loop(cond, body, (step(lab0), lab0, jnp.int32(1)))
    return jnp.where(active, lab, -1)


def corner_points(points: RidgePoints, tx, ty, radius_px: int, max_spread) -> jnp.ndarray:
    """``(N,)`` bool: the ridge tangents within ``radius_px`` (disc) of a point, its own
    included, spread over more than ``max_spread`` radians (sign-free directions)."""
    h, w = points.index.shape
    n = points.rc.shape[0]
    off = np.array(
        [
            (dr, dc)
            for dr in range(-radius_px, radius_px + 1)
            for dc in range(-radius_px, radius_px + 1)
            if 0 < dr * dr + dc * dc <= radius_px * radius_px
        ],
        np.int32,
    ).reshape(-1, 2)
    if off.shape[0] == 0:  # a radius under one cell (a coarse grid): no neighbour to compare
        return jnp.zeros(points.valid.shape, bool)
    r = points.rc[:, 0:1] + off[None, :, 0]  # (N, M)
    c = points.rc[:, 1:2] + off[None, :, 1]
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    j = points.index[jnp.clip(r, 0, h - 1), jnp.clip(c, 0, w - 1)]
    jj = jnp.clip(j, 0, n - 1)
    cos = tx[jj] * tx[:, None] + ty[jj] * ty[:, None]
    sin = tx[:, None] * ty[jj] - ty[:, None] * tx[jj]
    rel = 0.5 * jnp.arctan2(2 * cos * sin, cos * cos - sin * sin)  # signed, in (-π/2, π/2]
    there = inside & (j >= 0)
    spread = jnp.maximum(jnp.max(jnp.where(there, rel, 0.0), 1), 0.0) - jnp.minimum(
        jnp.min(jnp.where(there, rel, 0.0), 1), 0.0
    )
    return points.valid & (spread > max_spread)


def crossing_number(points: RidgePoints, nbr: jnp.ndarray) -> jnp.ndarray:
    """0→1 transitions around each point's 8-neighbourhood (1 end, 2 line, ≥3 junction)."""
    occ = nbr >= 0
    return jnp.sum(~occ & jnp.roll(occ, -1, axis=1), axis=1)


def compact_labels(labels: jnp.ndarray, weight: jnp.ndarray, k: int):
    """Map labels in [0, N) (−1 none) to ``k`` slots, largest ``weight`` sums first."""
    n = labels.shape[0]
    size = jax.ops.segment_sum(weight, jnp.where(labels >= 0, labels, n), num_segments=n + 1)[:n]
    top, roots = jax.lax.top_k(size, min(k, n))
    slot_of_root = (
        jnp.full((n,), -1, jnp.int32)
        .at[roots]
        .set(jnp.where(top > 0, jnp.arange(top.size, dtype=jnp.int32), -1))
    )
    return jnp.where(labels >= 0, slot_of_root[jnp.clip(labels, 0, n - 1)], -1)


# --------------------------------------------------------------------------- polynomials

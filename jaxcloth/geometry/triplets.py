"""Grasping triplets: a ridge point and the two wrinkle-contour points on either side (paper §IV-D).

For every ridge point the search walks along the cross direction ``±n`` (the max-curvature
direction, or the normal of the wrinkle's polynomial once wrinkles are known) in half-pixel steps:

* **gravity descent**: each step must go downhill; where the height rises, or stays level for
  two pixels, the search fails (no contour on that side). A walk may first **climb** to the
  cross-section's crest, for at most ``max_climb`` steps before its first descent: the ridge
  point is where the curvature peaks, which on a skewed profile (a flank in an occlusion
  shadow, a wrinkle leaning over) lies on the flank beside the highest point, and without the
  climb the walk up that flank fails at its first step;
* **same ridge region**: the path may not cross into concave surface (shape types cup … saddle
  rut) for more than one pixel before reaching the contour;
* it stops at the **wrinkle contour**, the first sign change of the Laplacian (the zero crossing
  that ``wrinkle_contours`` marks), located to sub-pixel precision by linear interpolation;
* **occlusion gaps**: unmeasured cells (an occlusion shadow behind a steep flank, a dropout)
  are crossed on the filled height for at most ``max_gap`` steps in a row; inside a gap the
  descent and ridge-region tests are suspended (the next measured sample is compared with the
  last measured one) and a zero crossing there counts (it lies on the hole filling's estimate of
  the hidden surface). Without this a wrinkle whose far flank the camera cannot see gives no
  triplet at all; ``max_gap = 0`` restores the strict test;
* after ``max_steps`` it fails.

A triplet is valid only when both sides found a contour (paper: "only triplets whose ridge points
matched with both two wrinkle contour points are regarded as valid"). Its height and width come
from the three back-projected 3-D points (REFERENCE §2.1, the stable form of Heron's formula):
``w = |c2 − c1|``, ``h = |(r − c1) × (c2 − c1)| / |c2 − c1|``.

The **geodesic** ``G`` between the contour points is the exact surface path along the searched
cross-section (the polyline ``c1 → r → c2`` on the height map, or on the ``path_height`` given
for it, sampled every half pixel with
bilinear heights): across a straight wrinkle it is the true geodesic, the arc length of the
profile, which an isotropic eikonal solver would also give (REFERENCE §2.6; the tests compare it
with scikit-fmm). ``E = |c2 − c1|`` is the Euclidean distance. Both are metres.

Positions are ``(row, col)`` in grid pixels (float); everything is differentiable in the height
map through the bilinear samples and the interpolated zero crossings.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxcloth.geometry.filters import gaussian_derivatives, pair_table
from jaxcloth.geometry.shape_index import SADDLE_RUT
from jaxcloth.xla_fusion import compute_once

__all__ = ["Triplets", "match_triplets", "bilinear", "cross_section_length", "geodesic_surface"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Triplets:
    """Triplets padded to a static count ``N`` (leading batch axes allowed).

    Attributes:
      ridge: ``(N, 2)`` ridge point ``(row, col)``, grid pixels.
      left, right: ``(N, 2)`` contour points ``(row, col)`` (sub-pixel) on the ``−n``/``+n`` side.
      ridge_xyz, left_xyz, right_xyz: ``(N, 3)`` world points, metres.
      height, width: ``(N,)`` triplet height and width, metres.
      geodesic, euclidean: ``(N,)`` surface and straight distance between the contour points, m.
      direction: ``(N, 2)`` unit search direction ``(x, y)`` in the image.
      valid: ``(N,)`` bool: both contour points found.
    """

    ridge: jnp.ndarray
    left: jnp.ndarray
    right: jnp.ndarray
    ridge_xyz: jnp.ndarray
    left_xyz: jnp.ndarray
    right_xyz: jnp.ndarray
    height: jnp.ndarray
    width: jnp.ndarray
    geodesic: jnp.ndarray
    euclidean: jnp.ndarray
    direction: jnp.ndarray
    valid: jnp.ndarray


def bilinear(img: jnp.ndarray, rows: jnp.ndarray, cols: jnp.ndarray, table=None) -> jnp.ndarray:
    """Bilinear sample of ``(H, W)`` float32 ``img`` at float ``(rows, cols)`` (clamped to the
    image); ``table``: its :func:`~jaxcloth.geometry.filters.pair_table`, if already built. Two
    gathers of corner pairs (on XLA:CPU, fewer and wider gathers are faster than four single
    ones)."""
    h, w = img.shape
    r = jnp.clip(rows, 0.0, h - 1.0)
    c = jnp.clip(cols, 0.0, w - 1.0)
    r0 = jnp.clip(jnp.floor(r), 0, h - 2).astype(jnp.int32)
    c0 = jnp.clip(jnp.floor(c), 0, w - 2).astype(jnp.int32)
    fr, fc = r - r0, c - c0
    table = pair_table(img) if table is None else table
    i00 = r0 * w + c0
    top, bottom = table[i00], table[i00 + w]
    v00, v01, v10, v11 = top.real, top.imag, bottom.real, bottom.imag
    return (1 - fr) * ((1 - fc) * v00 + fc * v01) + fr * ((1 - fc) * v10 + fc * v11)


def _search(height, lap, types, valid, start, step_rc, max_steps, max_gap=0, max_climb=0):
    """Walk from ``start`` (N, 2) along ``step_rc`` (N, 2) pixels per step; find the contour.

    ``height`` is the surface the descent runs on. The walk itself is a ``while_loop`` that
    stops as soon as every search has ended (it has no derivative: which step the contour is
    hit at is piecewise constant); the crossing is then interpolated differentiably between the
    two samples that bracket it.

    Returns the sub-pixel crossing position (N, 2) and a found flag (N,).
    """
    n = start.shape[0]
    h_img, w_img = height.shape
    sg = jax.lax.stop_gradient
    hs, ls = sg(height), sg(lap)
    st, sr = sg(start), sg(step_rc)
    # measured cells and concave shape types in one int8 lookup: bit 0 measured, bit 1 concave
    flags = (valid.astype(jnp.int8) + 2 * (types <= SADDLE_RUT).astype(jnp.int8)).reshape(-1)

    h_pairs, l_pairs = pair_table(hs), pair_table(ls)

    def sample(k):
        p = st + k.astype(st.dtype) * sr
        return p, bilinear(hs, p[:, 0], p[:, 1], h_pairs), bilinear(ls, p[:, 0], p[:, 1], l_pairs)

    def cond(state):
        k, active = state[0], state[1]
        return (k < max_steps) & jnp.any(active)

    def body(state):
        k, active, found, hit_k, prev_h, prev_l, concave, level, gap, climbed = state
        p, hk, lk = sample(k + 1)
        inside = (p[:, 0] >= 0) & (p[:, 0] <= h_img - 1) & (p[:, 1] >= 0) & (p[:, 1] <= w_img - 1)
        ri = jnp.clip(jnp.round(p[:, 0]), 0, h_img - 1).astype(jnp.int32)
        ci = jnp.clip(jnp.round(p[:, 1]), 0, w_img - 1).astype(jnp.int32)
        f = jnp.take(flags, ri * w_img + ci)
        measured = ((f & 1) > 0) & inside
        gap = jnp.where(measured, 0, gap + 1)
        usable = measured | (inside & (gap <= max_gap))
        sign_change = (lk * prev_l < 0) | (lk == 0)
        # descent and ridge-region tests on measured samples only, against the last measured one;
        # a rise before the first descent is a climb to the crest (``climbed`` counts it, and
        # becomes max_climb + 1 at the first descent: no climbing after that)
        up = measured & (hk > prev_h + 1e-9)
        climbing = up & (climbed < max_climb)
        downhill = ~up | climbing
        descends = measured & (hk < prev_h - 1e-7)
        climbed = jnp.where(descends, max_climb + 1, climbed + climbing.astype(jnp.int32))
        level = jnp.where(measured, jnp.where(descends | climbing, 0, level + 1), level)
        is_concave = (f & 2) > 0
        concave = jnp.where(measured, jnp.where(is_concave, concave + 1, 0), concave)
        hit = active & sign_change & usable
        fail = active & ~hit & (~downhill | (concave >= 3) | (level >= 4) | ~usable)
        hit_k = jnp.where(hit, k, hit_k)
        prev_h = jnp.where(measured, hk, prev_h)
        return k + 1, active & ~hit & ~fail, found | hit, hit_k, prev_h, lk, concave, level, gap, climbed

    _, h0, l0 = sample(jnp.int32(0))
    zeros = jnp.zeros(n, jnp.int32)
    init = (jnp.int32(0), jnp.ones(n, bool), jnp.zeros(n, bool), zeros, h0, l0, zeros, zeros, zeros, zeros)
    _, _, found, hit_k, *_ = jax.lax.while_loop(cond, body, init)
    # differentiable crossing between samples hit_k and hit_k + 1
    kf = hit_k.astype(start.dtype)[:, None]
    pa = start + kf * step_rc
    pb = pa + step_rc
    la = bilinear(lap, pa[:, 0], pa[:, 1])
    lb = bilinear(lap, pb[:, 0], pb[:, 1])
    den = la - lb
    frac = jnp.clip(jnp.where(den != 0, la / jnp.where(den != 0, den, 1.0), 0.0), 0.0, 1.0)
    return pa + frac[:, None] * step_rc, found


def cross_section_length(height, a, b, spacing, samples: int = 64):
    """Surface length (m) of the straight image segment ``a → b`` ((..., 2) row/col) on ``height``.

    The segment is sampled at ``samples + 1`` points with bilinear heights; the result is the
    sum of the 3-D chord lengths (exact for the piecewise-linear surface as samples → ∞).
    """
    dy, dx = spacing
    t = jnp.linspace(0.0, 1.0, samples + 1)
    # rows and columns as separate (..., samples + 1) planes (trailing axes of 2 are slow on CPU)
    ar, ac, br, bc = a[..., 0:1], a[..., 1:2], b[..., 0:1], b[..., 1:2]
    rows = ar + t * (br - ar)
    cols = ac + t * (bc - ac)
    z = bilinear(height, rows, cols)
    step2 = (((br - ar) * dy) ** 2 + ((bc - ac) * dx) ** 2) / samples**2  # (..., 1) squared
    d_z = jnp.diff(z, axis=-1)
    return jnp.sum(jnp.sqrt(step2 + d_z**2 + 1e-30), axis=-1)


def geodesic_surface(height: jnp.ndarray, sigma: float, spacing) -> jnp.ndarray | None:
    """The ``(H, W)`` surface for the geodesic (``match_triplets``' ``path_height``): the filled
    ``height`` (m) smoothed by a Gaussian of ``sigma`` m (static; ``spacing`` ``(dy, dx)`` m per
    cell), or None (the height itself) when ``sigma`` is 0."""
    if not sigma:
        return None
    dy, dx = spacing
    return gaussian_derivatives(height, (sigma / dy, sigma / dx), orders=((0, 0),))[0]


def match_triplets(
    height: jnp.ndarray,
    lap: jnp.ndarray,
    types: jnp.ndarray,
    valid: jnp.ndarray,
    ridge_rc: jnp.ndarray,
    direction_xy: jnp.ndarray,
    point_valid: jnp.ndarray,
    to_world,
    spacing: tuple[float, float],
    *,
    max_steps: int,
    step_px: float = 0.5,
    path_samples: int = 32,
    descent_height: jnp.ndarray | None = None,
    max_gap: int = 0,
    path_height: jnp.ndarray | None = None,
    max_climb: int = 0,
) -> Triplets:
    """Match the two contour points of each ridge point.

    Args:
      height: ``(H, W)`` height map, metres (filled).
      lap: ``(H, W)`` Laplacian of the height (its zero crossings are the contours), 1/m.
      types: ``(H, W)`` int8 shape types.
      valid: ``(H, W)`` bool measured cells.
      ridge_rc: ``(N, 2)`` ridge points ``(row, col)``.
      direction_xy: ``(N, 2)`` unit search directions ``(x, y)`` in metric image axes.
      point_valid: ``(N,)`` bool mask of real (not padding) points.
      to_world: callable ``(rows, cols, heights) -> (..., 3)`` world points.
      spacing: ``(dy, dx)`` metres per cell.
      max_steps: static number of search steps per side.
      step_px: static step length in pixels.
      path_samples: static samples per half cross-section for the geodesic.
      descent_height: optional ``(H, W)`` surface for the gravity descent test (e.g. the
        smoothed height); the 3-D points always use ``height``.
      max_gap: static; the most consecutive steps over unmeasured cells a walk may cross (0:
        none, the strict test).
      path_height: optional ``(H, W)`` surface for the geodesic (e.g. the height lightly
        smoothed against the sensor's noise, which lengthens every path), m; default ``height``.
      max_climb: static; the most rising steps a walk may take before its first descent, to
        the cross-section's crest (0: none, every step must descend).

    Returns:
      :class:`Triplets`.
    """
    dy, dx = spacing
    # pixel-space unit direction (rows, cols) from the metric (x, y) direction
    vr = direction_xy[:, 1] / dy
    vc = direction_xy[:, 0] / dx
    norm = jnp.sqrt(vr**2 + vc**2)
    norm = jnp.where(norm > 0, norm, 1.0)
    step_rc = step_px * jnp.stack([vr, vc], -1) / norm[:, None]
    start = ridge_rc.astype(height.dtype)
    dh = height if descent_height is None else descent_height
    n = start.shape[0]
    both, found = _search(
        dh,
        lap,
        types,
        valid,
        jnp.concatenate([start, start]),
        jnp.concatenate([step_rc, -step_rc]),
        max_steps,
        max_gap,
        max_climb,
    )  # both sides in one walk
    right, left = both[:n], both[n:]
    found_r, found_l = found[:n], found[n:]
    ok = point_valid & found_l & found_r

    def world(p):
        return to_world(p[:, 0], p[:, 1], bilinear(height, p[:, 0], p[:, 1]))

    r_xyz, l_xyz, c_xyz = world(start), world(left), world(right)
    chord = c_xyz - l_xyz
    e = jnp.sqrt(jnp.sum(chord**2, -1) + 1e-30)
    area2 = jnp.sqrt(jnp.sum(jnp.cross(r_xyz - l_xyz, chord) ** 2, -1) + 1e-30)
    tri_h = area2 / e

    # the geodesic samples the surface at path_samples points per side: the ends are computed
    # once (else XLA re-derives each contour crossing inside every sample's gather)
    def geodesic(height, left, start, right):
        return cross_section_length(height, left, start, spacing, path_samples) + cross_section_length(
            height, start, right, spacing, path_samples
        )

    g = compute_once(geodesic)(height if path_height is None else path_height, left, start, right)

    def mask(a):
        return jnp.where(ok, a, 0.0)

    return Triplets(
        ridge=start,
        left=left,
        right=right,
        ridge_xyz=r_xyz,
        left_xyz=l_xyz,
        right_xyz=c_xyz,
        height=mask(tri_h),
        width=mask(e),
        geodesic=mask(g),
        euclidean=mask(e),
        direction=direction_xy,
        valid=ok,
    )

"""Grasp candidates from triplets (paper §V-A).

* **Central-point evaluation**: for each valid triplet, the triplets whose ridge points lie in a
  ``window × window`` pixel box centred on it give a mean and covariance of ``(x, y)``; the
  triplet's Mahalanobis distance to them, ``sqrt((p − μ)ᵀ Σ⁻¹ (p − μ))``, measures how central it
  is in its neighbourhood. Above ``threshold`` (paper: 0.5, window 32) it is an outlier; so is a
  triplet with fewer than ``min_neighbours`` neighbours. Σ gets ``(0.5 px)²`` on its diagonal
  so a straight line of triplets (rank-one covariance) stays invertible.
* **Pose**: the 3-D ridge point; the surface normal, the third principal axis of the local
  point cloud (a ``normal_window``-pixel patch of the height map), oriented towards the camera;
  the gripper rotation, perpendicular to the local principal direction of the candidates.
* **Rankings**: height priority (highest ridge point above the table first) and flatness
  priority (largest ``h / w`` first), as index arrays over the candidates (invalid ones last).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from jaxcloth.geometry.filters import box_sum
from jaxcloth.geometry.triplets import Triplets

__all__ = ["GraspCandidates", "grasp_candidates", "central_point_filter", "local_normals"]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class GraspCandidates:
    """Grasp candidates, one slot per triplet (``N``).

    Attributes:
      valid: ``(N,)`` bool: a valid triplet that passed the central-point filter.
      point: ``(N, 3)`` world grasp point (the ridge point), metres.
      normal: ``(N, 3)`` unit surface normal, towards the camera.
      rotation: ``(N,)`` gripper jaw-axis angle in the image, radians in [−π/2, π/2)
        (x = column right, y = row down): perpendicular to the local candidate direction.
      axis_world: ``(N, 3)`` the same jaw axis as a world unit vector in the table plane.
      height: ``(N,)`` ridge-point height above the table, metres.
      flatness: ``(N,)`` triplet ``h / w``.
      mahalanobis: ``(N,)`` central-point distance (dimensionless).
      by_height, by_flatness: ``(N,)`` int32 candidate indices, best first, invalid last.
      n_valid: scalar int32.
    """

    valid: jnp.ndarray
    point: jnp.ndarray
    normal: jnp.ndarray
    rotation: jnp.ndarray
    axis_world: jnp.ndarray
    height: jnp.ndarray
    flatness: jnp.ndarray
    mahalanobis: jnp.ndarray
    by_height: jnp.ndarray
    by_flatness: jnp.ndarray
    n_valid: jnp.ndarray


def central_point_filter(rc, valid, shape, *, window: int, threshold, min_neighbours: int = 3):
    """Mahalanobis central-point distance of each point among its window neighbours.

    The window moments (count, Σx, Σy, Σx², Σxy, Σy²) come from box sums over images of the
    points (sums of shifted copies, no cumulative-sum round-off), read back at each point.

    Args:
      rc: ``(N, 2)`` int point ``(row, col)`` pixels.
      valid: ``(N,)`` bool.
      shape: static image ``(H, W)``.
      window: static box size in pixels (the box is ``window + 1`` wide, centred).
      threshold: maximum distance (traced scalar allowed).
      min_neighbours: static minimum number of points in the box (the point included).

    Returns:
      ``(keep (N,) bool, distance (N,), principal (N, 2) unit (x, y) direction of the box's
      points)``.
    """
    h, w = shape
    r = jnp.clip(rc[:, 0], 0, h - 1)
    c = jnp.clip(rc[:, 1], 0, w - 1)
    x = (c - (w - 1) / 2.0).astype(jnp.float32)
    y = (r - (h - 1) / 2.0).astype(jnp.float32)
    vals = jnp.stack([jnp.ones_like(x), x, y, x * x, x * y, y * y], 0) * valid[None, :]
    # moments summed per 4 × 4 block, then over the blocks of the window (its edge snaps to
    # whole blocks: 4·(2·round(window/8)+1) pixels, 36 for the paper's 32)
    b = 4
    hb, wb = -(-h // b), -(-w // b)
    flat = (r // b) * wb + (c // b)
    img = jnp.zeros((6, hb * wb), jnp.float32).at[:, jnp.where(valid, flat, hb * wb)].add(vals, mode="drop")
    size = 2 * max(1, int(round(window / (2 * b)))) + 1
    sums = box_sum(img.reshape(6, hb, wb), size).reshape(6, hb * wb)[:, flat]  # (6, N)
    n, sx, sy, sxx, sxy, syy = sums
    nn = jnp.maximum(n, 1.0)
    mx, my = sx / nn, sy / nn
    a = sxx / nn - mx * mx + 0.25
    b = sxy / nn - mx * my
    cc = syy / nn - my * my + 0.25
    det = jnp.maximum(a * cc - b * b, 1e-12)
    ex, ey = x - mx, y - my
    m2 = (cc * ex * ex - 2 * b * ex * ey + a * ey * ey) / det
    dist = jnp.sqrt(jnp.maximum(m2, 0.0) + 1e-12)
    theta = 0.5 * jnp.arctan2(2 * b, a - cc)
    principal = jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1)
    keep = valid & (n >= min_neighbours) & (dist <= threshold)
    return keep, dist, principal


def _smallest_eigenvector(cxx, cxy, cxz, cyy, cyz, czz):
    """Unit eigenvector of the smallest eigenvalue of symmetric 3×3 matrices, closed form.

    Eigenvalues by the trigonometric method (Smith 1961); the eigenvector is the largest of the
    cross products of two rows of ``A − λI``. All inputs and outputs are ``(N,)`` planes.
    """
    q = (cxx + cyy + czz) / 3.0
    p1 = cxy**2 + cxz**2 + cyz**2
    p2 = (cxx - q) ** 2 + (cyy - q) ** 2 + (czz - q) ** 2 + 2 * p1
    p = jnp.sqrt(jnp.maximum(p2 / 6.0, 1e-30))
    bxx, byy, bzz = (cxx - q) / p, (cyy - q) / p, (czz - q) / p
    bxy, bxz, byz = cxy / p, cxz / p, cyz / p
    det_b = bxx * (byy * bzz - byz * byz) - bxy * (bxy * bzz - byz * bxz) + bxz * (bxy * byz - byy * bxz)
    phi = jnp.arccos(jnp.clip(det_b / 2.0, -1.0 + 1e-7, 1.0 - 1e-7)) / 3.0
    lam = q + 2 * p * jnp.cos(phi + 2 * jnp.pi / 3)  # the smallest eigenvalue
    r0 = (cxx - lam, cxy, cxz)
    r1 = (cxy, cyy - lam, cyz)
    r2 = (cxz, cyz, czz - lam)

    def cross(a, b):
        return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])

    cands = [cross(r0, r1), cross(r0, r2), cross(r1, r2)]
    norms = [c[0] ** 2 + c[1] ** 2 + c[2] ** 2 for c in cands]
    best = jnp.argmax(jnp.stack(norms), axis=0)
    v = [jnp.choose(best, [c[i] for c in cands], mode="clip") for i in range(3)]
    nv = jnp.sqrt(jnp.maximum(jnp.choose(best, norms, mode="clip"), 1e-30))
    return v[0] / nv, v[1] / nv, v[2] / nv


def local_normals(height, rc, to_world, normal_axis, *, window: int):
    """Surface normals at points ``rc`` (N, 2): third PCA axis of a ``window``² height patch.

    ``to_world`` must be affine (a :class:`HeightMap`'s is): the patch covariance is taken in
    grid coordinates ``(row, col, height)`` as ``(N,)`` planes and mapped to the world by the
    map's linear part, which equals the covariance of the world points.

    Returns ``(N, 3)`` unit normals with positive component along ``normal_axis`` (the table
    normal, towards the camera).
    """
    h, w = height.shape
    n = rc.shape[0]
    half = window // 2
    off = jnp.arange(-half, half + 1)
    rr = jnp.clip(rc[:, 0:1, None] + off[None, :, None], 0, h - 1)  # (N, k, 1)
    cc = jnp.clip(rc[:, 1:2, None] + off[None, None, :], 0, w - 1)  # (N, 1, k)
    rr, cc = jnp.broadcast_arrays(rr, cc)
    z = height[rr, cc].reshape(n, -1)
    r = rr.reshape(n, -1).astype(z.dtype)
    c = cc.reshape(n, -1).astype(z.dtype)
    r, c, z = (a - a.mean(1, keepdims=True) for a in (r, c, z))
    grid_cov = jnp.stack(
        [
            jnp.stack([jnp.sum(r * r, 1), jnp.sum(r * c, 1), jnp.sum(r * z, 1)], -1),
            jnp.stack([jnp.sum(r * c, 1), jnp.sum(c * c, 1), jnp.sum(c * z, 1)], -1),
            jnp.stack([jnp.sum(r * z, 1), jnp.sum(c * z, 1), jnp.sum(z * z, 1)], -1),
        ],
        -2,
    )  # (N, 3, 3)
    zero, one = jnp.zeros(()), jnp.ones(())
    origin = to_world(zero, zero, zero)
    lin = jnp.stack(
        [
            to_world(one, zero, zero) - origin,
            to_world(zero, one, zero) - origin,
            to_world(zero, zero, one) - origin,
        ],
        -1,
    )  # world = origin + lin @ (row, col, height)
    cov = jnp.einsum("ik,nkl,jl->nij", lin, grid_cov, lin)
    nx, ny, nz = _smallest_eigenvector(
        cov[:, 0, 0], cov[:, 0, 1], cov[:, 0, 2], cov[:, 1, 1], cov[:, 1, 2], cov[:, 2, 2]
    )
    nrm = jnp.stack([nx, ny, nz], -1)
    return jnp.where((nrm @ normal_axis)[:, None] < 0, -nrm, nrm)


def _ranking(score, valid):
    order = jnp.argsort(jnp.where(valid, -score, jnp.inf), stable=True)
    return order.astype(jnp.int32)


def grasp_candidates(
    triplets: Triplets,
    height_map,
    *,
    window: int = 32,
    threshold=0.5,
    min_neighbours: int = 3,
    normal_window: int = 7,
) -> GraspCandidates:
    """Grasp candidates of one frame's triplets (see the module docstring).

    Args:
      triplets: the frame's :class:`Triplets`.
      height_map: the frame's :class:`HeightMap`.
      window: static Mahalanobis window, pixels (paper: 32).
      threshold: Mahalanobis threshold (paper: 0.5; a traced scalar for sweeps).
      min_neighbours: static minimum triplets in the window.
      normal_window: static patch size for the normals, pixels.
    """
    rc = jnp.round(triplets.ridge).astype(jnp.int32)
    keep, dist, principal = central_point_filter(
        rc,
        triplets.valid,
        height_map.height.shape,
        window=window,
        threshold=threshold,
        min_neighbours=min_neighbours,
    )
    normal = local_normals(
        height_map.height, rc, height_map.to_world, height_map.normal, window=normal_window
    )
    jaw = jnp.stack([-principal[:, 1], principal[:, 0]], -1)  # ⟂ the candidates' direction
    rot = jnp.arctan2(jaw[:, 1], jaw[:, 0])
    rot = jnp.where(rot >= jnp.pi / 2, rot - jnp.pi, jnp.where(rot < -jnp.pi / 2, rot + jnp.pi, rot))
    dy, dx = height_map.spacing
    axis_w = jaw[:, 0:1] * dx * height_map.u_axis + jaw[:, 1:2] * dy * height_map.v_axis
    axis_w = axis_w / jnp.maximum(jnp.linalg.norm(axis_w, axis=-1, keepdims=True), 1e-12)
    hgt = triplets.ridge_xyz @ height_map.normal + height_map.plane[3]
    flat = jnp.where(triplets.width > 0, triplets.height / jnp.maximum(triplets.width, 1e-12), 0.0)
    return GraspCandidates(
        valid=keep, point=triplets.ridge_xyz, normal=normal, rotation=rot, axis_world=axis_w, height=hgt,
        flatness=flat, mahalanobis=dist, by_height=_ranking(hgt, keep), by_flatness=_ranking(flat, keep),
        n_valid=jnp.sum(keep).astype(jnp.int32),
    )  # fmt: skip

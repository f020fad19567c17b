"""The flattening heuristic (paper §V-B): where to grasp and which way to pull.

Greedy: each iteration removes the largest (volume) wrinkle. Its flattening directions are the
two perpendiculars of its PCA direction, one each side; the grasp points are where those
directions cross the garment contour, starting

* single arm: from the wrinkle's bisector (the middle of its polynomial curve);
* dual arm: from the middles of its two halves (both arms on the same side, pulling the same way).

Of the two sides the nearer contour is used (less cloth to drag). The grasp direction is the
inward normal of the local garment contour at the grasp point (PCA of the outline pixels around
it); the pull direction points outwards, away from the wrinkle; the pull distance is the
wrinkle's (perception's geodesic excess × Coeff_spring). Halted perception → ``done``.

The single arm follows the pull (paper: a leftward pull uses the left arm): the robot faces
world −y, so its left is world +x; ``single_arm`` is 1 (left arm, ``r2``) for a pull with
positive world x, else 0 (right arm, ``r1``).

Everything is JAX on one :class:`~jaxcloth.geometry.Features` (vmap for a batch): fixed-step ray
marching in the garment mask and a fixed window for the contour direction.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

__all__ = ["FlattenParams", "FlattenPlan", "plan_flattening"]


def _static(default):
    return dataclasses.field(default=default, metadata=dict(static=True))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FlattenParams:
    """Parameters of the heuristic (static: they set array sizes).

    Attributes:
      max_ray: longest ray from the wrinkle to the contour, m.
      step_px: ray step, pixels.
      contour_window: half-size (px) of the window whose outline pixels give the contour
        direction.
      side: ``"near"`` (the nearer contour), ``"positive"`` or ``"negative"`` (a fixed side of
        the wrinkle's perpendicular).
    """

    max_ray: float = _static(1.0)
    step_px: float = _static(0.5)
    contour_window: int = _static(8)
    side: str = _static("near")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FlattenPlan:
    """One flattening action per world (world frame, metres; leading batch axes under vmap).

    Attributes:
      done: the garment is flat (perception halted) or there is nothing to pull.
      valid: a wrinkle was chosen and its contour crossings found.
      wrinkle: index of the chosen wrinkle (0: the largest).
      wrinkle_direction: ``(3,)`` unit PCA direction of the wrinkle.
      distance: pull distance, m.
      pull_direction: ``(3,)`` unit pull direction (table plane, away from the wrinkle).
      single_point: ``(3,)`` single-arm grasp point on the contour.
      single_grasp_direction: ``(3,)`` unit inward contour normal there (table plane).
      single_arm: 0 right arm (r1), 1 left arm (r2), chosen by the pull direction.
      dual_points: ``(2, 3)`` dual-arm grasp points: row 0 for the right arm (smaller world x).
      dual_grasp_directions: ``(2, 3)`` inward contour normals there.
      start_points: ``(3, 3)`` the ray starts on the wrinkle (half 1, bisector, half 2).
    """

    done: jnp.ndarray
    valid: jnp.ndarray
    wrinkle: jnp.ndarray
    wrinkle_direction: jnp.ndarray
    distance: jnp.ndarray
    pull_direction: jnp.ndarray
    single_point: jnp.ndarray
    single_grasp_direction: jnp.ndarray
    single_arm: jnp.ndarray
    dual_points: jnp.ndarray
    dual_grasp_directions: jnp.ndarray
    start_points: jnp.ndarray


def _march(mask, start_rc, dir_rc, n_steps, step):
    """Last garment cell along a ray: ``(rc (2,), distance in steps, found)``."""
    h, w = mask.shape
    k = jnp.arange(1, n_steps + 1, dtype=jnp.float32)[:, None]
    pts = start_rc[None, :] + k * step * dir_rc[None, :]
    r = jnp.round(pts[:, 0]).astype(jnp.int32)
    c = jnp.round(pts[:, 1]).astype(jnp.int32)
    inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
    on = inside & mask[jnp.clip(r, 0, h - 1), jnp.clip(c, 0, w - 1)]
    # the first sample off the garment; the contour is the sample before it
    off = ~on
    first_off = jnp.argmax(off)
    found = jnp.any(off) & (first_off > 0)
    last = jnp.maximum(first_off - 1, 0)
    return pts[last], (last + 1).astype(jnp.float32), found


def _contour_normal(mask, rc, window, fallback):
    """Inward unit normal ``(x, y)`` of the garment outline near ``rc`` (pixels)."""
    h, w = mask.shape
    m = jnp.pad(mask, window + 1)
    inner = m & jnp.roll(m, 1, 0) & jnp.roll(m, -1, 0) & jnp.roll(m, 1, 1) & jnp.roll(m, -1, 1)
    outline = m & ~inner
    r0 = jnp.clip(jnp.round(rc[0]).astype(jnp.int32), 0, h - 1)
    c0 = jnp.clip(jnp.round(rc[1]).astype(jnp.int32), 0, w - 1)
    size = 2 * window + 1
    patch = jax.lax.dynamic_slice(outline, (r0 + 1, c0 + 1), (size, size)).astype(jnp.float32)
    inside = jax.lax.dynamic_slice(m, (r0 + 1, c0 + 1), (size, size)).astype(jnp.float32)
    off = jnp.arange(size, dtype=jnp.float32) - window
    yy, xx = jnp.meshgrid(off, off, indexing="ij")
    n = jnp.maximum(patch.sum(), 1.0)
    mx, my = (patch * xx).sum() / n, (patch * yy).sum() / n
    a = (patch * (xx - mx) ** 2).sum() / n
    b = (patch * (xx - mx) * (yy - my)).sum() / n
    c = (patch * (yy - my) ** 2).sum() / n
    theta = 0.5 * jnp.arctan2(2 * b, a - c + 1e-12)
    tangent = jnp.stack([jnp.cos(theta), jnp.sin(theta)])
    normal = jnp.stack([-tangent[1], tangent[0]])
    # point it into the garment: towards the centroid of the window's garment cells
    ni = jnp.maximum(inside.sum(), 1.0)
    towards = jnp.stack([(inside * xx).sum() / ni, (inside * yy).sum() / ni])
    normal = jnp.where(normal @ towards < 0, -normal, normal)
    ok = patch.sum() >= 3
    return jnp.where(ok, normal, fallback)


@functools.partial(jax.jit, static_argnames=())
def plan_one(features, params: FlattenParams, rank=0, flip=False) -> FlattenPlan:
    """The heuristic on one frame's features (unjitted; vmap/jit it, or use plan_flattening).

    ``rank`` picks the wrinkle: 0 the largest (the paper's choice), 1 the next, ...; ``flip``
    pulls towards the other side of it. Both are for a planner that cannot reach the first
    choice's grasp points.
    """
    hm = features.height_map
    dy, dx = hm.spacing
    w = features.wrinkles
    mask = features.garment
    k = jnp.asarray(rank, jnp.int32)  # wrinkles are sorted by volume: 0 is the largest
    has = (k < w.valid.shape[0]) & w.valid[jnp.minimum(k, w.valid.shape[0] - 1)]
    axis = w.axis[k]  # (x, y) metric grid direction
    perp = jnp.stack([-axis[1], axis[0]])
    mids = w.midpoints[k]  # (3, 2) row/col at u = -1/2, 0, +1/2
    perp_rc = jnp.stack([perp[1] / dy, perp[0] / dx])
    perp_rc = perp_rc / jnp.linalg.norm(perp_rc)
    n_steps = int(params.max_ray / (params.step_px * min(dx, dy)))
    ends, dists, founds = [], [], []
    for sgn in (1.0, -1.0):
        e, d, f = jax.vmap(lambda s, sgn=sgn: _march(mask, s, sgn * perp_rc, n_steps, params.step_px))(mids)
        ends.append(e)
        dists.append(d)
        founds.append(f)
    ends, dists, founds = jnp.stack(ends), jnp.stack(dists), jnp.stack(founds)  # (2 sides, 3 starts, ...)
    total = jnp.where(founds, dists, jnp.inf).sum(1)
    if params.side == "near":
        side = jnp.argmin(total)
    elif params.side in ("positive", "negative"):
        side = jnp.asarray(0 if params.side == "positive" else 1)
    else:
        raise ValueError(f"side must be 'near', 'positive' or 'negative', got {params.side!r}")
    side = jnp.where(jnp.asarray(flip), 1 - side, side)
    sgn = jnp.where(side == 0, 1.0, -1.0)
    pull_xy = sgn * perp
    pts = ends[side]  # (3, 2) row/col
    ok_side = founds[side]

    def world_point(rc):
        r, c = rc[0], rc[1]
        hh = hm.height[
            jnp.clip(jnp.round(r).astype(jnp.int32), 0, mask.shape[0] - 1),
            jnp.clip(jnp.round(c).astype(jnp.int32), 0, mask.shape[1] - 1),
        ]
        return hm.to_world(r, c, hh)

    def world_dir(xy):
        v = xy[0] * hm.u_axis + xy[1] * hm.v_axis
        return v / jnp.maximum(jnp.linalg.norm(v), 1e-12)

    normals = jax.vmap(lambda rc: _contour_normal(mask, rc, params.contour_window, -pull_xy))(pts)
    wpts = jax.vmap(world_point)(pts)
    wnorm = jax.vmap(world_dir)(normals)
    pull_w = world_dir(pull_xy)
    # dual: points from the two halves; row 0 for the right arm (smaller world x)
    dual = jnp.stack([wpts[0], wpts[2]])
    dual_n = jnp.stack([wnorm[0], wnorm[2]])
    swap = dual[0, 0] > dual[1, 0]
    dual = jnp.where(swap, dual[::-1], dual)
    dual_n = jnp.where(swap, dual_n[::-1], dual_n)
    valid = has & jnp.all(ok_side)
    done = features.halt | ~valid
    return FlattenPlan(
        done=done,
        valid=valid,
        wrinkle=k,
        wrinkle_direction=world_dir(axis),
        distance=jnp.where(valid, w.pull_distance[k], 0.0),
        pull_direction=pull_w,
        single_point=wpts[1],
        single_grasp_direction=wnorm[1],
        single_arm=(pull_w[0] > 0).astype(jnp.int32),
        dual_points=dual,
        dual_grasp_directions=dual_n,
        start_points=jax.vmap(world_point)(mids),
    )


_plan_single = jax.jit(plan_one)
_plan_batch = jax.jit(jax.vmap(plan_one, in_axes=(0, None, 0, 0)))


def plan_flattening(features, params: FlattenParams | None = None, rank=None, flip=None) -> FlattenPlan:
    """The flattening action for one frame's features, or a batch (leading axis), jitted.

    Args:
      features: :class:`~jaxcloth.geometry.Features` of one frame or a batch.
      params: :class:`FlattenParams`.
      rank: which wrinkle to flatten by volume rank (0 the largest, default); an int, or one per
        frame of a batch.
      flip: pull towards the other side of the wrinkle than ``params.side`` picks (default
        False); a bool, or one per frame.
    """
    params = params or FlattenParams()
    rank = 0 if rank is None else rank
    flip = False if flip is None else flip
    if features.wrinkles.valid.ndim == 1:
        return _plan_single(features, params, rank, flip)
    b = features.wrinkles.valid.shape[0]
    rank = jnp.broadcast_to(jnp.asarray(rank, jnp.int32), (b,))
    flip = jnp.broadcast_to(jnp.asarray(flip, bool), (b,))
    return _plan_batch(features, params, rank, flip)

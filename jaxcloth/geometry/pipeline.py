"""``perceive(frame, params) -> Features``: the whole perception hierarchy in one jitted call.

    depth frame → table-relative height map → curvatures → shape types → ridges and contours
    → ridge points → segments → wrinkles (5th-order polynomial, Hough split) → triplets along
    the polynomial normals → wrinkle width, height, length, volume, pull distance → halting
    → grasp candidates (Mahalanobis central-point filter, normals, rotations, rankings).

:class:`PerceptionParams` (``geometry/params.py``) holds every threshold with the paper's value
as default. Numeric thresholds and the smoothing scale are array leaves, so a new value, or
``jax.vmap(perceive, in_axes=(None, 0))`` over a params pytree with stacked leaves, does not
recompile; sizes, windows and the kernels' bound ``sigma_max`` are static fields.
``jax.vmap(perceive, in_axes=(0, None))`` runs a batch of frames; under ``vmap``/``jit`` the grid
spacing must be given (``params.spacing``) because array sizes depend on it. A concrete frame's
grid spacing is its pixels' footprint at the table moved up :func:`spacing_ladder`, so frames of
one camera share one compiled function (:func:`compiled_count` says how many there are).
Quantification (triplet means, length, volume, ranking) is ``geometry/quantify.py``.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth.compile_cache import persistent_jit
from jaxcloth.geometry.curvature import surface_curvatures
from jaxcloth.geometry.filters import box_sum
from jaxcloth.geometry.frame import DepthFrame, HeightMap
from jaxcloth.geometry.garment import GarmentMask, garment_mask, height_noise, mask_extent
from jaxcloth.geometry.grasp_candidates import GraspCandidates, grasp_candidates
from jaxcloth.geometry.image_mask import image_mask_on_grid
from jaxcloth.geometry.noise import auto_sigma
from jaxcloth.geometry.params import PerceptionParams, prepare, sigma_ladder, spacing_ladder, warn_new_bound
from jaxcloth.geometry.plane import table_plane
from jaxcloth.geometry.quantify import Wrinkles, quantify_wrinkles
from jaxcloth.geometry.resample import grid_spacing, height_map
from jaxcloth.geometry.shape_index import shape_types
from jaxcloth.geometry.topology import laplacian, ridges, zero_crossings
from jaxcloth.geometry.triplets import Triplets, bilinear, geodesic_surface, match_triplets
from jaxcloth.geometry.wrinkles import (
    group_wrinkles,
    poly_slope,
    select_ridge_points,
)
from jaxcloth.xla_fusion import compute_once

__all__ = [
    "PerceptionParams",
    "Features",
    "Wrinkles",
    "perceive",
    "perceive_batch",
    "sigma_ladder",
    "spacing_ladder",
    "compiled_count",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Features:
    """Everything :func:`perceive` finds in one frame (leading batch axes under ``vmap``).

    Attributes:
      height_map: the :class:`HeightMap` (grid, plane, heights).
      k_max, k_min: ``(H, W)`` principal curvatures, 1/m.
      types: ``(H, W)`` int8 shape types (0 cup … 8 cap, 9 plane).
      ridges, contours: ``(H, W)`` bool masks.
      garment: ``(H, W)`` bool garment mask (:func:`~jaxcloth.geometry.garment_mask`: above
        the noise-set threshold, opened, its large components, holes filled).
      segmentation: the :class:`~jaxcloth.geometry.GarmentMask` (mask, threshold, noise, area,
        bounding box).
      triplets: :class:`Triplets`, ``N = max_triplets``; ``wrinkle`` gives each one's slot.
      triplet_wrinkle: ``(N,)`` int32 wrinkle index (into ``wrinkles``, −1 none).
      wrinkles: :class:`Wrinkles`, ``K = max_wrinkles``, largest volume first.
      grasp: :class:`GraspCandidates` over the triplets.
      halt: scalar bool: every pull distance is below ``halt_distance`` (the garment is flat).
      max_pull: scalar, the largest pull distance, m.
      sigma: scalar, the curvature smoothing scale used, m (``params.sigma`` clipped to
        ``sigma_max``, or the perception's own choice with ``params.sigma_auto``).
    """

    height_map: HeightMap
    k_max: jnp.ndarray
    k_min: jnp.ndarray
    types: jnp.ndarray
    ridges: jnp.ndarray
    contours: jnp.ndarray
    garment: jnp.ndarray
    segmentation: GarmentMask
    triplets: Triplets
    triplet_wrinkle: jnp.ndarray
    wrinkles: Wrinkles
    grasp: GraspCandidates
    halt: jnp.ndarray
    max_pull: jnp.ndarray
    sigma: jnp.ndarray


def _perceive_heights(hm: HeightMap, params: PerceptionParams, garment_image=None, frame=None) -> Features:
    spacing = hm.spacing
    dy, dx = spacing
    h = hm.height
    valid = hm.valid
    sg = jax.lax.stop_gradient
    noise = height_noise(sg(h), valid)  # the raw height's noise: for sigma and the garment mask
    if params.sigma_auto:  # the scale is a choice made on the data: no gradient through it
        sigma = auto_sigma(sg(h), valid, spacing, minimum=params.sigma, maximum=params.sigma_max, noise=noise)
    else:
        sigma = jnp.minimum(params.sigma, params.sigma_max)
    params = dataclasses.replace(params, sigma=sigma)
    curv = surface_curvatures(
        h,
        spacing,
        sigma=params.sigma,
        sigma_max=None if params.method == "bspline" else params.sigma_max,
        method=params.method,
        knot_spacing=params.knot_spacing,
        penalty=params.penalty,
        valid=valid,
        filled=True,
    )
    types = shape_types(
        curv.k_max,
        curv.k_min,
        plane_eps=params.plane_eps,
        majority_window=params.majority_window,
        valid=valid,
    )
    ridge = ridges(curv, min_k_max=params.min_k_max, max_along_ratio=params.ridge_along_ratio, types=types)
    # the contours' template spans half the smoothing scale (mesh facets, sensor noise)
    half = None if params.sigma_max is None else 0.5 * params.sigma_max
    lap = laplacian(
        h,
        spacing,
        window=params.contour_window,
        scale=None if half is None else 0.5 * params.sigma,
        scale_max=half,
    )
    contours = zero_crossings(lap, valid, params.contour_min_slope, spacing)

    # garment mask and its outline (geometry/garment.py); ridges and contours live on the
    # garment, and ridges on its outline are the garment's edge, not wrinkles. Holes inside it
    # (occlusion shadows behind a wrinkle, dropouts) are garment: else their rims would be an
    # outline where grasp rays stop, on the wrinkle
    gmask = garment_mask(
        h,
        valid,
        spacing,
        noise=noise,
        min_height=params.garment_height,
        noise_factor=params.garment_noise_factor,
        min_area=params.garment_min_area,
        min_fraction=params.garment_min_fraction,
        radius=params.garment_radius,
        gap=params.occlusion_gap,
    )
    if garment_image is not None:  # a mask from colour, in the frame's pixels, replaces it
        colour = image_mask_on_grid(garment_image, frame, hm)
        gmask = dataclasses.replace(gmask, mask=colour, **mask_extent(colour, spacing))
    garment = gmask.mask
    ridge = ridge & garment
    contours = contours & garment
    margin_px = int(round(params.edge_margin / min(dx, dy)))
    if margin_px > 0:
        near_edge = box_sum(~garment, 2 * margin_px + 1) > 0
        ridge_pts = ridge & ~near_edge
    else:
        ridge_pts = ridge

    # Structure (which points, which wrinkle, which direction) carries no gradient; the
    # measurements along it (heights, contour crossings, geodesics) do.
    pts = compute_once(functools.partial(select_ridge_points, n=params.max_triplets))(ridge_pts, curv.k_max)
    pr, pc = pts.rc[:, 0], pts.rc[:, 1]
    cdir = sg(jnp.stack([curv.dir_x[pr, pc], curv.dir_y[pr, pc]], -1))
    tangent = jnp.stack([-cdir[:, 1], cdir[:, 0]], -1)
    ridge_rc = _subpixel_ridge(sg(curv.k_max), pts.rc, cdir, spacing)
    xy = jnp.stack([ridge_rc[:, 1] * dx, ridge_rc[:, 0] * dy], -1)

    def grouping(pts, xy, tangent, link_distance, link_angle, split_rmse, hough_min_angle, height, bridge):
        return group_wrinkles(
            pts,
            xy,
            tangent,
            spacing,
            max_segments=params.max_segments,
            max_wrinkles=params.max_wrinkles,
            link_distance=link_distance,
            link_angle=link_angle,
            split_rmse=split_rmse,
            hough_min_angle=hough_min_angle,
            split_depth=params.split_depth,
            min_points=params.min_wrinkle_points,
            corner_radius=params.corner_radius,
            height=height,
            bridge_distance=bridge,
        )

    # the point lists are materialised once (else XLA recomputes their gathers in every consumer)
    groups = compute_once(grouping)(
        pts,
        xy,
        tangent,
        params.link_distance,
        params.link_angle,
        params.split_rmse,
        params.hough_min_angle,
        sg(curv.height),
        params.bridge_distance,
    )
    k = params.max_wrinkles
    lab = groups.label
    slot = jnp.clip(lab, 0, k - 1)
    in_w = lab >= 0

    # triplet direction: the normal of the wrinkle polynomial (paper §IV-E), else k_max's direction
    ax = groups.axis[slot]
    perp = jnp.stack([-ax[:, 1], ax[:, 0]], -1)
    u = ((xy - groups.centroid[slot]) * ax).sum(-1) / groups.u_scale[slot]
    slope = poly_slope(groups.coeffs[slot], u) / groups.u_scale[slot]
    t_xy = ax + slope[:, None] * perp
    t_xy = t_xy / jnp.linalg.norm(t_xy, axis=-1, keepdims=True)
    n_poly = jnp.stack([-t_xy[:, 1], t_xy[:, 0]], -1)
    direction = jnp.where(in_w[:, None], n_poly, cdir)

    max_steps = int(math.ceil(params.max_half_width / (params.step_px * min(dx, dy))))
    max_gap = int(math.ceil(params.occlusion_gap / (params.step_px * min(dx, dy))))
    max_climb = int(math.ceil(params.crest_climb / (params.step_px * min(dx, dy))))

    def triplets(h, lap, types, valid, ridge_rc, direction, point_valid, hm, descent, path_height):
        return match_triplets(
            h,
            lap,
            types,
            valid,
            ridge_rc,
            direction,
            point_valid,
            hm.to_world,
            spacing,
            max_steps=max_steps,
            step_px=params.step_px,
            descent_height=descent,
            max_gap=max_gap,
            path_height=path_height,
            max_climb=max_climb,
        )

    # the descent runs on the smoothed surface, across unmeasured cells on the filled height
    descent = jnp.where(valid, curv.height, h)
    path = geodesic_surface(h, params.geodesic_sigma, spacing)
    trip = compute_once(triplets)(h, lap, types, valid, ridge_rc, direction, pts.valid, hm, descent, path)

    wrinkles, trip_w = quantify_wrinkles(trip, groups, u, params, spacing, gmask.noise)
    max_pull = jnp.max(jnp.where(wrinkles.valid, wrinkles.pull_distance, 0.0))
    grasp = grasp_candidates(
        trip,
        hm,
        window=params.mahalanobis_window,
        threshold=params.mahalanobis_threshold,
        min_neighbours=params.min_neighbours,
        normal_window=params.normal_window,
    )
    return Features(
        height_map=hm,
        k_max=curv.k_max,
        k_min=curv.k_min,
        types=types,
        ridges=ridge,
        contours=contours,
        garment=garment,
        segmentation=gmask,
        triplets=trip,
        triplet_wrinkle=trip_w,
        wrinkles=wrinkles,
        grasp=grasp,
        halt=max_pull < params.halt_distance,
        max_pull=max_pull,
        sigma=sigma,
    )


def _subpixel_ridge(k_max, rc, direction_xy, spacing):
    """Ridge points moved to the vertex of a parabola through ``k_max`` across the ridge."""
    dy, dx = spacing
    pr, pc = direction_xy[:, 1] / dy, direction_xy[:, 0] / dx
    nrm = jnp.sqrt(pr**2 + pc**2)
    step = jnp.stack([pr, pc], -1) / jnp.where(nrm > 0, nrm, 1.0)[:, None]
    p0 = rc.astype(jnp.float32)
    k0 = k_max[rc[:, 0], rc[:, 1]]
    kf = bilinear(k_max, p0[:, 0] + step[:, 0], p0[:, 1] + step[:, 1])
    kb = bilinear(k_max, p0[:, 0] - step[:, 0], p0[:, 1] - step[:, 1])
    curv = kf + kb - 2 * k0
    delta = jnp.where(curv < 0, 0.5 * (kb - kf) / jnp.where(curv < 0, curv, -1.0), 0.0)
    delta = jax.lax.stop_gradient(jnp.clip(delta, -0.5, 0.5))
    return p0 + delta[:, None] * step


def _height_map(frame: DepthFrame, params: PerceptionParams, spacing, plane=None) -> HeightMap:
    if plane is None and params.plane is not None:
        plane = jnp.asarray(params.plane, jnp.float32)
    return height_map(
        frame,
        plane=plane,
        spacing=spacing,
        shape=params.shape,
        tolerance=params.resample_tolerance,
        plane_fit=dict(inlier_threshold=params.plane_threshold),
    )


@persistent_jit(static_argnames=("spacing",))
def _perceive_jit(frame: DepthFrame, params: PerceptionParams, spacing, plane, garment=None) -> Features:
    return _perceive_heights(_height_map(frame, params, spacing, plane), params, garment, frame)


def perceive(
    frame: DepthFrame, params: PerceptionParams | None = None, *, garment=None, plane=None
) -> Features:
    """Run the whole perception on one depth frame (jit-compiled; see the module docstring).

    Args:
      frame: a single :class:`DepthFrame`.
      params: :class:`PerceptionParams` (defaults: the paper's values). Its array leaves may be
        traced (``vmap`` over parameter values); ``params.spacing`` must be set when ``frame``
        itself is traced.
      garment: optional ``(H, W)`` bool garment mask in the frame's pixels (from colour:
        :func:`jaxcloth.stereo.segment` of an RGB image registered to the depth); it replaces
        the mask from depth (:func:`~jaxcloth.geometry.garment_mask`), read at each grid cell's
        projection (:func:`~jaxcloth.geometry.image_mask_on_grid`). One more compile.
      plane: optional ``(4,)`` world table plane of a concrete frame (default
        :func:`table_plane`: ``params.plane`` or fitted), e.g. the one a camera loop already
        fitted for :func:`~jaxcloth.geometry.suggest_sigma`.

    Returns:
      :class:`Features`.
    """
    params = PerceptionParams() if params is None else params
    traced = isinstance(frame.depth, jax.core.Tracer)
    if traced and params.spacing is None:
        raise ValueError("perceive under jit/vmap needs params.spacing (the grid spacing, metres)")
    if frame.depth.ndim != 2:
        raise ValueError(
            f"perceive takes one frame (H, W), got depth {frame.depth.shape}: use perceive_batch "
            "(or jax.vmap with params.spacing) for a batch"
        )
    if garment is not None:
        garment = jnp.asarray(garment)
        if garment.shape != frame.depth.shape or garment.dtype != jnp.bool_:
            raise ValueError(
                f"garment must be a bool mask of the frame's pixels {tuple(frame.depth.shape)}, got "
                f"{garment.dtype} {tuple(garment.shape)}"
            )
    if traced:
        plane = None
    elif plane is None:
        plane = table_plane(frame, params)
    else:
        plane = jnp.asarray(plane, jnp.float32).reshape(4)
    if params.spacing is None:
        spacing = grid_spacing(frame, plane)
    else:
        spacing = params.spacing if np.isscalar(params.spacing) else tuple(float(s) for s in params.spacing)
    params = prepare(params, spacing)
    if not traced:
        warn_new_bound(frame.depth.shape, spacing, params.sigma_max)
    return _perceive_jit(frame, params, spacing, plane, garment)


@persistent_jit(static_argnames=("spacing", "per_frame"))
def _perceive_map(
    frames: DepthFrame, params: PerceptionParams, spacing, per_frame: bool, active: jnp.ndarray
) -> Features:
    def one(frame, p):
        return _perceive_heights(_height_map(frame, p, spacing), p)

    def skipped(frame, p):
        out = jax.eval_shape(one, frame, p)
        return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), out)

    def body(a):
        frame, p, on = a
        return jax.lax.cond(on, one, skipped, frame, p)

    if per_frame:
        return jax.lax.map(body, (frames, params, active))
    return jax.lax.map(lambda a: body((a[0], params, a[1])), (frames, active))


def perceive_batch(
    frames: DepthFrame,
    params: PerceptionParams | None = None,
    *,
    per_frame: bool = False,
    active=None,
) -> Features:
    """``perceive`` over a batch of frames with leading axis B (needs ``params.spacing``).

    One compiled call that loops over the frames (``lax.map``): on a CPU this is faster than
    ``jax.vmap(perceive, in_axes=(0, None))`` (which also works and gives the same result),
    because data-dependent shortcuts (no hole to fill, no wrinkle to split, searches that end
    early) stay shortcuts per frame instead of running for the whole batch.

    Args:
      frames: a :class:`DepthFrame` batch, leading axis B.
      params: shared parameters, or with ``per_frame`` one value per frame in every array leaf
        (leading axis B, e.g. from :meth:`PerceptionParams.sweep`): frame ``i`` is perceived with
        parameter row ``i``, in the same compiled call.
      active: optional ``(B,)`` bool: frames where it is False are not perceived (their
        features are all zeros, ``halt`` False) and cost nothing. A fixed batch size with some
        slots idle (an episode runner whose worlds finish at different times) then keeps one
        compiled function without paying for the idle slots; the active frames' features are
        the same as without the mask.

    Returns:
      :class:`Features` with leading axis B.
    """
    params = PerceptionParams() if params is None else params
    if params.spacing is None:
        raise ValueError("perceive_batch needs params.spacing (the grid spacing, metres)")
    b = frames.depth.shape[0]
    if per_frame:
        for name, leaf in _array_leaves(params).items():
            if jnp.shape(leaf)[:1] != (b,):
                raise ValueError(f"per_frame params: leaf {name!r} has shape {jnp.shape(leaf)}, needs ({b},)")
    if active is None:
        active = jnp.ones(b, bool)
    else:
        if jnp.shape(active) != (b,):
            raise ValueError(f"active must have shape ({b},) (one flag per frame), got {jnp.shape(active)}")
        if not jnp.issubdtype(jnp.result_type(active), jnp.bool_):
            raise ValueError(f"active must be bool, got dtype {jnp.result_type(active)}")
    spacing = params.spacing if np.isscalar(params.spacing) else tuple(float(s) for s in params.spacing)
    return _perceive_map(frames, prepare(params, spacing), spacing, per_frame, jnp.asarray(active))


def _array_leaves(params: PerceptionParams) -> dict:
    return {
        f.name: getattr(params, f.name) for f in dataclasses.fields(params) if not f.metadata.get("static")
    }


def compiled_count() -> int:
    """How many compiled variants of :func:`perceive` this process holds (one per frame shape,
    grid spacing and static parameters): a camera loop's check that nothing recompiles."""
    return _perceive_jit.cache_size()

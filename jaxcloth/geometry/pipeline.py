"""``perceive(frame, params) -> Features``: the whole perception hierarchy in one jitted call.

    depth frame → table-relative height map → curvatures → shape types → ridges and contours
    → ridge points → segments → wrinkles (5th-order polynomial, Hough split) → triplets along
    the polynomial normals → wrinkle width, height, length, volume, pull distance → halting
    → grasp candidates (Mahalanobis central-point filter, normals, rotations, rankings).

:class:`PerceptionParams` holds every threshold with the paper's value as default. Numeric
thresholds are array leaves, so ``jax.vmap(perceive, in_axes=(None, 0))`` over a params pytree
with stacked leaves sweeps them without recompiling; sizes, smoothing scales and windows are
static fields (changing them recompiles). ``jax.vmap(perceive, in_axes=(0, None))`` runs a batch of
frames; under ``vmap``/``jit`` the grid spacing must be given (``params.spacing``) because array
sizes depend on it.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxcloth._xla import compute_once
from jaxcloth.geometry.curvature import surface_curvatures
from jaxcloth.geometry.filters import box_sum
from jaxcloth.geometry.frame import DepthFrame, HeightMap, default_grid_spacing, fit_table_plane, height_map
from jaxcloth.geometry.garment import GarmentMask, garment_mask
from jaxcloth.geometry.grasp import GraspCandidates, grasp_candidates
from jaxcloth.geometry.shape_index import shape_types
from jaxcloth.geometry.topology import laplacian, ridges, shift
from jaxcloth.geometry.triplets import Triplets, match_triplets
from jaxcloth.geometry.wrinkles import (
    group_wrinkles,
    poly_eval,
    poly_slope,
    select_ridge_points,
)

__all__ = [
    "PerceptionParams",
    "Features",
    "Wrinkles",
    "perceive",
    "perceive_batch",
    "sigma_ladder",
    "spacing_ladder",
    "table_plane",
    "grid_spacing",
]


def _static(default, doc=""):
    return dataclasses.field(default=default, metadata=dict(static=True, doc=doc))


def _leaf(default, doc=""):
    return dataclasses.field(
        default_factory=lambda: jnp.asarray(default, jnp.float32), metadata=dict(doc=doc)
    )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PerceptionParams:
    """Every threshold of the perception; paper values by default (sources per field).

    Array leaves (sweepable with ``vmap``):
      plane_eps: curvedness (1/m) below which a pixel is "plane" (ours; 0.5 m⁻¹ = 2 m radius).
      min_k_max: ridge threshold on ``k_max``, 1/m (ours; keeps 0.5 cm × 10 cm wrinkles).
      ridge_along_ratio: ridge sharpness test, see :func:`ridges` (ours).
      contour_min_slope: Laplacian change across a contour, 1/m² (ours).
      link_distance: metres between segment ends to link (REFERENCE §2.5 suggests ~5 px; a
        crossing leaves a gap about one wrinkle width wide in both crests: ours 3 cm).
      link_angle: degrees of tangent disagreement when linking (REFERENCE §2.5: ~30°; ours 25°
        so that wrinkles crossing at 30° are not joined).
      bridge_distance: straight wrinkle parts up to this far apart (m) are re-linked when the
        surface between their ends stays at least 3/4 of the lower end's height: the crest
        runs on through the gap, over the dome where two crossing wrinkles add up or under a
        higher wrinkle lying across it (ours: 0.1 m; 0 turns it off).
      split_rmse: polynomial RMSE that triggers Hough splitting, metres (paper Alg. 1: 2 px of
        its stereo head, ≈0.25 mm/px at 1 m, so 0.5 mm; our ridge points are sub-pixel).
      hough_min_angle: degrees between the two Hough peaks (paper Alg. 1: 20°).
      coeff_spring: pull-distance coefficient (paper §V-B: 1.10).
      halt_distance: garment is flat when every pull distance is below this, m (paper: 0.5 cm).
      triplet_tolerance: a wrinkle's width, height and pull distance average its triplets
        within this fraction of its median width and height (ours: 0.25; the paper averages
        all, but near crossings and occlusions triplets measure another profile).
      triplet_symmetry: ... and only its symmetric triplets: the two contour points' distances
        from the ridge point differ by at most this fraction of their sum (ours: 0.1). A
        wrinkle's cross-section is symmetric about its crest (the contours are the Laplacian's
        zero crossings, unchanged by a slope); where another wrinkle runs within a width, one
        contour point lies on it and the triplet is lopsided (at a 30° crossing, most are). A
        wrinkle without any symmetric triplet averages all of them.
      mahalanobis_threshold: central-point outlier threshold (paper §V-A: 0.5).
      min_wrinkle_height: wrinkles whose mean triplet height is lower are dropped, m (ours:
        1 mm, below what the halting rule can ever act on).
      min_wrinkle_aspect: wrinkles shorter than this times their width are dropped (ours: 1; a
        wrinkle is elongated, and the fragments where two crests meet are not).
      garment_height: the garment mask's lowest height threshold, m (ours: 1 mm, the cloth's
        thickness on ideal depth).
      garment_noise_factor: ... and its threshold is at least this many times the table's
        measured height spread above the table's level (ours: 3; Kinect-class frames: 1–2 mm).
      garment_min_area: garment components smaller than this are table, m² (ours: 20 cm²).
      garment_min_fraction: ... and so are those under this fraction of the largest (ours: 0.05).
      sigma: curvature smoothing scale, m (the Gaussian derivatives' standard deviation; ours:
        2 mm, more for noisy depth, see :func:`jaxcloth.geometry.suggest_sigma`). Clipped to
        ``sigma_max``.

    Static fields (recompile when changed):
      sigma_max: the largest ``sigma`` (m) the compiled kernels hold: it sizes the Gaussian
        windows (``3.5 sigma_max`` per side), so any ``sigma`` up to it runs in the same
        compiled function. None (the default): the step of a ladder of √2 steps from 1 mm
        (1, 1.41, 2, 2.83, 4, … mm) that holds ``sigma``, set at construction; a larger
        ``sigma`` given to :meth:`replace` or :meth:`sweep` moves it up the ladder, and
        :func:`perceive` refuses a concrete ``sigma`` above it;
      method: ``"gaussian"`` or ``"bspline"`` (the B-spline's knots are static: with
      ``knot_spacing`` None they come from the concrete ``sigma``, which then recompiles);
      knot_spacing: B-spline knots, px (None: from sigma); penalty: P-spline λ;
      majority_window: shape-type majority filter, px (ours: 5);
      contour_window: Laplace template, px (paper: 16);
      max_half_width: longest triplet search per side, m; step_px: search step, px;
      occlusion_gap: the longest run of unmeasured cells (an occlusion shadow behind a steep
      flank, a dropout) a triplet search may cross on the filled height, m (ours: 15 mm; 0:
      none, the paper's strict rule, which loses every wrinkle whose far flank is hidden);
      resample_tolerance: a height-map cell whose orthographic resampling still moves by more
        than this after its last iteration is unmeasured, m (ours: 2 mm; see
        :func:`~jaxcloth.geometry.height_map`; noisy depth needs more);
      max_triplets, max_segments, max_wrinkles: padded sizes;
      split_depth: Hough splitting rounds (ours: 2); min_wrinkle_points: ridge points per
      wrinkle (ours: 6); min_wrinkle_triplets: averaged triplets a wrinkle needs (ours: 3; the
      fragments left where two crests meet have one or two); mahalanobis_window: px (paper:
      32); min_neighbours: triplets in it;
      normal_window: px for grasp normals; spacing: grid spacing (m, None: from the frame);
      shape: grid shape (None: the image's); plane: world table plane ``(n, d)`` as a tuple
      (None: fitted); plane_threshold: RANSAC inlier band, m; edge_margin: ridge points this
      close to the garment's outline are dropped (the outline of a flat garment is a step, not a
      wrinkle), m (ours: 6 mm); corner_radius: ridge points where the ridge tangents within
      this radius spread over more than ``link_angle`` end their segment, m (ours: 7.5 mm; see
      :func:`group_wrinkles`; 0 turns it off); garment_radius: the garment mask's opening and
      closing half-size, m (ours: 4 mm).
    """

    plane_eps: jnp.ndarray = _leaf(0.5)
    min_k_max: jnp.ndarray = _leaf(1.0)
    ridge_along_ratio: jnp.ndarray = _leaf(0.1)
    contour_min_slope: jnp.ndarray = _leaf(5.0)
    link_distance: jnp.ndarray = _leaf(0.03)
    link_angle: jnp.ndarray = _leaf(25.0)
    bridge_distance: jnp.ndarray = _leaf(0.1)
    split_rmse: jnp.ndarray = _leaf(0.0005)
    hough_min_angle: jnp.ndarray = _leaf(20.0)
    coeff_spring: jnp.ndarray = _leaf(1.10)
    halt_distance: jnp.ndarray = _leaf(0.005)
    triplet_tolerance: jnp.ndarray = _leaf(0.25)
    triplet_symmetry: jnp.ndarray = _leaf(0.1)
    mahalanobis_threshold: jnp.ndarray = _leaf(0.5)
    min_wrinkle_height: jnp.ndarray = _leaf(0.001)
    min_wrinkle_aspect: jnp.ndarray = _leaf(1.0)
    garment_height: jnp.ndarray = _leaf(0.001)
    garment_noise_factor: jnp.ndarray = _leaf(3.0)
    garment_min_area: jnp.ndarray = _leaf(0.002)
    garment_min_fraction: jnp.ndarray = _leaf(0.05)
    sigma: jnp.ndarray = _leaf(0.002)

    sigma_max: float | None = _static(None)
    method: str = _static("gaussian")
    knot_spacing: float | None = _static(None)
    penalty: float = _static(0.0)
    majority_window: int = _static(5)
    contour_window: int = _static(16)
    max_half_width: float = _static(0.06)
    step_px: float = _static(1.0)
    occlusion_gap: float = _static(0.015)
    resample_tolerance: float = _static(0.002)
    max_triplets: int = _static(2048)
    max_segments: int = _static(96)
    max_wrinkles: int = _static(32)
    split_depth: int = _static(2)
    min_wrinkle_points: int = _static(6)
    min_wrinkle_triplets: int = _static(3)
    mahalanobis_window: int = _static(32)
    min_neighbours: int = _static(3)
    normal_window: int = _static(7)
    spacing: float | tuple[float, float] | None = _static(None)
    shape: tuple[int, int] | None = _static(None)
    plane: tuple[float, float, float, float] | None = _static(None)
    plane_threshold: float = _static(0.01)
    edge_margin: float = _static(0.006)
    corner_radius: float = _static(0.0075)
    garment_radius: float = _static(0.004)

    def __post_init__(self):
        # numbers given for array leaves become float32 arrays (a Python float is weakly typed
        # for jit: mixing the two would compile twice)
        for f in dataclasses.fields(self):
            x = getattr(self, f.name)
            if not f.metadata.get("static") and isinstance(x, (int, float, np.number, np.ndarray)):
                object.__setattr__(self, f.name, jnp.asarray(x, jnp.float32))
        # resolve the kernel bound from a concrete sigma (pytree unflattening passes tracers or
        # placeholders: then the bound is already set, or stays None and perceive says so)
        if self.sigma_max is None:
            bound = _sigma_bound(self.sigma)
            if bound is not None:
                object.__setattr__(self, "sigma_max", bound)

    def replace(self, **changes) -> PerceptionParams:
        """A copy with some fields changed (numbers become float32 array leaves). A new ``sigma``
        above ``sigma_max`` moves ``sigma_max`` up the ladder (unless it is given too)."""
        leaves = {f.name for f in dataclasses.fields(self) if not f.metadata.get("static")}
        changes = {k: (jnp.asarray(v, jnp.float32) if k in leaves else v) for k, v in changes.items()}
        if "sigma" in changes and "sigma_max" not in changes:
            changes["sigma_max"] = _grow_bound(self.sigma_max, changes["sigma"])
        return dataclasses.replace(self, **changes)

    @classmethod
    def sweep_names(cls) -> tuple[str, ...]:
        """The fields that are array leaves (sweepable without recompiling)."""
        return tuple(f.name for f in dataclasses.fields(cls) if not f.metadata.get("static"))

    @classmethod
    def leaf_range(cls, name: str) -> tuple[float, float]:
        """The values an array leaf may take, ``(low, high)`` inclusive (its unit's sensible
        domain: distances 0–1 m, angles 0–90°, fractions 0–1, curvatures 0–1000 1/m, …).

        Raises ``ValueError`` naming the leaves if ``name`` is not one."""
        if name not in _LEAF_RANGES:
            raise ValueError(
                f"unknown perception parameter {name!r}; the array leaves are {', '.join(cls.sweep_names())}"
            )
        return _LEAF_RANGES[name]

    @classmethod
    def sweep(cls, base: PerceptionParams | None = None, **values) -> PerceptionParams:
        """Params whose named leaves are stacked 1-D arrays (same length) and the rest broadcast.

        ``jax.vmap(perceive, in_axes=(None, 0))(frame, PerceptionParams.sweep(coeff_spring=[1, 1.1]))``
        """
        base = base or cls()
        lengths = {len(np.atleast_1d(v)) for v in values.values()}
        if len(lengths) != 1:
            raise ValueError(f"swept values must have one common length, got {sorted(lengths)}")
        (n,) = lengths
        leaves = {f.name for f in dataclasses.fields(base) if not f.metadata.get("static")}
        unknown = set(values) - leaves
        if unknown:
            raise ValueError(f"cannot sweep {sorted(unknown)}: not array leaves of PerceptionParams")
        out = {}
        for name in leaves:
            if name in values:
                out[name] = jnp.asarray(values[name], jnp.float32).reshape(n)
            else:
                out[name] = jnp.broadcast_to(getattr(base, name), (n,))
        if "sigma" in values:
            out["sigma_max"] = _grow_bound(base.sigma_max, out["sigma"])
        return dataclasses.replace(base, **out)


#: the ladder of sigma_max values: 1 mm × √2^k
_SIGMA_LADDER_BASE = 0.001


def sigma_ladder(sigma: float) -> float:
    """The smallest step of the ladder ``1 mm × √2^k`` (k ≥ 0) that holds ``sigma`` (m): the
    default :attr:`PerceptionParams.sigma_max`."""
    sigma = float(sigma)
    if not (np.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a positive number of metres, got {sigma!r}")
    k = max(0, math.ceil(2 * math.log2(sigma / _SIGMA_LADDER_BASE) - 1e-9))
    return round(_SIGMA_LADDER_BASE * 2 ** (k / 2), 9)


def _concrete_max(x):
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        a = np.asarray(x, np.float64)
    except (TypeError, ValueError):
        return None
    if a.size == 0 or not np.all(np.isfinite(a)):
        return None
    return float(a.max())


def _sigma_bound(sigma):
    m = _concrete_max(sigma)
    return None if m is None or m <= 0 else sigma_ladder(m)


def _grow_bound(current, sigma):
    new = _sigma_bound(sigma)
    if current is None or (new is not None and new > current):
        return new
    return current


# the domain of each array leaf (module: PerceptionParams.leaf_range)
_LEAF_RANGES = {
    "plane_eps": (0.0, 100.0),  # 1/m
    "min_k_max": (0.0, 1000.0),  # 1/m
    "ridge_along_ratio": (0.0, 1.0),
    "contour_min_slope": (0.0, 1e4),  # 1/m²
    "link_distance": (0.0, 1.0),  # m
    "link_angle": (0.0, 90.0),  # degrees
    "bridge_distance": (0.0, 1.0),  # m
    "split_rmse": (0.0, 0.1),  # m
    "hough_min_angle": (0.0, 90.0),  # degrees
    "coeff_spring": (0.0, 10.0),
    "halt_distance": (0.0, 0.5),  # m
    "triplet_tolerance": (0.0, 1.0),
    "triplet_symmetry": (0.0, 1.0),
    "mahalanobis_threshold": (0.0, 100.0),
    "min_wrinkle_height": (0.0, 0.2),  # m
    "min_wrinkle_aspect": (0.0, 100.0),
    "garment_height": (0.0, 0.2),  # m
    "garment_noise_factor": (0.0, 100.0),
    "garment_min_area": (0.0, 10.0),  # m²
    "garment_min_fraction": (0.0, 1.0),
    "sigma": (1e-4, 0.1),  # m
}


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


def _perceive_heights(hm: HeightMap, params: PerceptionParams) -> Features:
    spacing = hm.spacing
    dy, dx = spacing
    h = hm.height
    valid = hm.valid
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
    lap = laplacian(h, spacing, window=params.contour_window)
    contours = _zero_crossings(lap, valid, params.contour_min_slope, spacing)

    # garment mask and its outline (geometry/garment.py); ridges and contours live on the
    # garment, and ridges on its outline are the garment's edge, not wrinkles. Holes inside it
    # (occlusion shadows behind a wrinkle, dropouts) are garment: else their rims would be an
    # outline where grasp rays stop, on the wrinkle
    gmask = garment_mask(
        h,
        valid,
        spacing,
        min_height=params.garment_height,
        noise_factor=params.garment_noise_factor,
        min_area=params.garment_min_area,
        min_fraction=params.garment_min_fraction,
        radius=params.garment_radius,
    )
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
    sg = jax.lax.stop_gradient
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

    def triplets(h, lap, types, valid, ridge_rc, direction, point_valid, hm, descent):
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
        )

    # the descent runs on the smoothed surface, across unmeasured cells on the filled height
    descent = jnp.where(valid, curv.height, h)
    trip = compute_once(triplets)(h, lap, types, valid, ridge_rc, direction, pts.valid, hm, descent)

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
        & (height >= params.min_wrinkle_height)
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
    )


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


def _subpixel_ridge(k_max, rc, direction_xy, spacing):
    """Ridge points moved to the vertex of a parabola through ``k_max`` across the ridge."""
    from jaxcloth.geometry.triplets import bilinear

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


def _zero_crossings(lap, valid, min_slope, spacing):
    from jaxcloth.geometry.topology import _interior

    dy, dx = spacing
    out = jnp.zeros(lap.shape, bool)
    a = jnp.abs(lap)
    for (oy, ox), d, nearer in (
        ((0, 1), dx, jnp.less_equal),
        ((1, 0), dy, jnp.less_equal),
        ((0, -1), dx, jnp.less),
        ((-1, 0), dy, jnp.less),
    ):
        q = shift(lap, oy, ox)
        crossing = (lap * q < 0) & nearer(a, jnp.abs(q)) & (jnp.abs(lap - q) >= min_slope * d)
        out = out | (crossing & shift(valid, oy, ox))
    return out & valid & _interior(out.shape)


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


@functools.partial(jax.jit, static_argnames=("spacing",))
def _perceive_jit(frame: DepthFrame, params: PerceptionParams, spacing, plane) -> Features:
    return _perceive_heights(_height_map(frame, params, spacing, plane), params)


_fit_plane = jax.jit(
    fit_table_plane, static_argnames=("n_hypotheses", "n_samples", "seed", "refine_iterations")
)


def table_plane(frame: DepthFrame, params: PerceptionParams | None = None) -> jnp.ndarray:
    """The ``(4,)`` world table plane :func:`perceive` uses for a single concrete frame:
    ``params.plane`` if given, else :func:`fit_table_plane` (jit-compiled once per frame shape)."""
    params = PerceptionParams() if params is None else params
    if params.plane is not None:
        return jnp.asarray(params.plane, jnp.float32)
    return _fit_plane(frame, inlier_threshold=jnp.float32(params.plane_threshold))


def grid_spacing(frame: DepthFrame, plane) -> tuple[float, float]:
    """The static grid spacing ``(dy, dx)`` (m) :func:`perceive` uses for a concrete frame and
    its table plane: :func:`~jaxcloth.geometry.default_grid_spacing` moved up to
    :func:`spacing_ladder`."""
    return tuple(spacing_ladder(s) for s in default_grid_spacing(frame, plane))


#: steps per octave of the grid-spacing ladder (2^(1/8): 9 % apart)
SPACING_STEPS = 8


def spacing_ladder(spacing: float) -> float:
    """The grid spacing (m) :func:`perceive` uses for a frame whose pixels cover ``spacing`` m
    at the table: the next step up of the ladder ``1 mm × 2^(k/8)``, so that frames from one camera
    at table distances within a step (9 %) share one compiled function (the grid is then up to
    9 % coarser than the pixels). Up, never down: the grid has the image's shape, so a finer
    grid would crop the image's border."""
    spacing = float(spacing)
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"grid spacing must be a positive number of metres, got {spacing!r}")
    k = math.ceil(SPACING_STEPS * math.log2(spacing / 1e-3) - 0.01)  # within 0.1 % counts as on it
    return float(1e-3 * 2.0 ** (k / SPACING_STEPS))


def _prepare(params: PerceptionParams, spacing) -> PerceptionParams:
    """Check the static bounds against concrete leaves (before any work) and fix the B-spline's
    knots from a concrete sigma."""
    if params.sigma_max is None:
        raise ValueError(
            "params.sigma_max is unset and sigma is traced: give PerceptionParams(sigma_max=...) "
            "(metres, the largest sigma to be used)"
        )
    sigma = _concrete_max(params.sigma)
    if sigma is not None:
        lo, hi = _LEAF_RANGES["sigma"]
        if not (lo <= sigma <= hi):
            raise ValueError(f"sigma {sigma!r} m is outside [{lo}, {hi}] m (metres, not millimetres?)")
        if sigma > params.sigma_max * (1 + 1e-6):
            raise ValueError(
                f"sigma {sigma!r} m exceeds sigma_max {params.sigma_max!r} m: the compiled kernels "
                "hold at most sigma_max (use params.replace(sigma=...), which raises the bound)"
            )
    if params.method == "bspline" and params.knot_spacing is None:
        if sigma is None:
            raise ValueError("method='bspline' with a traced sigma needs a static knot_spacing (pixels)")
        d = float(np.min(np.atleast_1d(spacing)))
        params = dataclasses.replace(params, knot_spacing=max(2.0, 2.0 * sigma / d))
    return params


def perceive(frame: DepthFrame, params: PerceptionParams | None = None) -> Features:
    """Run the whole perception on one depth frame (jit-compiled; see the module docstring).

    Args:
      frame: a single :class:`DepthFrame`.
      params: :class:`PerceptionParams` (defaults: the paper's values). Its array leaves may be
        traced (``vmap`` over parameter values); ``params.spacing`` must be set when ``frame``
        itself is traced.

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
    plane = None if traced else table_plane(frame, params)
    if params.spacing is None:
        spacing = grid_spacing(frame, plane)
    else:
        spacing = params.spacing if np.isscalar(params.spacing) else tuple(float(s) for s in params.spacing)
    return _perceive_jit(frame, _prepare(params, spacing), spacing, plane)


@functools.partial(jax.jit, static_argnames=("spacing", "per_frame"))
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
    return _perceive_map(frames, _prepare(params, spacing), spacing, per_frame, jnp.asarray(active))


def _array_leaves(params: PerceptionParams) -> dict:
    return {
        f.name: getattr(params, f.name) for f in dataclasses.fields(params) if not f.metadata.get("static")
    }
